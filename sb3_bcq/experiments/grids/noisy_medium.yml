# Robust imitation (Batch 4, Figure 4: the paper's headline) on Hopper-v5 at the `medium` scale: the five
# algorithms x 3 seeds on 100k noisy transitions of 200k-step TD3 experts (small's data), 45k iterations; estimated
# 2.9 hours on 2 cores (20.6k CPU-seconds, --dry-run), the arithmetic in sb3_bcq/experiments/scales.py.
#   python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/noisy_medium.yml --out runs/experiments/medium
#   python -m sb3_bcq.experiments table runs/experiments/medium --figure figure4
# Its data tasks are small's (the same experts, ranking and noisy batches): a finished small grid's data/ folder
# copied into runs/experiments/medium is reused, and only the 15 training runs are left (~1.9 h estimated; they
# took 50 minutes on the 2-core Intel Xeon, docs/RESULTS.md).
#
# The author's code is not in this grid: its 3 runs of 45k iterations would add 9.6k CPU-seconds, 1.35 h (4.2 h in
# all), over the 3-hour budget. noisy_medium_author.yml adds them afterwards, in the same folder and on the same
# batches.
name: noisy-medium
scale: medium
envs: [Hopper-v5]
settings: [noisy]
algorithms: [bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 1
