# Figure 4's two settings (imitation, Batch 3, and robust imitation, Batch 4) on HalfCheetah-v5 at the `small` scale:
# the same recipe as hopper_small.yml (100k-transition buffers, 25k iterations, 3 seeds, each seed imitating its own
# TD3 expert of 200k steps, the best 3 of 4 kept), the same learners, and the author's early code beside ours.
#   SB3_BCQ_AUTHOR_CODE=../BCQ python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/halfcheetah_small.yml \
#       --out runs/experiments/small
# Seeds 3 and 4 (five seeds where a verdict is close) are added with `seeds: [0, 1, 2, 3, 4]` in a copy.
name: halfcheetah-small
scale: small
envs: [HalfCheetah-v5]
settings: [imitation, noisy]
algorithms: [bcq, author_bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
author_code: ${SB3_BCQ_AUTHOR_CODE}
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 1
