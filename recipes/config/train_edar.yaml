# Stage 1: EDAR representation learning.
defaults:
  - model: cpu_small
  - optim: edar
  - logger: default
  - context: sim_state
  - _self_
seed: 0
# none | ddp | fsdp: data parallel under torchrun (edar_rl/distributed.py); ignored without torchrun
distributed: none
# auto | cpu | cuda | cuda:N: where the model, the batches and the step run (auto: the GPU when there is one;
# edar_rl/devices.py); under torchrun each rank takes the GPU of its LOCAL_RANK
device: auto
out_dir: runs/edar
data:
  dir: data/metaworld
  chunk_size: 16
  cache_dir: null      # root of the image feature caches (null: $EDAR_CACHE_DIR or ~/.cache/edar_rl/features)
