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
max_episode_steps: 500
progress: true
