# Toy twin of convert.yaml: the first two episodes only (edar_rl.data.convert.convert_dataset).
src: null              # required: a LeRobot v2.1/v3.0 folder, CALVIN split (or dataset root), LIBERO *_demo.hdf5 file(s)
out_dir: null           # default: data/<name of src>
format: auto            # auto | lerobot | calvin | libero
overwrite: false
max_episodes: 2
image_size: null        # LeRobot / CALVIN: resize the views (CALVIN default 64; LIBERO keeps its 128 px)
# format-specific (null: the converter's default; an option of another format is refused)
camera_keys: null       # LeRobot: observation.images.* features to read (under their own names)
segments: null          # CALVIN: language (annotated windows, default) | episodes (play)
views: null             # the views to read, [a, b], or {source view: camera name} (stored in meta.json):
                        # LeRobot: {image: agentview, image2: robot0_eye_in_hand} (the default for LeRobot's
                        # LIBERO names image/image2/wrist_image); CALVIN: [rgb_static, rgb_gripper];
                        # LIBERO HDF5: [agentview_rgb, eye_in_hand_rgb] (edar_rl.envs.cameras)
benchmark: null         # LeRobot: the simulator whose cameras the views are (libero | calvin | none: unchecked); null: told by the views
action: null            # CALVIN: rel_actions (default) | actions
realign: null           # LIBERO: pair each action with the observation before it (default true)
