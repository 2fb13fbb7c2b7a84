# The earlier images setting: the offline random-conv encoder (NOT pretrained: fixed random features, no weights)
# on 64-px renders, 2x2 pooled tokens per view (8 context tokens of width 128). A baseline for the pretrained
# default (context=images) and what benchmarks/RESULTS.md's first images comparison ran.
kind: images
camera_names: [corner, corner2]
image_size: 64
encoder: offline
encoder_kwargs: {token_grid: 2}
