"""Gradient steps per second, peak memory and the matrix-multiplication floor of the offline training steps.

Each configuration runs in a fresh subprocess, so that its thread count and its peak resident memory are its own.
The dataset is Hopper-v5 transitions from a uniformly random policy (the cost of a training step does not depend on
what the actions were); it is generated once and cached under ``--cache``.

The **floor** of a configuration is the time of its matrix multiplications alone: the shapes of every ``addmm`` and
``mm`` of one training iteration (forward and backward) are recorded with the torch profiler, then the same products
are timed back to back on random tensors of those shapes, on the same device and thread count, in 5 rounds of
which the fastest is the floor.

    python benchmarks/bench_training.py --algos bcq bcq_later --threads 1 2 --size 100000 --steps 300 \
        --output docs/benchmarks.md

``--author-code DIR`` adds ``author``: the author's public BCQ (``BCQ.py`` and ``utils.py`` of github.com/sfujim/BCQ
in DIR, not part of this repository; :mod:`sb3_bcq.experiments.author_code` reads either version: the early one of
115f77d, Algorithm 1 like ``bcq``, or the later ``continuous_BCQ/``, like ``bcq_later``) trained on the same data.

**Long runs** (``--long``: 20k timed steps in 20 chunks) show slow-downs that appear only after thousands of steps:
weight decay (``bcq_vae_l2``: Appendix B's VAE L2 1e-3, as ``zoo_configs/bcq.yml`` sets for Pendulum and Reacher;
``offline_ddpg``: the paper's critic L2 1e-2) drives weights into subnormal floats, which x86 CPUs compute on 10-100x
slower. ``--flush on off`` times each configuration with subnormals flushed (the package's default in ``learn()``)
and without. ``--check-flush`` trains BCQ twice from the same seed, with and without flushing, and reports the largest
difference of any loss over 200 iterations.

**Where the time goes** (``--profile``): each BCQ configuration is profiled over ``--steps`` iterations after the
warm-up, with its iteration's phases marked (sampling, each loss of Algorithm 1, the backward passes, the optimizer
calls, the target update), and two tables are written: time per iteration by phase, and by operator. The
profiler's own bookkeeping slows the step by itself (its iteration time is reported beside the unprofiled rate), so
the shares are what to read, not the absolute times.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

CONFIGS = (
    "bcq",
    "bcq_vae_l2",
    "bcq_later",
    "bcq_graph",
    "bcq_later_graph",
    "author",
    "offline_ddpg",
    "dqn_discretized",
    "bc",
    "vae_bc",
)
# The floor is the fastest of this many timed rounds of the products.
FLOOR_ROUNDS = 5
# A captured CUDA graph hides its matrix products from the profiler: its floor is its eager twin's (the same math).
FLOOR_OF = {"bcq_graph": "bcq", "bcq_later_graph": "bcq_later"}


def make_dataset(path: Path, size: int, env_id: str = "Hopper-v5", seed: int = 0) -> None:
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_bcq.common.buffers import save_npz

    env = gym.make(env_id)
    buffer = ReplayBuffer(size, env.observation_space, env.action_space, device="cpu")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    low, high = env.action_space.low, env.action_space.high
    for _ in range(size):
        scaled = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(low + (scaled + 1) * 0.5 * (high - low))
        info = {"TimeLimit.truncated": truncated and not terminated}
        buffer.add(obs, next_obs, scaled, np.array([reward]), np.array([terminated or truncated]), [info])
        obs = env.reset()[0] if terminated or truncated else next_obs
    save_npz(buffer, path)


def author_trainer(dataset: Path, author_code: Path) -> Callable[[int], None]:
    """The author's BCQ and replay buffer, filled with the dataset's transitions (not-done excludes timeouts)."""
    from sb3_bcq.experiments.author_code import AuthorBCQ

    return AuthorBCQ(author_code, dataset, seed=0).train


def trainer(
    config: str, dataset: Path, device: str, author_code: Path | None, learn: bool = False, flush: bool = True
) -> Callable[[int], None]:
    """
    A function that trains ``config`` for a number of gradient steps: ``train(gradient_steps)``, or with ``learn``
    the user's ``learn()`` loop (one ``train(1)`` per step, callbacks and progress bookkeeping included).

    :param flush: ``learn()``'s own subnormal flushing (``model.flush_denormal``)
    """
    if config == "author":
        if author_code is None:
            raise ValueError("the 'author' configuration needs --author-code")
        return author_trainer(dataset, author_code)
    model = make_model(config, dataset, device)
    model.flush_denormal = flush
    if learn:
        return lambda steps: model.learn(steps, reset_num_timesteps=False, log_interval=1000)
    return lambda steps: model.train(gradient_steps=steps, batch_size=100)


def make_model(config: str, dataset: Path, device: str) -> Any:
    """The model of one of this package's configurations (not ``author``), trained on ``dataset`` from seed 0."""
    from sb3_bcq import BC, BCQ, VAEBC, DiscretizedDQN, OfflineDDPG

    if config == "offline_ddpg":
        model = OfflineDDPG("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0)
    elif config == "dqn_discretized":
        model = DiscretizedDQN("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0)
    elif config == "bc":
        model = BC("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0)
    elif config == "vae_bc":
        model = VAEBC("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0)
    elif config == "bcq":
        model = BCQ("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0)
    elif config == "bcq_vae_l2":
        kwargs = {"policy_kwargs": {"vae_weight_decay": 1e-3}}
        model = BCQ("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0, **kwargs)
    elif config == "bcq_later":
        model = BCQ("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0, variant="clipped_double_q")
    elif config == "bcq_graph":
        model = BCQ("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0, cuda_graph=True)
    elif config == "bcq_later_graph":
        model = BCQ(
            "MlpPolicy", None, replay_buffer=dataset, device=device, seed=0, variant="clipped_double_q", cuda_graph=True
        )
    else:
        raise ValueError(f"unknown configuration {config!r}; known: {CONFIGS}")
    return model


def dataset_megabytes(path: Path) -> float:
    """The dataset's arrays in memory (as stored in the buffer), in MB."""
    import numpy as np

    with np.load(path, allow_pickle=False) as data:
        return sum(data[name].nbytes for name in data.files if not name.startswith("extra_")) / 2**20


def matmul_floor(train: Callable[[int], None], device: str, repeats: int) -> float:
    """Seconds per iteration of the iteration's matrix products alone (see the module docstring)."""
    import torch as th
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        train(1)
    products = []
    for event in prof.events():
        shapes = event.input_shapes
        if event.name == "aten::addmm":
            products.append(("addmm", shapes[0], shapes[1], shapes[2]))
        elif event.name == "aten::mm":
            products.append(("mm", None, shapes[0], shapes[1]))
    tensors = [
        (kind, th.randn(bias, device=device) if bias else None, th.randn(a, device=device), th.randn(b, device=device))
        for kind, bias, a, b in products
    ]

    def run() -> None:
        for kind, bias, a, b in tensors:
            th.addmm(bias, a, b) if kind == "addmm" else th.mm(a, b)

    sync = th.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(5):
        run()
    sync()
    # The best of several rounds: one round's time moved by 1.3-1.7x between runs on a quiet machine (2026-12-16),
    # and a floor is what the products can do, not what they did once.
    per_round = max(repeats // FLOOR_ROUNDS, 2)
    rounds = []
    for _ in range(FLOOR_ROUNDS):
        start = time.perf_counter()
        for _ in range(per_round):
            run()
        sync()
        rounds.append((time.perf_counter() - start) / per_round)
    return min(rounds)


def worker(args: argparse.Namespace) -> None:
    import torch as th

    from sb3_bcq.common.utils import flush_denormal

    th.set_num_threads(args.threads)
    flush = args.flush == "on"
    author_code = Path(args.author_code) if args.author_code else None
    train = trainer(args.config, Path(args.dataset), args.device, author_code, learn=args.learn, flush=flush)
    sync = th.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    chunk = max(args.steps // args.chunks, 1)
    rates = []
    # train(n) is timed inside the scope learn() sets for itself; learn() sets it (or not) as the model says.
    with flush_denormal(flush and not args.learn):
        train(args.warmup)
        sync()
        for _ in range(args.chunks):
            start = time.perf_counter()
            train(chunk)
            sync()
            rates.append(chunk / (time.perf_counter() - start))
        if args.config in FLOOR_OF:
            train = trainer(FLOOR_OF[args.config], Path(args.dataset), args.device, author_code)
            train(2)
        floor = matmul_floor(train, args.device, repeats=min(max(args.steps // 4, 10), 300))
    result = {
        "config": args.config,
        "threads": args.threads,
        "device": args.device,
        "flush_denormal": flush,
        "loop": "learn" if args.learn else "train",
        "steps_per_s": len(rates) / sum(1 / r for r in rates),
        "chunk_rates": [round(r, 1) for r in rates],
        "floor_steps_per_s": 1 / floor,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if args.device.startswith("cuda"):
        result["peak_cuda_mb"] = th.cuda.max_memory_allocated() / 2**20
    print(json.dumps(result))


def machine() -> str:
    import torch as th

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = f", {th.cuda.get_device_name()}" if th.cuda.is_available() else ""
    return f"{cpu}, {os.cpu_count()} cores{gpu}; torch {th.__version__}, Python {platform.python_version()}"


def commit() -> str:
    if os.environ.get("SB3_BCQ_COMMIT"):  # a copy of the tree without .git (the GPU machine's) is told its commit
        return os.environ["SB3_BCQ_COMMIT"]
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def table(rows: list[dict]) -> list[str]:
    lines = [
        "| configuration | device | threads | flush denormal | steps/s | per chunk | floor steps/s | time / floor "
        "| peak RSS (MB) | peak CUDA (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        chunks = " ".join(f"{c:.0f}" for c in r["chunk_rates"])
        ratio = r["floor_steps_per_s"] / r["steps_per_s"]
        name = r["config"] + (" via learn()" if r.get("loop") == "learn" else "")
        cuda = f"{r['peak_cuda_mb']:.0f}" if "peak_cuda_mb" in r else "–"
        lines.append(
            f"| {name} | {r['device']} | {r['threads']} | {'yes' if r['flush_denormal'] else 'no'} "
            f"| {r['steps_per_s']:.1f} | {chunks} | {r['floor_steps_per_s']:.1f} | {ratio:.2f} "
            f"| {r['peak_rss_mb']:.0f} | {cuda} |"
        )
    return lines


def check_flush(dataset: Path, iterations: int = 200, threads: int = 1) -> dict[str, float]:
    """
    Train BCQ twice from the same seed on the same batches, with subnormals flushed and without, and compare every
    iteration's losses: on data without subnormals, flushing must change nothing that normal floats determine.

    :return: the largest absolute and relative difference of any loss at any iteration
    """
    import torch as th

    from sb3_bcq import BCQ

    th.set_num_threads(threads)
    losses = {}
    for flush in (True, False):
        th.manual_seed(0)
        model = BCQ("MlpPolicy", None, replay_buffer=dataset, seed=0, policy_kwargs={"vae_weight_decay": 1e-3})
        model.flush_denormal = flush
        rows: list[th.Tensor] = []
        step = model._train_step
        model._train_step = lambda data, step=step, rows=rows: rows.append(step(data)) or rows[-1]
        model.learn(iterations)
        losses[flush] = th.stack(rows)
    difference = (losses[True] - losses[False]).abs()
    scale = losses[False].abs().clamp_min(1e-12)
    return {"iterations": iterations, "max_abs": float(difference.max()), "max_rel": float((difference / scale).max())}


# What --profile marks in an iteration of BCQ: the model's methods (each loss of Algorithm 1, the target update)
# and, around them, the sampling, the backward passes and the optimizer calls.
PROFILED_METHODS = ("vae_loss", "critic_loss", "perturbation_loss", "value_loss", "update_target")


def profile_phases(config: str, dataset: Path, steps: int, warmup: int, threads: int) -> dict:
    """
    Profile ``steps`` iterations of a BCQ configuration with each phase of the iteration marked.

    :return: the unprofiled and profiled seconds per iteration, the CPU time per iteration of each phase and of
        each operator (self time), and each operator's calls per iteration
    """
    import torch as th
    from torch.profiler import ProfilerActivity, profile, record_function

    import sb3_bcq.common.offline as offline
    from sb3_bcq.common.buffers import TensorDataset
    from sb3_bcq.common.utils import flush_denormal

    def marked(name: str, function: Callable) -> Callable:
        def call(*args, **kwargs):
            with record_function(f"phase::{name}"):
                return function(*args, **kwargs)

        return call

    th.set_num_threads(threads)
    model = make_model(config, dataset, "cpu")
    for name in PROFILED_METHODS:
        setattr(model, name, marked(name, getattr(model, name)))
    # The phases outside the model's methods, patched in this process only.
    TensorDataset.sample = marked("sampling", TensorDataset.sample)
    offline.step_optimizers = marked("optimizer calls", offline.step_optimizers)
    offline.zero_grads = marked("optimizer calls", offline.zero_grads)
    th.autograd.backward = marked("backward", th.autograd.backward)
    with flush_denormal(True):
        model.train(warmup, batch_size=100)
        start = time.perf_counter()
        model.train(steps, batch_size=100)
        plain = (time.perf_counter() - start) / steps
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            start = time.perf_counter()
            model.train(steps, batch_size=100)
            profiled = (time.perf_counter() - start) / steps
    phases: dict[str, float] = {}
    operators: dict[str, list[float]] = {}
    for event in prof.key_averages():
        if event.key.startswith("phase::"):
            phases[event.key.removeprefix("phase::")] = event.cpu_time_total / 1e6 / steps
        elif event.key.startswith("aten::"):
            operators[event.key] = [event.self_cpu_time_total / 1e6 / steps, event.count / steps]
    return {"config": config, "threads": threads, "plain_s": plain, "profiled_s": profiled, "phases": phases,
            "operators": operators}  # fmt: skip


def profile_tables(result: dict, top: int = 15) -> list[str]:
    """Markdown tables of :func:`profile_phases`: by phase, then by operator (self time, the largest ``top``)."""
    profiled = result["profiled_s"]
    lines = [
        f"`{result['config']}`, {result['threads']} thread(s): {1 / result['plain_s']:.1f} steps/s unprofiled, "
        f"{1 / profiled:.1f} profiled ({profiled * 1e3:.2f} ms an iteration).",
        "",
        "| phase | ms / iteration | share of the profiled iteration |",
        "|---|---|---|",
    ]
    for name, seconds in sorted(result["phases"].items(), key=lambda item: -item[1]):
        lines.append(f"| {name} | {seconds * 1e3:.2f} | {seconds / profiled:.0%} |")
    lines += ["", "| operator (self time) | ms / iteration | calls / iteration | share |", "|---|---|---|---|"]
    ranked = sorted(result["operators"].items(), key=lambda item: -item[1][0])
    for name, (seconds, calls) in ranked[:top]:
        lines.append(f"| {name} | {seconds * 1e3:.2f} | {calls:.0f} | {seconds / profiled:.0%} |")
    rest = sum(seconds for _, (seconds, _) in ranked[top:])
    lines.append(f"| the other {len(ranked) - top} operators | {rest * 1e3:.2f} | | {rest / profiled:.0%} |")
    return lines


def report(text: str, output: str | None) -> None:
    """Print a report and, with ``--output``, append it to that markdown file."""
    print(text)
    if output:
        with open(output, "a") as handle:
            handle.write("\n" + text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["bcq", "bcq_later"], choices=CONFIGS)
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--devices", nargs="+", default=["cpu"], help="cpu and/or cuda (threads apply to cpu)")
    parser.add_argument("--size", type=int, default=100_000, help="dataset size in transitions")
    parser.add_argument("--steps", type=int, default=None, help="timed gradient steps (default: 300; --long: 20000)")
    parser.add_argument("--chunks", type=int, default=None, help="timed in this many chunks (default: 3; --long: 20)")
    parser.add_argument("--warmup", type=int, default=30, help="untimed gradient steps first")
    parser.add_argument("--long", action="store_true", help="20k timed steps in chunks of 1000: shows slow-downs")
    parser.add_argument(
        "--flush", nargs="+", default=["on"], choices=("on", "off"), help="subnormals flushed (on, the default) or not"
    )
    parser.add_argument("--check-flush", action="store_true", help="losses with and without flushing, then exit")
    parser.add_argument("--profile", action="store_true", help="time per iteration by phase and by operator (BCQ)")
    parser.add_argument("--learn", action="store_true", help="time learn() (per-step loop) instead of train(n)")
    parser.add_argument("--author-code", default=None, help="folder with the author's BCQ.py and utils.py")
    parser.add_argument("--cache", default="benchmarks/.cache", help="folder for the generated dataset")
    parser.add_argument("--output", default=None, help="markdown file to append the results to")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--config", help=argparse.SUPPRESS)
    parser.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    parser.add_argument("--dataset", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.steps = args.steps or (20_000 if args.long else 300)
    args.chunks = args.chunks or (20 if args.long else 3)
    if args.worker and args.profile:
        print(json.dumps(profile_phases(args.config, Path(args.dataset), args.steps, args.warmup, args.threads[0])))
        return
    if args.worker:
        args.threads, args.flush = args.threads[0], args.flush[0]
        worker(args)
        return

    dataset = Path(args.cache) / f"hopper-random-{args.size}.npz"
    if not dataset.exists():
        print(f"generating {dataset} ...", file=sys.stderr)
        make_dataset(dataset, args.size)
    if args.check_flush:
        result = check_flush(dataset, threads=args.threads[0])
        text = (
            f"### {time.strftime('%Y-%m-%d')} · commit {commit()}\n\nMachine: {machine()}.\n"
            f"Command: `python benchmarks/bench_training.py {' '.join(sys.argv[1:])}`\n\n"
            f"BCQ with Appendix B's VAE L2 (1e-3), {result['iterations']} iterations from the same seed on the same "
            f"batches, with subnormals flushed and without: the largest difference of any loss at any iteration is "
            f"{result['max_abs']:.3g} (relative {result['max_rel']:.3g}).\n"
        )
        report(text, args.output)
        return
    if args.profile:
        profile_report(args, dataset)
        return
    rows = []
    for device in args.devices:
        for threads in args.threads if device == "cpu" else [1]:
            for config in args.algos:
                for flush in args.flush:
                    command = [
                        sys.executable, __file__, "--worker", "--config", config, "--threads", str(threads),
                        "--device", device, "--dataset", str(dataset), "--steps", str(args.steps),
                        "--chunks", str(args.chunks), "--warmup", str(args.warmup), "--flush", flush,
                    ]  # fmt: skip
                    if args.learn:
                        command.append("--learn")
                    if args.author_code:
                        command += ["--author-code", args.author_code]
                    result = json.loads(subprocess.check_output(command, text=True).strip().splitlines()[-1])
                    print(json.dumps(result), file=sys.stderr)
                    rows.append(result)
    lines = [
        f"### {time.strftime('%Y-%m-%d')} · commit {commit()}",
        "",
        f"Machine: {machine()}. Dataset: Hopper-v5, {args.size} transitions, batch 100; "
        f"{args.steps} timed steps in {args.chunks} chunks after {args.warmup} warm-up steps; the dataset's arrays "
        f"take {dataset_megabytes(dataset):.0f} MB.",
        f"Command: `python benchmarks/bench_training.py {' '.join(sys.argv[1:])}`",
        "",
        *table(rows),
    ]
    text = "\n".join(lines) + "\n"
    report(text, args.output)


def profile_report(args: argparse.Namespace, dataset: Path) -> None:
    """``--profile``: each BCQ configuration of ``--algos`` in its own process, at each of ``--threads``."""
    for config in args.algos:
        if not config.startswith("bcq") or config.endswith("_graph"):
            raise SystemExit(f"--profile marks BCQ's phases; {config!r} is not an eager BCQ configuration")
    lines = [
        f"### {time.strftime('%Y-%m-%d')} · commit {commit()} · where the time goes",
        "",
        f"Machine: {machine()}. Dataset: Hopper-v5, {args.size} transitions, batch 100; {args.steps} profiled "
        f"iterations after {args.warmup} warm-up and {args.steps} unprofiled ones; subnormals flushed.",
        f"Command: `python benchmarks/bench_training.py {' '.join(sys.argv[1:])}`",
    ]
    for threads in args.threads:
        for config in args.algos:
            command = [
                sys.executable, __file__, "--worker", "--profile", "--config", config, "--threads", str(threads),
                "--dataset", str(dataset), "--steps", str(args.steps), "--warmup", str(args.warmup),
            ]  # fmt: skip
            result = json.loads(subprocess.check_output(command, text=True).strip().splitlines()[-1])
            lines += ["", *profile_tables(result)]
    text = "\n".join(lines) + "\n"
    report(text, args.output)


if __name__ == "__main__":
    main()
