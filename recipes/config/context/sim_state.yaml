# Privileged-state context: Meta-World's 39-d observation, normalised, one token per entity.
kind: sim_state
camera_names: [corner, corner2]
image_size: 64
encoder: offline
encoder_kwargs: {}
# Departure from the benchmark for isolation runs: ranges of the simulator state appended to the policy's proprio
# state, e.g. [[36, 39]] = Meta-World's goal position (ContextSpec.state_extra). Empty: the benchmark's observation.
state_extra: []
goal_marker_size: 0.0   # > 0: Meta-World's goal drawn this large (m) in the views, a departure from the benchmark
