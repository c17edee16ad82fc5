# SB3's SAC trained offline from a fixed dataset (not one of the paper's baselines; set to Table 1 and Figure 6
# for a fair comparison, where SB3's own SAC defaults are learning rate 3e-4, batch 256, 256-256), for
# `python -m sb3_bcq.train --algo offline_sac --env ENV --dataset PATH`. n_timesteps counts gradient steps.
# Table 1: learning rate 1e-3, batch 100, gamma 0.99, tau 0.005. Appendix C: 1 million iterations.

default: &offline-sac
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: !!float 0.005
  gamma: !!float 0.99
  ent_coef: auto
  target_entropy: auto
  target_update_interval: 1
  policy_kwargs:
    net_arch: [400, 300]

Hopper-v5:
  <<: *offline-sac

HalfCheetah-v5:
  <<: *offline-sac

Walker2d-v5:
  <<: *offline-sac

Pendulum-v1:
  <<: *offline-sac

Reacher-v5:
  <<: *offline-sac
