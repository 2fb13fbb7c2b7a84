# Stage 2: latent flow-matching policy (EDAR frozen) or a baseline interface.
defaults:
  - model: cpu_small
  - optim@policy_optim: policy
  - policy: cpu_small
  - logger: default
  - context: sim_state
  - _self_
seed: 0
# none | ddp | fsdp: data parallel under torchrun (edar_rl/distributed.py); ignored without torchrun
distributed: none
out_dir: runs/policy
edar_dir: runs/edar/edar
data:
  dir: data/metaworld
  chunk_size: 16
