# Stage 2 on CPU: AdamW with a cosine schedule (paper: 1.5e-4 -> 5e-6 over 100k steps, batch 64).
steps: 4000
batch_size: 64
lr: 1.0e-3
final_lr: 1.0e-5
betas: [0.9, 0.99]
weight_decay: 0.0
precision: fp32      # fp32 | bf16 | auto (bf16 on CUDA): autocast of the step, fp32 weights/optimiser/loss (edar_rl.precision)
compile: false       # false | true | auto (on CUDA): torch.compile the step (edar_rl.compilation), see RESULTS 3.1
ema_decay: null     # null | e.g. 0.9999: save an EMA of the weights, not the last iterate (edar_rl.ema; a departure, off)
state_noise: 0.0     # std of noise on the normalised proprio state of training batches (a departure, off; RESULTS §7g)
