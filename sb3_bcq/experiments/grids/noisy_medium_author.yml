# The author's early code (github.com/sfujim/BCQ at 115f77d) beside noisy_medium.yml's runs: the same scale,
# setting and seeds, so in the same folder it reuses that grid's finished experts and noisy batches and adds the 3
# runs of `author_bcq` only (~9.6k CPU-seconds, 1.35 h on 2 cores; run alone, with the data, 2.7 h). Give the
# copy's folder as in hopper_small.yml:
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/noisy_medium_author.yml \
#       --out runs/experiments/medium --author-code ../BCQ      # or SB3_BCQ_AUTHOR_CODE=../BCQ
name: noisy-medium-author
scale: medium
envs: [Hopper-v5]
settings: [noisy]
algorithms: [author_bcq]
author_code: ${SB3_BCQ_AUTHOR_CODE}
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 1
