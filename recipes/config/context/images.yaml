# The paper's setting: two corner views through a frozen image encoder (offline random-conv by
# default: no weights can be downloaded here; encoder=dinov3 encoder_kwargs.pretrained_path=DIR on a GPU box).
kind: images
camera_names: [corner, corner2]
image_size: 64
encoder: offline
encoder_kwargs: {token_grid: 2}   # 2x2 pooled tokens per view: 8 context tokens
