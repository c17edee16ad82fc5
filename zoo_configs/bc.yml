# The paper's behavioral cloning baseline (Appendix D): a feed-forward policy trained with a mean-squared error
# on the dataset's actions, for `python -m sb3_bcq.train --algo bc --env ENV --dataset PATH`.
# n_timesteps counts gradient steps. Table 1: Adam, learning rate 1e-3, batch 100; Figure 6: 400-300 with a tanh
# output. Appendix C: 1 million iterations.

default: &bc
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  policy_kwargs:
    net_arch: [400, 300]

Hopper-v5:
  <<: *bc

HalfCheetah-v5:
  <<: *bc

Walker2d-v5:
  <<: *bc

Pendulum-v1:
  <<: *bc

Reacher-v5:
  <<: *bc
