"""Issue 31 item 6: the VAE's reconstruction error in env units (the author's) against [-1, 1] (0.1.0's), side by
side with the author's code, on Appendix B's random Pendulum-v1 batches.

For each seed, one batch of 5000 uniformly random transitions (``python -m sb3_bcq.datasets random``), and on it:
the author's early code (sfujim/BCQ at 115f77d, run by ``sb3_bcq.experiments.author_code``), ours with
``vae_action_units="env"`` (the default since 0.2.0) and ours with ``"scaled"``. No VAE L2 in any (the author's
code has none), 400-300 networks, J = 2, evaluations of 10 episodes every 5000 iterations, one torch thread.
Each finished run is added to ``--out``'s ``results.json`` at once, so a rerun continues where it stopped.

    python benchmarks/pendulum_units.py --author-code ../BCQ --out docs/figures/pendulum_units --seeds 0 1 2

``--plot`` draws ``results.json`` (each configuration's seeds and their mean at every evaluation) into
``pendulum_units.png`` and ``.pdf`` beside it, and prints the table of docs/RESULTS.md's Appendix B section.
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


LABELS = {
    "author": "the author's code (env units)",
    "env": "ours, env units (0.2.0's default)",
    "scaled": "ours, [-1, 1] (0.1.0)",
}


def plot(out: pathlib.Path, eval_freq: int) -> None:
    """The figure and the table of ``out``'s results.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = json.loads((out / "results.json").read_text())
    figure, axis = plt.subplots(figsize=(6, 4))
    print("| configuration | per seed: return at each evaluation | mean over seeds at each evaluation |")
    print("|---|---|---|")
    for config, color in zip(CONFIGS, ("black", "tab:blue", "tab:orange"), strict=True):
        runs = [value["returns"] for key, value in sorted(results.items()) if key.startswith(config + "/")]
        if not runs:
            continue
        length = min(len(run) for run in runs)
        table = np.array([run[:length] for run in runs])
        steps = eval_freq * np.arange(1, length + 1)
        for run in table:
            axis.plot(steps, run, color=color, alpha=0.3, linewidth=1)
        axis.plot(steps, table.mean(axis=0), color=color, linewidth=2, label=f"{LABELS[config]} ({len(runs)} seeds)")
        seeds = " \\| ".join(" ".join(f"{r:.0f}" for r in run) for run in table)
        print(f"| {LABELS[config]} | {seeds} | {' '.join(f'{m:.0f}' for m in table.mean(axis=0))} |")
    axis.set_xlabel("iterations")
    axis.set_ylabel("return (10 episodes)")
    axis.set_title("Pendulum-v1, 5000 random transitions, no VAE L2")
    axis.legend(fontsize=8)
    figure.tight_layout()
    for suffix in ("png", "pdf"):
        figure.savefig(out / f"pendulum_units.{suffix}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--author-code", type=pathlib.Path, help="the author's code (needed to run, not to plot)")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--iterations", type=int, default=15_000)
    parser.add_argument("--eval-freq", type=int, default=5_000)
    parser.add_argument("--plot", action="store_true", help="draw --out's results.json and print its table")
    args = parser.parse_args()
    if args.plot:
        plot(args.out, args.eval_freq)
        return
    if args.author_code is None:
        parser.error("--author-code is needed to run the study")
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
