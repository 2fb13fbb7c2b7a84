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
# auto | cpu | cuda | cuda:N: where the model, the batches and the step run (auto: the GPU when there is one;
# edar_rl/devices.py); under torchrun each rank takes the GPU of its LOCAL_RANK
device: auto
out_dir: runs/policy
edar_dir: runs/edar/edar
data:
  dir: data/metaworld
  chunk_size: 16
  cache_dir: null      # root of the image feature caches (null: $EDAR_CACHE_DIR or ~/.cache/edar_rl/features)
periodic_eval:
  every: 0             # policy steps between evaluations (0: off); logged as eval/success_rate
  episodes_per_task: 2
  max_episode_steps: 500
  seed: 1000
  tasks: null          # null: the dataset's tasks
