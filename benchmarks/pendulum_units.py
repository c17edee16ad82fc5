"""Issue 31 item 6: the VAE's reconstruction error in env units (the author's) against [-1, 1] (0.1.0's), side by
side with the author's code, on Appendix B's random Pendulum-v1 batches.

For each seed, one batch of 5000 uniformly random transitions (``python -m sb3_bcq.datasets random``), and on it:
the author's early code (sfujim/BCQ at 115f77d, run by ``sb3_bcq.experiments.author_code``), ours with
``vae_action_units="env"`` (the default since 0.2.0) and ours with ``"scaled"``. No VAE L2 in any (the author's
code has none), 400-300 networks, J = 2, evaluations of 10 episodes every 5000 iterations, one torch thread.
Each finished run is added to ``--out``'s ``results.json`` at once, so a rerun continues where it stopped.

    python benchmarks/pendulum_units.py --author-code ../BCQ --out docs/figures/pendulum_units --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_bcq import BCQ
from sb3_bcq.datasets import make_random

ENV = "Pendulum-v1"
CONFIGS = ("author", "env", "scaled")


def ours(dataset: pathlib.Path, units: str, seed: int, iterations: int, eval_freq: int) -> list[float]:
    """Our BCQ's mean return over 10 episodes every ``eval_freq`` iterations (fresh latents, as the paper acts)."""
    model = BCQ(
        "MlpPolicy",
        ENV,
        replay_buffer=str(dataset),
        vae_action_units=units,
        policy_kwargs={"latent_dim": 2, "vae_weight_decay": 0.0},
        seed=seed,
        device="cpu",
    )
    model.num_threads = 1
    env = Monitor(gym.make(ENV))
    env.reset(seed=10_000 + seed)
    returns = []
    while model.num_timesteps < iterations:
        model.learn(eval_freq, reset_num_timesteps=False)
        returns.append(float(evaluate_policy(model, env, n_eval_episodes=10, deterministic=False)[0]))
    return returns


def author(code: pathlib.Path, dataset: pathlib.Path, seed: int, iterations: int, out: pathlib.Path) -> list[float]:
    """The author's code under the same protocol (its evaluations.npz)."""
    run = out / f"author_seed_{seed}"
    command = [sys.executable, "-m", "sb3_bcq.experiments.author_code", "--code", str(code), "--dataset"]
    command += [str(dataset), "--env", ENV, "--out", str(run), "--iterations", str(iterations), "--seed", str(seed)]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    with np.load(run / "evaluations.npz") as data:
        return [float(row.mean()) for row in data["results"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--author-code", type=pathlib.Path, required=True)
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--iterations", type=int, default=15_000)
    parser.add_argument("--eval-freq", type=int, default=5_000)
    args = parser.parse_args()
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    record = args.out / "results.json"
    results = json.loads(record.read_text()) if record.is_file() else {}
    for seed in args.seeds:
        dataset = args.out / f"data_seed_{seed}"
        if not dataset.exists():
            make_random(ENV, 5000, dataset, seed=seed, progress_bar=False)
        for config in CONFIGS:
            key = f"{config}/seed_{seed}"
            if key in results:
                continue
            start = time.time()
            if config == "author":
                returns = author(args.author_code, dataset, seed, args.iterations, args.out)
            else:
                returns = ours(dataset, config, seed, args.iterations, args.eval_freq)
            results[key] = {"returns": returns, "wall_s": round(time.time() - start, 1)}
            record.write_text(json.dumps(results, indent=1) + "\n")
            print(key, [round(r) for r in returns], f"{time.time() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
