# Meta-World protocol: fixed goal i and seed seed+i per episode, success at any step.
agent_dir: runs/policy/agent
tasks: [button-press-topdown-v3, drawer-close-v3, reach-v3, window-open-v3]
episodes_per_task: 10
seed: 1000
max_episode_steps: 500
num_workers: 2
precision: fp32     # fp32 | bf16: autocast of the policy's sampling and the decoder (edar_rl.precision)
compile: false      # torch.compile them (edar_rl.compilation; pays after ~a thousand calls)
out_dir: runs/eval
overwrite: false
video_episodes: []  # N: film episodes 0..N-1 of every task; or [[task, episode_index], ...] (MP4s in out_dir/videos)
progress: true
backend: process    # process (worker processes on this machine) | ray (one Ray task per episode)
ray_address: null   # backend=ray: null starts a local Ray instance (or uses RAY_ADDRESS); auto: the cluster `ray start --head` started
