"""Gradient steps per second and peak memory of the offline algorithms' training step.

Each configuration runs in a fresh subprocess, so that its thread count and its peak resident memory are its own.
The dataset is Hopper-v5 transitions from a uniformly random policy (the training step's cost does not depend on
what the actions were); it is generated once and cached under ``--cache``.

    python benchmarks/bench_training.py --algos bcq --threads 1 2 --size 100000 --steps 300 \
        --output docs/benchmarks.md

Results are appended to the output markdown file with the commit, machine and torch version.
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
from pathlib import Path

ALGOS = ("bcq",)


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
        buffer.add(
            obs,
            next_obs,
            scaled,
            np.array([reward]),
            np.array([terminated or truncated]),
            [{"TimeLimit.truncated": truncated and not terminated}],
        )
        obs = env.reset()[0] if terminated or truncated else next_obs
    save_npz(buffer, path)


def build(algo: str, dataset: Path, device: str):
    from sb3_bcq import BCQ

    if algo == "bcq":
        return BCQ("MlpPolicy", None, replay_buffer=dataset, device=device, seed=0)
    raise ValueError(f"unknown algorithm {algo!r}; known: {ALGOS}")


def worker(args: argparse.Namespace) -> None:
    import torch as th

    th.set_num_threads(args.threads)
    model = build(args.algo, Path(args.dataset), args.device)
    model.train(gradient_steps=args.warmup, batch_size=100)
    sync = th.cuda.synchronize if model.device.type == "cuda" else (lambda: None)
    sync()
    start = time.perf_counter()
    model.train(gradient_steps=args.steps, batch_size=100)
    sync()
    elapsed = time.perf_counter() - start
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {
        "algo": args.algo,
        "threads": args.threads,
        "device": args.device,
        "steps_per_s": args.steps / elapsed,
        "peak_rss_mb": peak_mb,
    }
    if model.device.type == "cuda":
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
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--devices", nargs="+", default=["cpu"], help="cpu and/or cuda (threads apply to cpu)")
    parser.add_argument("--size", type=int, default=100_000, help="dataset size in transitions")
    parser.add_argument("--steps", type=int, default=300, help="timed gradient steps")
    parser.add_argument("--warmup", type=int, default=30, help="untimed gradient steps first")
    parser.add_argument("--cache", default="benchmarks/.cache", help="folder for the generated dataset")
    parser.add_argument("--output", default=None, help="markdown file to append the results to")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--algo", help=argparse.SUPPRESS)
    parser.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    parser.add_argument("--dataset", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        args.threads = args.threads[0]
        worker(args)
        return

    dataset = Path(args.cache) / f"hopper-random-{args.size}.npz"
    if not dataset.exists():
        print(f"generating {dataset} ...", file=sys.stderr)
        make_dataset(dataset, args.size)
    rows = []
    for device in args.devices:
        for algo in args.algos:
            for threads in args.threads if device == "cpu" else [1]:
                command = [
                    sys.executable,
                    __file__,
                    "--worker",
                    "--algo",
                    algo,
                    "--threads",
                    str(threads),
                    "--device",
                    device,
                    "--dataset",
                    str(dataset),
                    "--steps",
                    str(args.steps),
                    "--warmup",
                    str(args.warmup),
                ]
                result = json.loads(subprocess.check_output(command, text=True).strip().splitlines()[-1])
                print(json.dumps(result))
                rows.append(result)
    lines = [
        f"### {time.strftime('%Y-%m-%d')} · commit {commit()}",
        "",
        f"Machine: {machine()}. Dataset: Hopper-v5, {args.size} transitions, batch 100; "
        f"{args.steps} timed steps after {args.warmup} warm-up steps.",
        f"Command: `python benchmarks/bench_training.py {' '.join(sys.argv[1:])}`",
        "",
        "| algorithm | device | threads | gradient steps/s | peak RSS (MB) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['algo']} | {r['device']} | {r['threads']} | {r['steps_per_s']:.1f} | {r['peak_rss_mb']:.0f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.output:
        with open(args.output, "a") as handle:
            handle.write("\n" + text)


if __name__ == "__main__":
    main()
