# All four settings of Section 3.2 and Appendix C on Hopper-v5 at the `small` scale (Figures 2, 3 and 4):
# 100k-transition buffers, 25k iterations, 2 seeds; about 4.8 hours on 2 cores (see sb3_bcq/experiments/scales.py).
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/hopper_small.yml --out runs/experiments/small
# The figure commands (figure2/3/4 --env Hopper-v5 --scale small) plan the same tasks in the same default folder.
name: hopper-small
scale: small
envs: [Hopper-v5]
settings: [fixed, concurrent, imitation, noisy]
algorithms: [bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 1
