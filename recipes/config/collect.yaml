# Scripted-expert demonstrations (edar_rl.data.collect / edar_rl.data.collect_libero).
# null below: the benchmark's default.
benchmark: metaworld          # metaworld | libero (inside .venv-libero: LIBERO's scripted pick-and-place expert)
tasks: null                   # metaworld: task names or a set (MT10, MT50, easy ...), null: [button-press-topdown-v3,
                              #   drawer-close-v3, reach-v3, window-open-v3]; libero: task indices of every suite, e.g.
                              #   [0, 3], null: all of them
suites: [libero_object]       # benchmark=libero: libero_spatial | libero_object | libero_goal | libero_10 | libero_90
episodes_per_task: 20
out_dir: data/metaworld
image_size: null              # null: 64 (metaworld), 128 (libero, the LIBERO datasets' size)
camera_names: null            # null: [corner, corner2] (metaworld), [agentview, robot0_eye_in_hand] (libero, upright)
render: true                  # false: a state-only dataset (much faster)
render_quality: default       # benchmark=libero: default (robosuite's settings, what `evaluate` renders) | fast (~2x, other pixels)
num_workers: 2
seed: 0
keep_failed: false
max_attempts_per_task: null   # default 2 x episodes_per_task
steps_after_success: 8        # expert steps recorded after the first success (the solved scene)
goal_marker_size: 0.0         # metaworld, > 0: the goal marker drawn this large (m) in the views: a departure from the benchmark
teleop_noise_scale: 0.0       # > 0: teleoperation-style perturbations of the experts (edar_rl.data.demo_noise)
max_episode_steps: null       # null: 500 (metaworld), the suite's limit (libero: 220 / 280 / 300 / 520, 400 for libero_90)
sim_state: null               # benchmark=libero: privileged (null: the fixed 50-d robot + goal-object layout that
                              #   context=libero_state reads) | mujoco (the flattened MuJoCo state, its size per scene)
first_init_state: 0           # benchmark=libero: attempt a starts from initial state (first_init_state + a) % 50
progress: true
