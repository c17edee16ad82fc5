# The paper's VAE-BC baseline (Appendix D): BCQ's generative model G_w alone, "implemented and trained exactly as
# G_w defined for BCQ", acting with a decoded action, for
# `python -m sb3_bcq.train --algo vae_bc --env ENV --dataset PATH`. n_timesteps counts gradient steps.
# Table 1: learning rate 1e-3, batch 100; Figure 6: 400-300; Section 5 / Appendix D: latent dimension
# J = 2 x action dimension, KL weight 1/J (the default, kl_weight unset), latent clipped to [-0.5, 0.5].
# Appendix C: 1 million iterations.

default: &vae-bc
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  policy_kwargs: &vae-bc-policy
    net_arch: [400, 300]
    latent_clip: !!float 0.5
    vae_weight_decay: !!float 0.0

Hopper-v5:
  <<: *vae-bc
  policy_kwargs:
    <<: *vae-bc-policy
    latent_dim: 6

HalfCheetah-v5:
  <<: *vae-bc
  policy_kwargs:
    <<: *vae-bc-policy
    latent_dim: 12

Walker2d-v5:
  <<: *vae-bc
  policy_kwargs:
    <<: *vae-bc-policy
    latent_dim: 12

# Small-scale tasks (Appendix B): the VAE's L2 weight 1e-3 of Appendix D, as for BCQ's G_w.
Pendulum-v1:
  <<: *vae-bc
  policy_kwargs:
    <<: *vae-bc-policy
    latent_dim: 2
    vae_weight_decay: !!float 1e-3

Reacher-v5:
  <<: *vae-bc
  policy_kwargs:
    <<: *vae-bc-policy
    latent_dim: 4
    vae_weight_decay: !!float 1e-3
