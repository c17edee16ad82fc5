"""The package's default thread count against fixed ones, on an idle machine and with one core kept busy.

BCQ (the default configuration, Hopper-v5's shapes, batch 100) trains for ``--steps`` gradient steps in a fresh
subprocess per measurement, at 1 thread, at every core, and at the default (``num_threads=None``: one thread per
core found idle when ``learn()`` starts, sb3_bcq.common.threads). The busy condition runs a pure-Python spin loop
in another process for the whole measurement. Rounds interleave the thread settings; each ratio is the median over
rounds of that round's ratio. Issue 29's targets: busy, the default at least 0.7x one thread; idle, at least 0.9x
the faster fixed count.

    python benchmarks/bench_threads.py --steps 300 --rounds 3 --output docs/benchmarks.md

``--predict`` times ``predict`` outside ``learn()`` instead: SB3's ``evaluate_policy`` over ``--episodes``
Pendulum-v1 episodes (200 actions each, one state at a time) of a BCQ model, at the same settings; the default is
then predict()'s (one thread unless a count was chosen, sb3_bcq.common.threads.inference_threads). The rate is in
actions per second.

    python benchmarks/bench_threads.py --predict --episodes 2 --rounds 3 --output docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_training import commit, machine, make_dataset, report


def worker(dataset: str, steps: int, threads: str) -> None:
    from sb3_bcq import BCQ
    from sb3_bcq.common.threads import choose_threads

    model = BCQ("MlpPolicy", None, replay_buffer=dataset, seed=0)
    model.num_threads = None if threads == "default" else int(threads)
    model.learn(20)  # warm-up: the dataset packed, the kernels loaded
    chosen = choose_threads(model.num_threads)
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    rate = steps / (time.perf_counter() - start)
    print(json.dumps({"rate": rate, "chosen": chosen}))


def predict_worker(episodes: int, threads: str) -> None:
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from sb3_bcq import BCQ
    from sb3_bcq.common.threads import chosen_threads

    env = Monitor(gym.make("Pendulum-v1"))
    buffer = ReplayBuffer(200, env.observation_space, env.action_space, device="cpu")
    buffer.actions[:] = np.random.default_rng(0).uniform(-1, 1, size=buffer.actions.shape)
    buffer.full = True
    # The cost of an action does not depend on the weights: an untrained model acts as fast as a trained one.
    model = BCQ("MlpPolicy", env, replay_buffer=buffer, seed=0)
    model.num_threads = None if threads == "default" else int(threads)
    evaluate_policy(model, env, n_eval_episodes=1)  # warm-up
    chosen = chosen_threads(model.num_threads) or 1
    start = time.perf_counter()
    evaluate_policy(model, env, n_eval_episodes=episodes)
    print(json.dumps({"rate": episodes * 200 / (time.perf_counter() - start), "chosen": chosen}))


def measure(dataset: Path, amount: int, threads: str, predict: bool = False) -> dict:
    command = [sys.executable, __file__, "--worker", str(dataset), str(amount), threads]
    command += ["--predict"] if predict else []
    return json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", type=int, default=20_000)
    parser.add_argument("--cache", default="benchmarks/.cache")
    parser.add_argument("--output", default=None, help="append the report to this markdown file")
    parser.add_argument("--predict", action="store_true", help="time predict() outside learn() instead")
    parser.add_argument("--episodes", type=int, default=2, help="--predict: Pendulum-v1 episodes per measurement")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        if args.predict:
            predict_worker(int(args.worker[1]), args.worker[2])
        else:
            worker(args.worker[0], int(args.worker[1]), args.worker[2])
        return
    dataset = Path(args.cache) / f"hopper_random_{args.size}.npz"
    if not dataset.exists():
        dataset.parent.mkdir(parents=True, exist_ok=True)
        make_dataset(dataset, args.size)
    cores = str(len(os.sched_getaffinity(0)))
    settings = ["1", cores, "default"]
    rows = []
    for condition in ("idle", "one core busy"):
        spinner = None
        if condition != "idle":
            spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(1.0)
        try:
            amount = args.episodes if args.predict else args.steps
            rounds = [{s: measure(dataset, amount, s, args.predict) for s in settings} for _ in range(args.rounds)]
        finally:
            if spinner is not None:
                spinner.kill()
                spinner.wait()
        rates = {s: [r[s]["rate"] for r in rounds] for s in settings}
        best_fixed = [max(r["1"]["rate"], r[cores]["rate"]) for r in rounds]
        rows.append(
            {
                "condition": condition,
                **{s: statistics.median(rates[s]) for s in settings},
                "chosen": sorted({r["default"]["chosen"] for r in rounds}),
                "vs_one": statistics.median(r["default"]["rate"] / r["1"]["rate"] for r in rounds),
                "vs_best": statistics.median(d / b for d, b in zip(rates["default"], best_fixed, strict=True)),
            }
        )
    if args.predict:
        heading, command = "## predict()'s default thread count (issue 32)", f"--predict --episodes {args.episodes}"
        what = f"actions per second of `evaluate_policy` over {args.episodes} Pendulum-v1 episodes of a BCQ model"
    else:
        heading, command = "## The default thread count (issue 29, item 6)", f"--steps {args.steps}"
        what = (
            f"BCQ's default configuration on Hopper-v5's shapes ({args.size} random transitions, batch 100), "
            "gradient steps per second"
        )
    lines = [
        "",
        heading,
        "",
        f"`python benchmarks/bench_threads.py {command} --rounds {args.rounds}` ({machine()}, commit {commit()}): "
        f"{what}, median of {args.rounds} interleaved rounds; the busy condition spins a Python loop in another "
        "process. Ratios are medians of the per-round ratios.",
        "",
        f"| condition | 1 thread | {cores} threads | default | default chose | default / 1 thread | "
        "default / faster fixed |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['condition']} | {row['1']:.1f} | {row[cores]:.1f} | {row['default']:.1f} | "
            f"{', '.join(map(str, row['chosen']))} | {row['vs_one']:.2f}x | {row['vs_best']:.2f}x |"
        )
    report("\n".join(lines) + "\n", args.output)


if __name__ == "__main__":
    main()
