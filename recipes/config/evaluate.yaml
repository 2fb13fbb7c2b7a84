# Meta-World protocol: fixed goal i and seed seed+i per episode, success at any step.
# benchmark=libero: the suites' tasks from their fixed initial states; benchmark=calvin: the official chains.
benchmark: metaworld  # metaworld | libero | calvin
agent_dir: runs/policy/agent
tasks: [button-press-topdown-v3, drawer-close-v3, reach-v3, window-open-v3]
episodes_per_task: 10
seed: 1000
max_episode_steps: 500
num_workers: 2
device: auto        # auto | cpu | cuda | cuda:N: where each worker's policy and decoder run (the simulators: CPU);
                    # the workers of one GPU share it (edar_rl/devices.py)
precision: fp32     # fp32 | bf16 | auto (bf16 on CUDA): autocast of the policy's sampling and the decoder (edar_rl.precision)
compile: false      # true: torch.compile them (edar_rl.compilation; pays after ~a thousand calls); aot: AOTInductor
out_dir: runs/eval
overwrite: false
video_episodes: []  # N: film episodes 0..N-1 of every task; or [[task, episode_index], ...] (MP4s in out_dir/videos)
progress: true
backend: process    # process (worker processes on this machine) | ray (one Ray task per episode)
ray_address: null   # backend=ray: null starts a local Ray instance (or uses RAY_ADDRESS); auto: the cluster `ray start --head` started
libero:               # benchmark=libero (tasks / episodes_per_task / max_episode_steps are Meta-World's)
  suites: [libero_spatial, libero_object, libero_goal, libero_10]
  task_ids: null      # a subset for a quick score, e.g. [0]; null: all 10 tasks of each suite
  num_init_states: 50 # initial states per task (the protocol's 50)
  max_episode_steps: null  # null: the suite's limit (OpenVLA's 220 / 280 / 300 / 520)
calvin:               # benchmark=calvin
  num_chains: 1000    # a prefix of the official 1000 chains of 5 instructions (fewer: a quick score)
  dataset_dir: null   # the CALVIN dataset (task_D_D): its validation/.hydra/merged_config.yaml builds the env
