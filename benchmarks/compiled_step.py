"""Issue 32, lever 1: ``BCQ(compile_step=True)`` (the whole iteration as one compiled graph, sb3_bcq.bcq.compiled)
against the eager step and the author's early code, and how far the two steps' parameters drift apart.

Timings are interleaved rounds of ``train(steps)`` of the eager BCQ, the compiled BCQ and the author's early code
(sfujim/BCQ at 115f77d, ``--author-code``) on the same Hopper-v5 dataset as ``bench_training.py`` (100k random
transitions, batch 100, BCQ's default configuration); the ratios are medians of the per-round ratios.

    python benchmarks/compiled_step.py --author-code ../BCQ --threads 1 --rounds 3 --steps 300
    python benchmarks/compiled_step.py --check                     # eager against compiled, same batches and noise
    python benchmarks/compiled_step.py --check --reference threads # eager at 1 thread against eager at 2
    python benchmarks/compiled_step.py --profile --threads 1       # where the compiled step's time goes

``--check`` trains two models from the same parameters on the same mini-batches and VAE noise and prints their
largest parameter difference after ``--iterations`` iterations: the rounding a change of kernels alone causes,
which Adam amplifies where gradients are near its eps.

``--profile`` says where the compiled step's time goes after this lever: per phase (the mini-batch's sampling, the
VAE's noise, the compiled graph, and ``train()``'s own bookkeeping around them) and, inside the graph, per operator
(Inductor's fused kernels named with its kernel profiling on, the matrix products as aten's), with the products'
floor (the same shapes timed alone, as ``bench_training.py`` measures it).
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
from bench_training import author_trainer, make_dataset, matmul_floor

PRODUCTS = ("aten::mm", "aten::addmm", "aten::bmm")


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


def product_gflop(train: Callable[[int], None]) -> float:
    """The floating-point work of one iteration's matrix products (2 m k n each), from the profiler's shapes."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        train(1)
    work = 0
    for event in prof.events():
        if event.name in PRODUCTS:
            a, b = event.input_shapes[1:3] if event.name == "aten::addmm" else event.input_shapes[:2]
            work += 2 * (a[0] if len(a) == 2 else a[0] * a[1]) * a[-1] * b[-1]
    return work / 1e9


def large_product_gflops(size: int = 1024, repeats: int = 20) -> float:
    """This CPU's rate on one large square product at the current thread count: what its cores can do."""
    a, b = th.randn(size, size), th.randn(size, size)
    th.mm(a, b)
    start = time.perf_counter()
    for _ in range(repeats):
        th.mm(a, b)
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def profile_compiled(dataset: pathlib.Path, steps: int) -> None:
    """Print the compiled step's time per phase and per operator (see the module docstring)."""
    import torch._inductor.config as inductor_config
    from torch.profiler import ProfilerActivity, profile, record_function

    from sb3_bcq import BCQ
    from sb3_bcq.common.buffers import TensorDataset
    from sb3_bcq.common.utils import flush_denormal

    inductor_config.cpp.enable_kernel_profile = True  # each fused kernel a profiler event of its own

    def marked(name: str, function: Callable) -> Callable:
        def call(*args, **kwargs):
            with record_function(f"phase::{name}"):
                return function(*args, **kwargs)

        return call

    model = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0, compile_step=True)
    with flush_denormal(True):
        model.train(30, batch_size=100)  # compiles
        assert model._compiled is not None
        model._compiled._graph = marked("compiled graph", model._compiled._graph)
        model.vae.noise = marked("noise", model.vae.noise)
        TensorDataset.sample = marked("sampling", TensorDataset.sample)
        train = marked("train()", model.train)
        start = time.perf_counter()
        model.train(steps, batch_size=100)
        plain = (time.perf_counter() - start) / steps
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            start = time.perf_counter()
            train(steps, batch_size=100)
            profiled = (time.perf_counter() - start) / steps
        # The compiled step's C++ wrapper calls the products past the profiler: their shapes come from the eager step
        # (the same products), their time inside the graph is what the profiler does not see there.
        eager = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0)
        floor = matmul_floor(lambda k: eager.train(k, batch_size=100), "cpu", 200)
        gflop = product_gflop(lambda k: eager.train(k, batch_size=100))
        peak = large_product_gflops()
    phases, operators = {}, {}
    for event in prof.key_averages():
        if event.key.startswith("phase::"):
            phases[event.key.removeprefix("phase::")] = event.cpu_time_total / 1e6 / steps
        elif event.key in PRODUCTS or "cpp_fused" in event.key or event.key.startswith("aten::"):
            operators[event.key] = (event.self_cpu_time_total / 1e6 / steps, event.count / steps)
    print(f"{th.get_num_threads()} thread(s): {1 / plain:.1f} steps/s unprofiled, {1 / profiled:.1f} profiled "
          f"({profiled * 1e3:.2f} ms an iteration)")  # fmt: skip
    inside = sum(phases.get(name, 0.0) for name in ("compiled graph", "sampling", "noise"))
    phases["train()'s bookkeeping (the rest)"] = phases.pop("train()", profiled) - inside
    print("| phase | ms / iteration | share |\n|---|---|---|")
    for name, seconds in sorted(phases.items(), key=lambda item: -item[1]):
        print(f"| {name} | {seconds * 1e3:.2f} | {seconds / profiled:.0%} |")
    groups = {"Inductor's fused kernels": 0.0, "other aten ops": 0.0}
    for name, (seconds, _) in operators.items():
        if name not in PRODUCTS:
            groups["Inductor's fused kernels" if "cpp_fused" in name else "other aten ops"] += seconds
    # The C++ wrapper calls the products past the profiler: theirs is the graph's time the other operators leave
    # (products the profiler does see are in that remainder too).
    products = phases["compiled graph"] - sum(groups.values())
    groups = {"matrix products (the graph's time the operators seen leave)": products, **groups}
    print("\n| inside the graph | ms / iteration | share |\n|---|---|---|")
    for name, seconds in groups.items():
        print(f"| {name} | {seconds * 1e3:.2f} | {seconds / profiled:.0%} |")
    print(f"| the products' floor (their shapes alone, best of 5) | {floor * 1e3:.2f} | {floor / profiled:.0%} |")
    print(
        f"\nThe products: {gflop:.2f} GFLOP an iteration, {gflop / floor:.0f} GFLOP/s at their floor; one "
        f"1024 x 1024 product on this CPU: {peak:.0f} GFLOP/s. At that rate the products alone would take "
        f"{gflop / peak * 1e3:.2f} ms an iteration."
    )
    print("\n| operator (self time) | ms / iteration | calls / iteration | share |\n|---|---|---|---|")
    for name, (seconds, calls) in sorted(operators.items(), key=lambda item: -item[1][0])[:15]:
        print(f"| {name} | {seconds * 1e3:.3f} | {calls:.0f} | {seconds / profiled:.0%} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    parser.add_argument("--profile", action="store_true", help="the compiled step's time per phase and operator")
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
    if args.profile:
        profile_compiled(dataset, args.steps)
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
