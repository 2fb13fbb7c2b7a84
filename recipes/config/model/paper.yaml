# EDAR size preset (edar_rl.modules.PRESETS) and variant (edar_rl.modules.VARIANTS).
preset: paper
variant: edar
effect_weight: 0.2   # λ (paper: Meta-World 0.2, LIBERO 0.2, CALVIN 0.1)
latent_noise: 0.0    # departure from the paper (off): decoder reads Z + latent_noise * std(Z) * noise in stage 1
num_latent_tokens: 4
latent_dim: null     # null = action dim (paper, Appendix A)
decoder_mask: appendix_a
