defaults:
  - demo
  - override model: cpu_tiny
  - override policy: cpu_tiny
  - _self_
out_dir: runs/demo_toy
collect:
  tasks: [reach-v3]
  episodes_per_task: 2
  num_workers: 1
data:
  chunk_size: 8
optim:
  steps: 10
  batch_size: 16
policy:
  n_exec: 4
  stats_samples: 64
policy_optim:
  steps: 10
  batch_size: 16
eval:
  episodes_per_task: 2
  max_episode_steps: 24
  num_workers: 2
  progress: false
logger:
  log_every: 5
  checkpoint_every: 5
  progress: false
