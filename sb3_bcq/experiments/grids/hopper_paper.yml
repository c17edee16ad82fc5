# The paper's sizes (Appendix C): 1M-transition buffers, experts from 15 DDPG seeds keeping the best 5, 300k
# iterations, 5 seeds, on the three MuJoCo tasks of Section 5. Thousands of CPU-hours: a cluster job, e.g.
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/hopper_paper.yml --out /shared/bcq/paper \
#       --backend ray --address auto
name: mujoco-paper
scale: paper
envs: [Hopper-v5, HalfCheetah-v5, Walker2d-v5]
settings: [fixed, concurrent, imitation, noisy]
algorithms: [bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
resources: {num_cpus: 1, num_gpus: 0}
