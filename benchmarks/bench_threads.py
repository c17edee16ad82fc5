"""The package's default thread count against fixed ones, on an idle machine and with one core kept busy.

BCQ (the default configuration, Hopper-v5's shapes, batch 100) trains for ``--steps`` gradient steps in a fresh
subprocess per measurement, at 1 thread, at every core, and at the default (``num_threads=None``: one thread per
core found idle when ``learn()`` starts, sb3_bcq.common.threads). The busy condition runs a pure-Python spin loop
in another process for the whole measurement. Rounds interleave the thread settings; each ratio is the median over
rounds of that round's ratio. Issue 29's targets: busy, the default at least 0.7x one thread; idle, at least 0.9x
the faster fixed count.

    python benchmarks/bench_threads.py --steps 300 --rounds 3 --output docs/benchmarks.md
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


def measure(dataset: Path, steps: int, threads: str) -> dict:
    command = [sys.executable, __file__, "--worker", str(dataset), str(steps), threads]
    return json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--size", type=int, default=20_000)
    parser.add_argument("--cache", default="benchmarks/.cache")
    parser.add_argument("--output", default=None, help="append the report to this markdown file")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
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
            rounds = [{s: measure(dataset, args.steps, s) for s in settings} for _ in range(args.rounds)]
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
    lines = [
        "",
        "## The default thread count (issue 29, item 6)",
        "",
        f"`python benchmarks/bench_threads.py --steps {args.steps} --rounds {args.rounds}` ({machine()}, commit "
        f"{commit()}): BCQ's default configuration on Hopper-v5's shapes ({args.size} random transitions, batch "
        f"100), gradient steps per second, median of {args.rounds} interleaved rounds; the busy condition spins a "
        "Python loop in another process. Ratios are medians of the per-round ratios.",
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
