# A grid of seconds, to check an installation: the random batch of Pendulum-v1, BCQ and DDPG, one seed.
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/tiny_pendulum.yml --out /tmp/bcq-tiny
name: tiny-pendulum
scale: tiny
envs: [Pendulum-v1]
settings: [random]
algorithms: [bcq, offline_ddpg]
