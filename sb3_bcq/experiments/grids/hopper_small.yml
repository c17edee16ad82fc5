# All four settings of Section 3.2 and Appendix C on Hopper-v5 at the `small` scale (Figures 2, 3 and 4):
# 100k-transition buffers, 25k iterations, 3 seeds (0, 1, 2), each seed imitating its own expert (the best 3 of 4
# TD3s of 200k steps, a stated deviation: see scales.py); about 6.3 hours on 2 cores, 8.8 with the author's code.
#
# `author_bcq` is the author's early code (github.com/sfujim/BCQ at 115f77d), run unmodified beside ours on the
# same batches, for the same iterations, under the same protocol. It is not part of this repository: make a copy
# outside it and give its folder on the command line or in SB3_BCQ_AUTHOR_CODE:
#   git clone https://github.com/sfujim/BCQ ../BCQ && git -C ../BCQ checkout 115f77d
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/hopper_small.yml --out runs/experiments/small \
#       --author-code ../BCQ            # or: SB3_BCQ_AUTHOR_CODE=../BCQ python -m sb3_bcq.experiments grid ...
# The author's code runs in the fixed, imitation and noisy settings, not in the concurrent one: its code has no
# concurrent mode (its main.py trains on a buffer loaded from a file, its train() samples a buffer given to it),
# so there it would be a training loop of ours around the author's update, not the author's code; its cells are
# left out of that setting, which shows our five algorithms only.
#
# The figure commands (figure2/3/4 --env Hopper-v5 --scale small) plan the same tasks in the same default folder;
# they add the author's code when given --author-code or SB3_BCQ_AUTHOR_CODE.
name: hopper-small
scale: small
envs: [Hopper-v5]
settings: [fixed, concurrent, imitation, noisy]
algorithms: [bcq, author_bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
author_code: ${SB3_BCQ_AUTHOR_CODE}
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 1
