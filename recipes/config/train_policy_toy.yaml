defaults:
  - train_policy
  - override policy: cpu_tiny
  - _self_
out_dir: runs/policy_toy
edar_dir: runs/edar_toy/edar
data:
  dir: data/toy
  chunk_size: 8
policy:
  n_exec: 4
  stats_samples: 64
policy_optim:
  steps: 20
  batch_size: 16
logger:
  log_every: 5
  checkpoint_every: 10
  tensorboard: false
periodic_eval:
  every: 10
  episodes_per_task: 1
  max_episode_steps: 16
