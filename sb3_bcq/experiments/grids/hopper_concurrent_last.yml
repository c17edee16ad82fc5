# Issue 31 item 5: is BCQ below its behavioural agent in the concurrent setting because its generator models the
# whole buffer, most of it from the agent's early policies? BCQ (the author's code, BC and VAE-BC beside it) trained
# offline on the last 5000 of each seed's 25k concurrent transitions, where the agent's latest policies dominate,
# and on the whole final buffer, at the `small` scale (25k iterations, 3 seeds). It needs hopper_small.yml's
# concurrent cells finished in results/small (their buffers stay on the machine that ran them); then, per seed s:
#   python -m sb3_bcq.datasets subset results/small/runs/Hopper-v5/concurrent/bcq/seed_<s>/concurrent/dataset \
#       --last 5000 --out results/concurrent-last/data/seed_<s>/dataset
#   SB3_BCQ_AUTHOR_CODE=../BCQ python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/hopper_concurrent_last.yml \
#       --out results/concurrent-last
# Relative folders are taken from the current directory (the repository's root here); {seed} is each run's seed.
name: hopper-concurrent-last
scale: small
envs: [Hopper-v5]
settings: [concurrent_last, concurrent_whole]
algorithms: [bcq, author_bcq, bc, vae_bc]
author_code: ${SB3_BCQ_AUTHOR_CODE}
datasets:
  concurrent_last: results/concurrent-last/data/seed_{seed}/dataset
  concurrent_whole: results/small/runs/Hopper-v5/concurrent/bcq/seed_{seed}/concurrent/dataset
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 1
