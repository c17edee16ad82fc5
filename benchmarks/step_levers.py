"""Issue 32's smaller CPU levers, each measured against what the library does now (the whole-graph lever is
``compiled_step.py``). None of them is in the library; docs/benchmarks.md records what each measured.

- ``bf16``: one of the step's products (batch x 400 -> 300, with bias) in bfloat16 against float32, at 1 and 2
  threads. Whether bf16 can pay depends on the CPU having bf16 instructions (AVX-512 BF16, AMX).
- ``side-by-side``: Algorithm 1's VAE update and critic update (independent of each other) on two Python threads
  with one intra-op thread each, the perturbation and value updates after them, against the library's step with
  two intra-op threads.
- ``state-half``: Eq. 11's first layers with the state's half of the product computed once per state (100 rows)
  and broadcast over its 10 candidates, against the product over all 1000 rows (forward only: no gradient flows
  through Eq. 11's target).

    python benchmarks/step_levers.py bf16
    python benchmarks/step_levers.py side-by-side --dataset benchmarks/.cache/hopper-random-100000.npz
    python benchmarks/step_levers.py state-half
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch as th


def per_call_us(fn: Callable[[], object], calls: int) -> float:
    for _ in range(max(calls // 20, 5)):
        fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def bf16() -> None:
    for threads in (1, 2):
        th.set_num_threads(threads)
        for rows in (100, 1000):
            times = {}
            for dtype in (th.float32, th.bfloat16):
                x, w, b = th.randn(rows, 400, dtype=dtype), th.randn(300, 400, dtype=dtype), th.randn(300, dtype=dtype)
                times[dtype] = per_call_us(lambda x=x, w=w, b=b: th.addmm(b, x, w.t()), 500)
            fp32, half = times[th.float32], times[th.bfloat16]
            print(
                f"{threads} thread(s), {rows} rows: fp32 {fp32:.0f} us, bf16 {half:.0f} us, fp32/bf16 {fp32 / half:.2f}"
            )


def side_by_side(dataset: str, rounds: int, steps: int) -> None:
    from sb3_bcq import BCQ
    from sb3_bcq.common.utils import flush_denormal

    model = BCQ("MlpPolicy", None, replay_buffer=dataset, device="cpu", seed=0)
    model._ensure_logger()
    model.policy.set_training_mode(True)
    data = model._training_data(100)
    # torch's intra-op thread count is per OS thread under OpenMP: the worker keeps one.
    pool = ThreadPoolExecutor(1, initializer=lambda: th.set_num_threads(1))

    def vae_update(batch):
        loss, _, _ = model.vae_loss(batch.observations, batch.actions)
        model._optimize("vae_loss", model.vae.optimizer, loss)

    def parallel_step(after_threads: int) -> None:
        batch = data.sample(100)
        th.set_num_threads(1)
        future = pool.submit(vae_update, batch)
        critic_loss, _ = model.critic_loss(batch)
        model._optimize("critic_loss", model.critic.optimizer, critic_loss)
        future.result()
        th.set_num_threads(after_threads)
        model._optimize("actor_loss", model.actor.optimizer, model.perturbation_loss(batch.observations))
        model._optimize("value_loss", model.value.optimizer, model.value_loss(batch.observations))
        model.update_target()

    def eager() -> None:
        th.set_num_threads(2)
        model._train_step(data.sample(100))

    steps_of = {
        "library, 2 intra-op threads": eager,
        "side by side, then 1 thread": lambda: parallel_step(1),
        "side by side, then 2 threads": lambda: parallel_step(2),
    }
    rates: dict[str, list[float]] = {name: [] for name in steps_of}
    with flush_denormal(True):
        for step in steps_of.values():
            for _ in range(30):
                step()
        for _ in range(rounds):
            for name, step in steps_of.items():
                start = time.perf_counter()
                for _ in range(steps):
                    step()
                rates[name].append(steps / (time.perf_counter() - start))
    base = rates["library, 2 intra-op threads"]
    for name, values in rates.items():
        ratio = statistics.median(a / b for a, b in zip(values, base, strict=True))
        print(f"{name}: {' '.join(f'{r:.1f}' for r in values)} steps/s; / library: median {ratio:.2f}")


def state_half() -> None:
    th.set_num_threads(1)
    obs_dim = 11  # Hopper-v5
    states = th.randn(100, obs_dim)
    for name, other in (("decoder (s, z), J = 6", 6), ("perturbation model and critic (s, a), A = 3", 3)):
        weight, bias, rest = th.randn(400, obs_dim + other), th.randn(400), th.randn(1000, other)

        def whole(weight=weight, bias=bias, rest=rest):
            return th.addmm(bias, th.cat([states.repeat_interleave(10, 0), rest], 1), weight.t()).relu_()

        def split(weight=weight, bias=bias, rest=rest):
            once = th.addmm(bias, states, weight[:, :obs_dim].t())
            out = (rest @ weight[:, obs_dim:].t()).view(100, 10, 400).add_(once[:, None]).view(1000, 400)
            return out.relu_()

        if not th.allclose(whole(), split(), atol=1e-4):
            raise AssertionError("the split product differs from the whole one")
        whole_us, split_us = per_call_us(whole, 2000), per_call_us(split, 2000)
        print(f"{name}: all 1000 rows {whole_us:.0f} us, state half once {split_us:.0f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("lever", choices=["bf16", "side-by-side", "state-half"])
    parser.add_argument("--dataset", default="benchmarks/.cache/hopper-random-100000.npz")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    if args.lever == "bf16":
        bf16()
    elif args.lever == "side-by-side":
        side_by_side(args.dataset, args.rounds, args.steps)
    else:
        state_half()


if __name__ == "__main__":
    main()
