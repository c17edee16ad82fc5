"""Issue 32, lever 1: ``BCQ(compile_step=True)`` (the whole iteration as one compiled graph, sb3_bcq.bcq.compiled)
against the eager step and the author's early code, and how far the two steps' parameters drift apart.

Timings are interleaved rounds of ``train(steps)`` of the eager BCQ, the compiled BCQ and the author's early code
(sfujim/BCQ at 115f77d, ``--author-code``) on the same Hopper-v5 dataset as ``bench_training.py`` (100k random
transitions, batch 100, BCQ's default configuration); the ratios are medians of the per-round ratios.

    python benchmarks/compiled_step.py --author-code ../BCQ --threads 1 --rounds 3 --steps 300
    python benchmarks/compiled_step.py --check                     # eager against compiled, same batches and noise
    python benchmarks/compiled_step.py --check --reference threads # eager at 1 thread against eager at 2

``--check`` trains two models from the same parameters on the same mini-batches and VAE noise and prints their
largest parameter difference after ``--iterations`` iterations: the rounding a change of kernels alone causes,
which Adam amplifies where gradients are near its eps.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import time
from collections.abc import Callable

import torch as th

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from bench_training import author_trainer, make_dataset


def largest_difference(a, b) -> float:
    pairs = zip(a.policy.parameters(), b.policy.parameters(), strict=True)
    return max((p - q).abs().max().item() for p, q in pairs)


def check(dataset: pathlib.Path, iterations: int, reference: str) -> None:
    from sb3_bcq import BCQ

    first = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0)
    second = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0, compile_step=reference == "eager")
    threads = (1, 2) if reference == "threads" else (th.get_num_threads(),) * 2
    for i in range(iterations):
        for model, count in zip((first, second), threads, strict=True):
            th.set_num_threads(count)
            th.manual_seed(i)  # the VAE's noise; the mini-batches follow the models' equal seeds
            model.train(1, batch_size=100)
        if i + 1 in (1, 10, iterations):
            against = "compiled" if reference == "eager" else "eager at 2 threads"
            print(f"eager against {against}, after {i + 1} iterations: {largest_difference(first, second):.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    parser.add_argument("--reference", choices=["eager", "threads"], default="eager")
    parser.add_argument("--iterations", type=int, default=200, help="--check's iterations")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--author-code", default=None)
    parser.add_argument("--cache", default="benchmarks/.cache")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    from sb3_bcq import BCQ
    from sb3_bcq.common.utils import flush_denormal

    dataset = pathlib.Path(args.cache) / "hopper-random-100000.npz"
    if not dataset.is_file():
        dataset.parent.mkdir(parents=True, exist_ok=True)
        make_dataset(dataset, 100_000)
    if args.check:
        check(dataset, args.iterations, args.reference)
        return
    eager = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0)
    graph = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0, compile_step=True)
    trainers: dict[str, Callable[[int], None]] = {
        "eager": lambda k: eager.train(k, batch_size=100),
        "compile_step": lambda k: graph.train(k, batch_size=100),
    }
    if args.author_code:
        trainers["author (115f77d)"] = author_trainer(dataset, pathlib.Path(args.author_code))
    rates: dict[str, list[float]] = {name: [] for name in trainers}
    with flush_denormal(True):
        for name, train in trainers.items():
            start = time.perf_counter()
            train(30)
            print(f"{name}: warm-up (30 steps) {time.perf_counter() - start:.1f} s", flush=True)
        for _ in range(args.rounds):
            for name, train in trainers.items():
                start = time.perf_counter()
                train(args.steps)
                rates[name].append(args.steps / (time.perf_counter() - start))
    for name, values in rates.items():
        print(f"{name}: {' '.join(f'{r:.1f}' for r in values)} steps/s")
    for a, b in (("compile_step", "eager"), ("compile_step", "author (115f77d)"), ("eager", "author (115f77d)")):
        if a in rates and b in rates:
            ratios = [x / y for x, y in zip(rates[a], rates[b], strict=True)]
            print(f"{a} / {b}: median {statistics.median(ratios):.2f} ({' '.join(f'{r:.2f}' for r in ratios)})")


if __name__ == "__main__":
    main()
