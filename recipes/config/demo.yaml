# The main job (`edar-rl demo`): collect -> EDAR -> latent policy + raw baseline -> evaluate.
# Privileged-state context by default (context=images for the paper's two-view setting).
defaults:
  - model: cpu_small
  - optim: edar
  - optim@policy_optim: policy
  - policy: cpu_small
  - logger: default
  - context: sim_state
  - _self_
seed: 0
device: auto      # auto | cpu | cuda | cuda:N: training and the evaluation's policies (the simulators: CPU)
out_dir: runs/demo
videos: true      # film episode 0 of the first task for each policy (out_dir/video_<policy>.mp4)
collect:
  tasks: [button-press-topdown-v3, drawer-close-v3, reach-v3, window-open-v3]
  episodes_per_task: 20
  image_size: 64
  camera_names: [corner, corner2]
  render: false
  num_workers: 2
  keep_failed: false
  max_episode_steps: 500
  progress: true
data:
  chunk_size: 16
  cache_dir: null      # root of the image feature caches (null: $EDAR_CACHE_DIR or ~/.cache/edar_rl/features)
optim:
  steps: 1500
policy_optim:
  steps: 2500
eval:
  episodes_per_task: 10
  seed: 1000
  max_episode_steps: 500
  num_workers: 2
  progress: true
logger:
  tensorboard: false
policy:
  # The quick start's budget: a 3-block, 64-wide backbone (~165k parameters) with token conditioning trains
  # 2500 steps in about a minute; the demo's four easy tasks reach 100% with it for both policies. The
  # comparison and `train-policy` use the measured default, the preset's 128 x 4 with adaLN (benchmarks/
  # RESULTS.md section 7: level with the MLP peer with privileged state), which trains ~5x longer.
  backbone: {hidden_dim: 64, depth: 3}
  conditioning: tokens   # adaLN at 64 x 3 cost success (RESULTS.md section 7)
