# SB3's TD3 trained offline from a fixed dataset (not one of the paper's baselines; its defaults are Table 1's,
# which are also TD3's), for `python -m sb3_bcq.train --algo offline_td3 --env ENV --dataset PATH`.
# n_timesteps counts gradient steps. Table 1: learning rate 1e-3, batch 100, gamma 0.99, tau 0.005; Figure 6:
# 400-300 networks; TD3: policy delay 2, target policy noise 0.2 clipped at 0.5. Appendix C: 1 million iterations.

default: &offline-td3
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: !!float 0.005
  gamma: !!float 0.99
  policy_delay: 2
  target_policy_noise: !!float 0.2
  target_noise_clip: !!float 0.5
  policy_kwargs:
    net_arch: [400, 300]

Hopper-v5:
  <<: *offline-td3

HalfCheetah-v5:
  <<: *offline-td3

Walker2d-v5:
  <<: *offline-td3

Pendulum-v1:
  <<: *offline-td3

Reacher-v5:
  <<: *offline-td3
