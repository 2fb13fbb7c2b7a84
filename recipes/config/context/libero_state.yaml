# LIBERO's privileged-state context (a departure from the benchmark, whose policies see two views): the fixed 50-d
# observation of edar_rl/envs/libs/libero_state.py, normalised, one token per entity: the robot (eef position,
# axis-angle, gripper joints), then for each of the goal's (at most 3) BDDL predicates the object's pose and its
# target (position, articulation joint, stage flag). The data: edar-rl collect benchmark=libero (sim_state=privileged,
# its default); evaluate benchmark=libero builds the env with the same layout.
kind: sim_state
segments: [[0, 8], [8, 17], [17, 22], [22, 31], [31, 36], [36, 45], [45, 50]]
camera_names: [agentview, robot0_eye_in_hand]
image_size: 64
encoder: offline
encoder_kwargs: {}
state_extra: []   # ranges of the state appended to the policy's proprio input (an isolation option); empty: none
goal_marker_size: 0.0   # Meta-World's option: 0 for LIBERO
