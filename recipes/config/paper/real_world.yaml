# @package _global_
# The paper's recipe for real_world (Appendix A, Table "Training recipes for EDAR representation
# learning", and the policy-stage paragraphs): use as `edar-rl train-edar +paper=real_world` (or
# train-policy). A GPU configuration: the paper preset is 8+8 layers of width 512; precision and compile are
# `auto` (bf16 and torch.compile on CUDA, fp32 eager on the CPU).
model:
  preset: paper
  latent_dim: 7
  effect_weight: 0.2
  num_latent_tokens: 4
data:
  chunk_size: 20
optim:
  precision: auto     # bf16 autocast on CUDA (fp32 weights), fp32 on the CPU
  compile: auto       # torch.compile the step on CUDA, eager on the CPU
  steps: 100000
  batch_size: 128
  lr: 2.0e-4
  final_lr: 2.0e-5
  betas: [0.9, 0.99]
policy_optim:
  precision: auto     # bf16 autocast on CUDA (fp32 weights), fp32 on the CPU
  compile: auto       # torch.compile the step on CUDA, eager on the CPU
  # stage 2: 100k steps, batch 64, cosine 1.5e-4 -> 5e-6, predict 16 and execute 8
  steps: 100000
  batch_size: 64
  lr: 1.5e-4
  final_lr: 5.0e-6
  betas: [0.9, 0.99]
  weight_decay: 0.0
policy:
  preset: paper
  n_exec: 8
