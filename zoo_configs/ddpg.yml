# The behavioural DDPG of the paper's datasets (Section 3.2, Appendices C-D), online, for
# `python -m sb3_bcq.train --algo ddpg --env ENV` (SB3's DDPG with sb3_bcq.datasets.behavioral.PaperDDPGPolicy).
# Appendix D: the action joins the critic at its second layer (Figure 7), critic L2 weight 1e-2, actor learning
# rate 1e-4 (critic: Table 1's 1e-3), uniformly random actions for the first 10k steps on HalfCheetah and 1k on
# Hopper and Walker2d. Table 1: batch 100, gamma 0.99, tau 0.005, exploration N(0, 0.1).
# Appendix C: trained after each episode with one iteration per step of the episode, 1 million steps.
# Batch 1 (fixed buffer) explores with N(0, 0.5): -params noise_std:0.5, and --save-replay-buffer keeps its
# 1 million transitions as logs/ddpg/ENV_N/replay_buffer.pkl, a dataset `--dataset` accepts.
# rl_zoo3's noise_type adds the noise to the warm-up's uniform actions too (then clips them to the bounds).

default: &ddpg
  policy: sb3_bcq.datasets.behavioral.PaperDDPGPolicy
  n_timesteps: !!float 1e6
  buffer_size: 1000000
  learning_rate: !!float 1e-3
  batch_size: 100
  tau: !!float 0.005
  gamma: !!float 0.99
  learning_starts: 1000
  train_freq: [1, episode]
  gradient_steps: -1
  noise_type: normal
  noise_std: !!float 0.1
  policy_kwargs:
    net_arch: [400, 300]
    actor_learning_rate: !!float 1e-4
    critic_weight_decay: !!float 1e-2

Hopper-v5:
  <<: *ddpg
  learning_starts: 1000

HalfCheetah-v5:
  <<: *ddpg
  learning_starts: 10000

Walker2d-v5:
  <<: *ddpg
  learning_starts: 1000

# Not used by the paper (its small-scale data is random, Appendix B); the warm-up of its smaller tasks.
Pendulum-v1:
  <<: *ddpg
  learning_starts: 1000

Reacher-v5:
  <<: *ddpg
  learning_starts: 1000
