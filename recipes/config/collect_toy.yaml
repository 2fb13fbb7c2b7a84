# Scripted Meta-World demonstrations (edar_rl.data.collect.collect_metaworld_demos).
tasks: [reach-v3]
episodes_per_task: 2
out_dir: data/toy
image_size: 32
camera_names: [corner, corner2]
render: true
num_workers: 2
seed: 0
keep_failed: false
max_episode_steps: 500
progress: true
