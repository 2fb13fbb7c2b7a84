log_every: 50          # steps between metric rows (CSV + TensorBoard)
checkpoint_every: 500  # steps between resumable training states
tensorboard: true
progress: true
