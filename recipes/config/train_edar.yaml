# Stage 1: EDAR representation learning.
defaults:
  - model: cpu_small
  - optim: edar
  - logger: default
  - context: sim_state
  - _self_
seed: 0
out_dir: runs/edar
data:
  dir: data/metaworld
  chunk_size: 16
