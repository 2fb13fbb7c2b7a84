# Privileged-state context: Meta-World's 39-d observation, normalised, one token per entity.
kind: sim_state
camera_names: [corner, corner2]
image_size: 64
encoder: offline
encoder_kwargs: {}
