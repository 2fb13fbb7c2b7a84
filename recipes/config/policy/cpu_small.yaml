# Flow-matching policy backbone (edar_rl.policies.FlowBackboneConfig presets).
preset: cpu_small
interface: latent          # latent | raw_chunk | action_only_latent
num_inference_steps: 10    # Euler steps (paper default)
attention: prefix          # prefix: conditions encoded once per sample (pi0/SmolVLA layout) | full
conditioning: adaln        # adaln: plus adaLN of the action tokens on time + MLP(observation) (measured: benchmarks/RESULTS.md §7) | tokens: attention only
n_exec: 8                  # actions executed per chunk (paper: 8 of 16)
stats_samples: 4096        # training chunks the target's normalisation statistics are fitted on
backbone: {}               # size overrides of the preset, e.g. {hidden_dim: 64, depth: 3}; adaln pool: pool_hidden_dim, pool_layers
target_statistics: per_dimension  # per_dimension | per_coordinate (one mean/std per latent token and dim)
time_sampling: uniform     # uniform (the paper's) | beta (pi0's Beta(1.5, 1), weighted toward noise)
instruction:
  kind: hashed             # hashed (offline, not pretrained) | minilm | transformers
  dim: 64
