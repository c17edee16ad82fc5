# Appendix B (Figure 5): BCQ and DDPG on 5000 uniformly random transitions of Pendulum-v1 and Reacher-v5, with BC
# and VAE-BC beside them (issue 31: their claims on random data, untested before), the VAE's L2 weight 1e-3
# (zoo_configs/bcq.yml's blocks for these envs); `small`: 25k iterations, 3 seeds; estimated 7.5 CPU-hours
# (--dry-run), 3.8 h on 2 workers with the author's code.
#
# `author_bcq` is the author's early code (github.com/sfujim/BCQ at 115f77d), run unmodified on the same batches;
# give its folder as in hopper_small.yml (--author-code DIR or SB3_BCQ_AUTHOR_CODE=DIR):
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/random_small.yml --out runs/experiments/small \
#       --author-code ../BCQ
# It trains without Appendix B's L2 regularisation of the VAE: at 115f77d the VAE's optimiser is
# torch.optim.Adam(self.vae.parameters()), no weight decay, and BCQ(state_dim, action_dim, max_action) takes no
# argument for one (nor does the later continuous_BCQ/). Giving it one would mean editing the author's code, so its
# line in Figure 5 is the author's code as published, which differs from the paper's Appendix B setting in this.
name: random-small
scale: small
envs: [Pendulum-v1, Reacher-v5]
settings: [random]
algorithms: [bcq, author_bcq, offline_ddpg, bc, vae_bc]
author_code: ${SB3_BCQ_AUTHOR_CODE}
