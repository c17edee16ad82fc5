"""K seeds as one computation (issue 14, item 4): seed-iterations per second of :class:`~sb3_bcq.bcq.StackedBCQ`
against the same K BCQ models trained as K separate processes running at the same time on the same CPU.

Both sides train BCQ (Algorithm 1, Table 1's networks and batch 100) on K Hopper-v5 datasets of random transitions
of the same size (generated once and cached, as in ``bench_training.py``). The separate processes share the machine's
threads (``--threads`` split between them, at least one each); the stacked run uses all of them in one process.

::

    python benchmarks/bench_stacked.py --k 1 2 3 5 --threads 2 --steps 1000 --output docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from bench_training import commit, machine, make_dataset  # the sibling script: benchmarks/ is on sys.path


def _models(datasets: list[Path], threads: int) -> list:
    from sb3_bcq import BCQ

    models = [BCQ("MlpPolicy", None, replay_buffer=str(path), seed=k, verbose=0) for k, path in enumerate(datasets)]
    for model in models:
        # A fixed count: K processes starting together each find every core idle, and the package's default would
        # give each of them one thread per core (K x the cores' threads, the slow case this benchmark must not time).
        model.num_threads = threads
    return models


def separate_worker(dataset: Path, steps: int, warmup: int, threads: int, result: Path) -> None:
    """One model alone, in its own process: its rate over ``steps`` iterations after ``warmup``."""
    (model,) = _models([dataset], threads)
    model.learn(warmup)
    started = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    result.write_text(json.dumps({"seconds": time.perf_counter() - started}))


def stacked_rate(datasets: list[Path], steps: int, warmup: int, threads: int) -> float:
    """Seed-iterations per second of the K models stacked in this process."""
    from sb3_bcq.bcq.stacked import StackedBCQ

    stacked = StackedBCQ(_models(datasets, threads))
    stacked.learn(warmup)
    started = time.perf_counter()
    stacked.learn(steps, reset_num_timesteps=False)
    return len(datasets) * steps / (time.perf_counter() - started)


def separate_rate(datasets: list[Path], steps: int, warmup: int, threads: int, scratch: Path) -> float:
    """Seed-iterations per second of K processes, one model each, run at the same time."""
    per_process = max(1, threads // len(datasets))
    results = [scratch / f"separate_{k}.json" for k in range(len(datasets))]
    processes = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", str(path), str(steps), str(warmup), str(per_process), str(result)]
        )
        for path, result in zip(datasets, results, strict=True)
    ]
    for process in processes:
        if process.wait() != 0:
            raise RuntimeError(f"a separate training process failed with exit code {process.returncode}")
    # The K processes ran side by side: the seed-iterations done, over the longest of their times.
    return len(datasets) * steps / max(json.loads(result.read_text())["seconds"] for result in results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", type=int, nargs="+", default=[1, 2, 3, 5], help="numbers of seeds")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads in all")
    parser.add_argument("--size", type=int, default=100_000, help="transitions per dataset")
    parser.add_argument("--steps", type=int, default=1000, help="timed iterations per model")
    parser.add_argument("--warmup", type=int, default=50, help="untimed iterations first")
    parser.add_argument("--cache", type=Path, default=Path("benchmarks/.cache"), help="folder for the datasets")
    parser.add_argument("--output", type=Path, help="markdown file to append the results to")
    parser.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        path, steps, warmup, threads, result = args.worker
        separate_worker(Path(path), int(steps), int(warmup), int(threads), Path(result))
        return

    args.cache.mkdir(parents=True, exist_ok=True)
    datasets = []
    for k in range(max(args.k)):
        path = args.cache / f"hopper_random_{args.size}_seed{k}.npz"
        if not path.exists():
            make_dataset(path, args.size, seed=k)
        datasets.append(path)
    lines = [
        f"### K seeds as one computation · {time.strftime('%Y-%m-%d')} · commit {commit()}",
        "",
        f"`python benchmarks/bench_stacked.py --k {' '.join(map(str, args.k))} --threads {args.threads} "
        f"--size {args.size} --steps {args.steps}` on {machine()}. BCQ (Algorithm 1, defaults), one Hopper-v5 "
        "dataset per seed; seed-iterations per second.",
        "",
        "| K | K separate processes, side by side | StackedBCQ, one process | stacked / separate |",
        "|---|---|---|---|",
    ]
    for k in args.k:
        separate = separate_rate(datasets[:k], args.steps, args.warmup, args.threads, args.cache)
        stacked = stacked_rate(datasets[:k], args.steps, args.warmup, args.threads)
        lines.append(f"| {k} | {separate:.1f} | {stacked:.1f} | {stacked / separate:.2f} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.output:
        with args.output.open("a") as out:
            out.write("\n" + text)


if __name__ == "__main__":
    main()
