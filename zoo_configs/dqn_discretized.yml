# The paper's DQN baseline (Section 5, Appendix D, Eq. 17-18): each action dimension discretized independently
# into 10 bins, trained offline, for `python -m sb3_bcq.train --algo dqn_discretized --env ENV --dataset PATH`.
# n_timesteps counts gradient steps. Table 1: learning rate 1e-3, batch 100, gamma 0.99, tau 0.005 (soft target
# update); Figure 8: 400-300 with 10 x action-dimension outputs. Appendix C: 1 million iterations.

default: &dqn-discretized
  policy: MlpPolicy
  n_timesteps: !!float 1e6
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: !!float 0.005
  gamma: !!float 0.99
  policy_kwargs:
    net_arch: [400, 300]
    n_bins: 10

Hopper-v5:
  <<: *dqn-discretized

HalfCheetah-v5:
  <<: *dqn-discretized

Walker2d-v5:
  <<: *dqn-discretized

Pendulum-v1:
  <<: *dqn-discretized

Reacher-v5:
  <<: *dqn-discretized
