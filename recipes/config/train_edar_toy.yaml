defaults:
  - train_edar
  - override model: cpu_tiny
  - _self_
out_dir: runs/edar_toy
data:
  dir: data/toy
  chunk_size: 8
optim:
  steps: 20
  batch_size: 16
logger:
  log_every: 5
  checkpoint_every: 10
  tensorboard: false
