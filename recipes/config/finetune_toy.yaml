defaults:
  - finetune
  - _self_
out_dir: runs/finetune_toy
agent_dir: runs/demo_toy/policy_latent/agent
data:
  dir: runs/demo_toy/data
rollouts:
  tasks: [reach-v3]
  episodes_per_task: 2
  max_episode_steps: 24
optim:
  steps: 6
  batch_size: 16
awr:
  value_hidden: 32
  critic_warmup: 3
latent_sac:
  env_steps: 48                  # two 24-step episodes
  eval_every: 24
  checkpoint_every: 24
  hidden: 32
  depth: 1
  batch_size: 8
  utd_ratio: 1
  buffer_size: 1000
  learning_starts: 4
eval:
  episodes_per_task: 2
  max_episode_steps: 24
  num_workers: 0
  progress: false
logger:
  log_every: 3
  checkpoint_every: 3
  progress: false
