defaults:
  - evaluate
  - _self_
agent_dir: runs/policy_toy/agent
tasks: [reach-v3]
episodes_per_task: 2
max_episode_steps: 24
num_workers: 0
out_dir: runs/eval_toy
