# Appendix B (Figure 5): BCQ and DDPG on 5000 uniformly random transitions of Pendulum-v1 and Reacher-v5, with
# the VAE's L2 weight 1e-3 (zoo_configs/bcq.yml's blocks for these envs); `small`: 25k iterations, 2 seeds.
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/random_small.yml --out runs/experiments/small
name: random-small
scale: small
envs: [Pendulum-v1, Reacher-v5]
settings: [random]
algorithms: [bcq, offline_ddpg]
