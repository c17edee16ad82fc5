"""A check of Fitted Q Evaluation itself (issue 18): FQE's estimates against Monte Carlo true values, for policies
of different quality on the same batch (uniformly random, a DDPG stopped early, the batch's noisy behaviour policy,
BC, the expert DDPG), on Pendulum-v1 and Hopper-v5. Resumable.

::

    python benchmarks/fqe_check.py --out runs/fqe_check           # every env, then the table
    python benchmarks/fqe_check.py --out runs/fqe_check --table   # the table of what is finished

Per env, in ``<out>/<env>/``:

1. ``ddpg.zip``: the paper's behavioural DDPG (:func:`sb3_bcq.datasets.train_behavioral`) for ``expert_steps`` env
   steps, the good policy;
2. ``data/``: Batch 4's robust-imitation dataset of it (:func:`sb3_bcq.datasets.make_noisy_expert`: a uniformly random
   action with probability 0.3, N(0, 0.3) on the others), ``size`` transitions with simulator states;
3. ``bc.zip``: BC trained on that dataset for ``bc_steps`` gradient steps, a policy of ours read back from its .zip;
   ``ddpg_early.zip``: the same DDPG run (seed 0) for ``early_steps`` env steps only, a weaker policy;
4. per policy (``random``: uniform actions; ``noisy``: the dataset's own behaviour policy, the DDPG with Batch 4's
   noise; both evaluated as the stochastic policies they are; ``ddpg_early``; ``bc``; ``ddpg``): FQE for
   ``fqe_steps`` gradient steps (``fqe_<policy>.zip``), its estimates, and the true values from the stored
   simulator states (:func:`sb3_bcq.evaluate.true_values`) twice: rollouts stopped by the env's time limit (the
   experiments' protocol) and rollouts of ``horizon`` steps whatever the time limit (the value FQE estimates, since
   it bootstraps through time-limit ends), in ``result_<policy>.json``, written last.

Each step's output is written under a temporary name and renamed into place, so a stopped run continues with the
first missing one when the same command runs again (an interrupted DDPG resumes from its checkpoint).

Sizes are for one core of a loaded 2-core machine: use one torch thread (``--num-threads 1``, the default).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_bcq import BC
from sb3_bcq.common.envs import scale_action, unscale_action
from sb3_bcq.common.files import atomic_path, read_json, write_json
from sb3_bcq.datasets import load_dataset, make_noisy_expert, train_behavioral
from sb3_bcq.evaluate import TrueValues, true_values
from sb3_bcq.evaluation import FQE, load_model, value_bounds

# Per env: behavioural DDPG env steps, dataset transitions, BC gradient steps, FQE gradient steps, rollout horizon
# without time limit (γ^horizon of the value is cut off: 0.0066 at 500 steps, 4e-5 at 1000).
SIZES: dict[str, dict[str, int]] = {
    "Pendulum-v1": {
        "expert_steps": 15_000,
        "early_steps": 5_000,
        "size": 20_000,
        "bc_steps": 2_000,
        "fqe_steps": 10_000,
        "horizon": 500,
    },
    "Hopper-v5": {
        "expert_steps": 25_000,
        "early_steps": 5_000,
        "size": 20_000,
        "bc_steps": 2_000,
        "fqe_steps": 10_000,
        "horizon": 1000,
    },
}
POLICIES = ("random", "ddpg_early", "noisy", "bc", "ddpg")
FQE_SETTINGS: dict[str, Any] = {"policy_kwargs": {"net_arch": [256, 256]}, "seed": 0, "device": "cpu"}
N_SAMPLES = 100  # rollouts per true value (Appendix C)


class NoisyPolicy:
    """
    The dataset's own behaviour policy (Batch 4, :func:`sb3_bcq.datasets.make_noisy_expert`'s settings): a uniformly
    random action with probability ``random_prob``, else the expert's action plus N(0, ``std``), in the scaled range
    [-1, 1] and clipped to it; stochastic whatever is asked.
    """

    def __init__(self, expert: Any, random_prob: float = 0.3, std: float = 0.3, seed: int = 0) -> None:
        self.expert, self.random_prob, self.std = expert, random_prob, std
        self.observation_space, self.action_space = expert.observation_space, expert.action_space
        self.rng = np.random.default_rng(seed)

    def predict(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        actions, _ = self.expert.predict(obs, deterministic=True)
        scaled = scale_action(self.action_space, actions)
        scaled = np.clip(scaled + self.rng.normal(0.0, self.std, scaled.shape), -1.0, 1.0)
        uniform = self.rng.random(scaled.shape[0]) < self.random_prob
        scaled[uniform] = self.rng.uniform(-1.0, 1.0, scaled[uniform].shape)
        return unscale_action(self.action_space, scaled), None


class UniformPolicy:
    """The uniformly random policy over a Box, with SB3's ``predict`` (env units); stochastic whatever is asked."""

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Box, seed: int = 0) -> None:
        self.observation_space, self.action_space = observation_space, action_space
        self.rng = np.random.default_rng(seed)

    def predict(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, None]:
        obs = np.asarray(obs)
        batch = obs.shape[0] if obs.ndim > len(self.observation_space.shape) else 1
        shape = (batch, *self.action_space.shape)
        return self.rng.uniform(self.action_space.low, self.action_space.high, shape).astype(np.float32), None


def _value_record(values: TrueValues) -> dict[str, Any]:
    def one(value: Any) -> dict[str, Any]:
        return {
            "fqe": value.q_mean,
            "true": value.mean,
            "true_se": float(np.std(value.returns) / np.sqrt(len(value.returns))),
            "mean_length": float(np.mean(value.lengths)),
        }

    return {"horizon": values.horizon, "initial": one(values.initial), "pairs": one(values.pairs)}


def _timed(folder: pathlib.Path, stage: str, started: tuple[float, float]) -> None:
    """Record a stage's wall and CPU seconds in ``timings.json`` (the machine is shared: both are kept)."""
    timings = read_json(folder / "timings.json") or {}
    timings[stage] = {"wall_s": time.time() - started[0], "cpu_s": time.process_time() - started[1]}
    write_json(folder / "timings.json", timings)


def _clock() -> tuple[float, float]:
    return time.time(), time.process_time()


def _stage(folder: pathlib.Path, env_id: str, stage: str, output: pathlib.Path, what: str, build: Any) -> None:
    """Run ``build()`` unless ``output`` is there, saying ``what`` and timing it as ``stage``."""
    if output.exists():
        return
    print(f"[{env_id}] {what}", flush=True)
    started = _clock()
    build()
    _timed(folder, stage, started)


def _ensure_policies(folder: pathlib.Path, env_id: str, sizes: dict[str, int]) -> None:
    """The expert DDPG, its dataset, BC and the DDPG stopped early, each skipped when already there."""
    expert, data = folder / "ddpg.zip", folder / "data"

    def bc() -> None:
        model = BC("MlpPolicy", None, replay_buffer=data, seed=0, device="cpu")
        model.learn(sizes["bc_steps"])
        with atomic_path(folder / "bc.zip") as tmp:
            model.save(tmp)

    steps, early = sizes["expert_steps"], sizes["early_steps"]
    _stage(folder, env_id, "ddpg", expert, f"behavioural DDPG, {steps} steps",
           lambda: train_behavioral(env_id, steps, expert, seed=0, progress_bar=False))  # fmt: skip
    _stage(folder, env_id, "dataset", data, f"noisy-expert dataset, {sizes['size']} transitions",
           lambda: make_noisy_expert(expert, sizes["size"], data, seed=1, progress_bar=False))  # fmt: skip
    _stage(folder, env_id, "bc", folder / "bc.zip", f"BC, {sizes['bc_steps']} gradient steps", bc)
    _stage(folder, env_id, "ddpg_early", folder / "ddpg_early.zip", f"behavioural DDPG stopped early, {early} steps",
           lambda: train_behavioral(env_id, early, folder / "ddpg_early.zip", seed=0, progress_bar=False))  # fmt: skip


def _evaluate(folder: pathlib.Path, env_id: str, name: str, sizes: dict[str, int]) -> dict[str, Any]:
    """FQE of one policy and its true values; :return: the record written to ``result_<name>.json``."""
    result_path = folder / f"result_{name}.json"
    recorded = read_json(result_path)
    if recorded is not None:
        return recorded
    dataset = load_dataset(folder / "data")
    buffer = dataset.buffer
    if name == "random":
        policy: Any = UniformPolicy(buffer.observation_space, buffer.action_space)
    elif name == "noisy":
        policy = NoisyPolicy(load_model(folder / "ddpg.zip", algo="ddpg", device="cpu"))
    else:
        policy = load_model(folder / f"{name}.zip", algo=None if name == "bc" else "ddpg", device="cpu")
    deterministic = name not in ("random", "noisy")
    fqe_path = folder / f"fqe_{name}.zip"
    started = _clock()
    if fqe_path.exists():
        fqe = FQE.load(fqe_path, policy=policy, replay_buffer=buffer, device="cpu")
    else:
        print(f"[{env_id}] FQE of {name}, {sizes['fqe_steps']} gradient steps", flush=True)
        fqe = FQE(policy, buffer, deterministic=deterministic, **FQE_SETTINGS)
        fqe.learn(sizes["fqe_steps"])
        with atomic_path(fqe_path) as tmp:
            fqe.save(tmp)
        _timed(folder, f"fqe_{name}", started)
    estimate = fqe.estimate()
    started = _clock()
    limited = true_values(fqe, dataset, env_id, N_SAMPLES, horizon=None, seed=0)
    unlimited = true_values(fqe, dataset, env_id, N_SAMPLES, horizon=sizes["horizon"], seed=0)
    record = {
        "env_id": env_id,
        "policy": name,
        "deterministic": deterministic,
        "sizes": sizes,
        "fqe_settings": {
            **FQE_SETTINGS,
            "learning_rate": fqe.learning_rate,
            "tau": fqe.tau,
            "target_update_interval": fqe.target_update_interval,
            "batch_size": fqe.batch_size,
            "gamma": fqe.gamma,
        },
        "estimate": {
            "initial_state_value": estimate.initial_state_value,
            "n_initial_states": estimate.n_initial_states,
            "state_action_value": estimate.state_action_value,
            "n_pairs": estimate.n_pairs,
        },
        "time_limit": _value_record(limited),
        "no_time_limit": _value_record(unlimited),
    }
    _timed(folder, f"true_values_{name}", started)
    write_json(result_path, record)
    print(f"[{env_id}] {name}: {json.dumps(record['no_time_limit'])}", flush=True)
    return record


def _ranking(values: dict[str, float]) -> str:
    return " < ".join(sorted(values, key=values.__getitem__))


def _spearman(a: dict[str, float], b: dict[str, float]) -> float:
    """Spearman's rank correlation of two scorings of the same policies (no ties among real-valued estimates)."""
    names = sorted(a)
    ranks = [np.argsort(np.argsort([scores[name] for name in names])) for scores in (a, b)]
    return float(np.corrcoef(*ranks)[0, 1])


def _bounds(folder: pathlib.Path, gamma: float) -> tuple[float, float]:
    """:func:`sb3_bcq.evaluation.value_bounds` of the env's dataset."""
    return value_bounds(load_dataset(folder / "data", verify=False).buffer.rewards, gamma)


def table(out: pathlib.Path, envs: list[str]) -> str:
    """:return: the markdown table of the finished results, with the rankings"""
    lines = [
        "| env | policy | FQE V(s0) | true V(s0), no time limit | true V(s0), time limit | FQE Q(s,a) "
        "| true Q(s,a), no time limit | true Q(s,a), time limit |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rankings = []
    for env_id in envs:
        records = [read_json(out / env_id / f"result_{name}.json") for name in POLICIES]
        records = [record for record in records if record is not None]
        low, high = _bounds(out / env_id, records[0]["fqe_settings"]["gamma"]) if records else (0.0, 0.0)
        for r in records:
            cells = [env_id, r["policy"]]
            for key in ("initial", "pairs"):
                free, limited = r["no_time_limit"][key], r["time_limit"][key]
                flag = "" if low <= free["fqe"] <= high else " (out of bounds)"
                cells += [
                    f"{free['fqe']:.1f}{flag}",
                    f"{free['true']:.1f} ± {free['true_se']:.1f}",
                    f"{limited['true']:.1f} ± {limited['true_se']:.1f}",
                ]
            lines.append("| " + " | ".join(cells) + " |")
        if len(records) == len(POLICIES):
            for key, label in (("initial", "V(s0)"), ("pairs", "Q(s,a)")):
                fqe = {r["policy"]: r["no_time_limit"][key]["fqe"] for r in records}
                true = {r["policy"]: r["no_time_limit"][key]["true"] for r in records}
                same = _ranking(fqe) == _ranking(true)
                trusted = {name: value for name, value in fqe.items() if low <= value <= high}
                pick = max(trusted, key=trusted.__getitem__) if trusted else "none"
                rankings.append(
                    f"- {env_id}, {label}: FQE ranks {_ranking(fqe)}, the true values rank {_ranking(true)}: "
                    f"{'the same order' if same else 'a different order'} (Spearman {_spearman(fqe, true):.2f}); "
                    f"FQE's pick among estimates within [{low:.0f}, {high:.0f}]: {pick}, the truly best: "
                    f"{max(true, key=true.__getitem__)}"
                )
    return "\n".join([*lines, "", *rankings])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/fqe_check", help="the results folder (default: runs/fqe_check)")
    parser.add_argument("--envs", nargs="+", default=list(SIZES), help="env ids (default: Pendulum-v1 Hopper-v5)")
    parser.add_argument("--table", action="store_true", help="only print the table of what is finished")
    parser.add_argument("--num-threads", type=int, default=1, help="torch CPU threads (default: 1)")
    args = parser.parse_args(argv)
    th.set_num_threads(args.num_threads)
    out = pathlib.Path(args.out)
    if not args.table:
        for env_id in args.envs:
            if env_id not in SIZES:
                parser.error(f"no sizes for {env_id!r}: add it to SIZES (known: {', '.join(SIZES)})")
            folder = out / env_id
            folder.mkdir(parents=True, exist_ok=True)
            started = time.time()
            _ensure_policies(folder, env_id, SIZES[env_id])
            for name in POLICIES:
                _evaluate(folder, env_id, name, SIZES[env_id])
            print(f"[{env_id}] done in {time.time() - started:.0f} s (this invocation)", flush=True)
    print(table(out, args.envs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
