# Stage 1 on CPU: Adam, betas (0.9, 0.99) as in the paper; a higher lr than the paper's 1e-4
# because the CPU budget is a few thousand steps, not 100k.
steps: 3000
batch_size: 64
lr: 1.0e-3
final_lr: 1.0e-4
betas: [0.9, 0.99]
precision: fp32      # fp32 | bf16 | auto (bf16 on CUDA): autocast of the step, fp32 weights/optimiser/loss (edar_rl.precision)
compile: false       # false | true | auto (on CUDA): torch.compile the step (edar_rl.compilation), see RESULTS 3.1
