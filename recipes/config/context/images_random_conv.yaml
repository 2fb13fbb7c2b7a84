# The earlier images setting: the offline random-conv encoder (NOT pretrained: fixed random features, no weights)
# on 64-px renders, 2x2 pooled tokens per view (8 context tokens of width 128). A baseline for the pretrained
# default (context=images) and what benchmarks/RESULTS.md's first images comparison ran.
kind: images
camera_names: [corner, corner2]
image_size: 64
encoder: offline
encoder_kwargs: {token_grid: 2}
# Departure from the benchmark for isolation runs: ranges of the simulator state appended to the policy's proprio
# state, e.g. [[36, 39]] = Meta-World's goal position (ContextSpec.state_extra). Empty: the benchmark's observation.
state_extra: []
goal_marker_size: 0.0   # > 0: Meta-World's goal drawn this large (m) in the views, a departure from the benchmark
