# BCQ (Fujimoto, Meger & Precup, 2019) for `python -m sb3_bcq.train --algo bcq --env ENV --dataset PATH`.
# Offline: n_timesteps counts gradient steps (Algorithm 1's iterations); the env only serves evaluation.
# The dataset is the constructor's `replay_buffer` (a dataset folder or a .npz/.pkl buffer file): add
# `replay_buffer: path/to/dataset` to a block, or pass --dataset (which overrides it).
# Values: Table 1 (Adam, learning rate 1e-3, batch 100, gamma 0.99, tau 0.005, no observation normalisation),
# Figure 6 (400-300 networks), Section 5 (Phi = 0.05, n = 10, latent dimension J = 2 x action dimension),
# Appendix D (latent clipped to [-0.5, 0.5] when sampling, 100 candidates when acting, KL weight 1/J),
# Appendix C (1 million iterations; evaluation every 5000 over 10 episodes: the front end's defaults).

default: &bcq
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: !!float 0.005
  gamma: !!float 0.99
  n_value_samples: 10
  # Eq. 11 at the sampled states s (see BCQ's docstring for the reading of Algorithm 1)
  value_states: current
  policy_kwargs: &bcq-policy
    net_arch: [400, 300]
    phi: !!float 0.05
    latent_clip: !!float 0.5
    n_action_samples: 100
    vae_weight_decay: !!float 0.0

# MuJoCo tasks of Section 5: one setting for all (the paper tunes nothing per task); J written out per env.
Hopper-v5:
  <<: *bcq
  policy_kwargs:
    <<: *bcq-policy
    latent_dim: 6

HalfCheetah-v5:
  <<: *bcq
  policy_kwargs:
    <<: *bcq-policy
    latent_dim: 12

Walker2d-v5:
  <<: *bcq
  policy_kwargs:
    <<: *bcq-policy
    latent_dim: 12

# Small-scale tasks of Appendix B (5000 random transitions): L2 weight 1e-3 on the VAE (Appendix D).
# The paper gives no iteration count for them; Appendix C's 1 million is kept.
Pendulum-v1:
  <<: *bcq
  policy_kwargs:
    <<: *bcq-policy
    latent_dim: 2
    vae_weight_decay: !!float 1e-3

Reacher-v5:
  <<: *bcq
  policy_kwargs:
    <<: *bcq-policy
    latent_dim: 4
    vae_weight_decay: !!float 1e-3
