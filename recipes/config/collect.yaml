# Scripted Meta-World demonstrations (edar_rl.data.collect.collect_metaworld_demos).
tasks: [button-press-topdown-v3, drawer-close-v3, reach-v3, window-open-v3]
episodes_per_task: 20
out_dir: data/metaworld
image_size: 64
camera_names: [corner, corner2]
render: true
num_workers: 2
seed: 0
keep_failed: false
max_attempts_per_task: null   # default 2 x episodes_per_task
goal_marker_size: 0.0         # > 0: the goal marker drawn this large (m) in the views: a departure from the benchmark
teleop_noise_scale: 0.0       # > 0: teleoperation-style perturbations of the experts (edar_rl.data.demo_noise)
max_episode_steps: 500
progress: true
