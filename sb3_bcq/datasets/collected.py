"""Datasets collected by a fixed policy: Batch 3 (imitation), Batch 4 (robust imitation) and Appendix B (random).

- :func:`make_imitation` (Batch 3): an expert's transitions, no noise.
- :func:`make_noisy_expert` (Batch 4): an expert's transitions, a uniformly random action with probability 0.3,
  N(0, 0.3) noise on the others.
- :func:`make_random` (Appendix B): a uniformly random policy.

Noise is applied in SB3's scaled action space and the result clipped to [-1, 1]; buffers store those scaled actions
(the env receives them unscaled). Each dataset folder (:mod:`sb3_bcq.datasets.io`) carries its provenance and, for
restorable envs, the simulator state before each transition (:mod:`sb3_bcq.datasets.simstate`).
"""

from __future__ import annotations

import copy
import json
import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.td3.policies import Actor as TD3Actor

from sb3_bcq.common.arguments import positive_int, probability, random_seed, standard_deviation
from sb3_bcq.common.envs import box_action_space, unscale_action
from sb3_bcq.common.files import claimed_output
from sb3_bcq.common.progress import progress
from sb3_bcq.datasets.behavioral import NOISE_STREAM, check_env
from sb3_bcq.datasets.experts import load_expert
from sb3_bcq.datasets.io import MODEL_NAME, PROVENANCE_NAME, DatasetResult, file_sha256, write_dataset
from sb3_bcq.datasets.simstate import SimStateBuffer, SimStateSpec, capture, describe

PAPER_NOISY_RANDOM_PROB = 0.3  # Batch 4: "selecting actions randomly with probability 0.3"
PAPER_NOISY_STD = 0.3  # Batch 4: "adding Gaussian noise N(0, 0.3) to the remaining actions"
PAPER_NOISY_SIZE = 100_000  # Batch 4: "a dataset of 100k transitions"
PAPER_RANDOM_SIZE = 5_000  # Appendix B: "a small batch of 5000 time steps"


def _collect(
    env_id: str,
    size: int,
    choose: Callable[[np.ndarray], tuple[np.ndarray, bool]],
    seed: int,
    progress_bar: bool,
    description: str,
) -> tuple[ReplayBuffer, dict[str, np.ndarray], SimStateSpec]:
    """
    Run a policy for ``size`` steps and store every transition as SB3 would: scaled action, ``done`` = terminated
    or truncated, ``TimeLimit.truncated`` for time-limit ends (so they are not terminal), the real last observation
    as ``next_obs`` at an episode end.

    :param choose: observation -> (scaled action in [-1, 1], whether it was drawn uniformly at random)
    :return: the buffer, the per-transition extras (simulator states, ``random_action`` flags) and the state spec
    """
    env = check_env(env_id)
    action_space = box_action_space(env)
    spec = describe(env)
    buffer = ReplayBuffer(size, env.observation_space, env.action_space, device="cpu", n_envs=1)
    states = SimStateBuffer(spec, size, 1) if spec.restorable else None
    random_action = np.zeros(size, dtype=bool)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for step in progress(range(size), desc=description, disable=not progress_bar, unit="step"):
        if states is not None:
            states.record(step, 0, capture(env, spec))
        scaled, random_action[step] = choose(obs)
        next_obs, reward, terminated, truncated, _ = env.step(unscale_action(action_space, scaled))
        done = terminated or truncated
        buffer.add(
            obs[None],
            next_obs[None],
            scaled[None],
            np.array([reward], dtype=np.float32),
            np.array([done]),
            [{"TimeLimit.truncated": truncated and not terminated}],
        )
        obs = env.reset()[0] if done else next_obs
    env.close()
    extras = states.extras(size) if states is not None else {}
    return buffer, {**extras, "random_action": random_action}, spec


def _rng(seed: int) -> np.random.Generator:
    # Not default_rng(seed): gymnasium seeds the env's generator from the same integer, and equal streams would
    # correlate the noise with the env's reset states.
    return np.random.default_rng([seed, NOISE_STREAM])


class _ExpertActions:
    """
    An expert's deterministic action, scaled, as float32. A DDPG/TD3 actor on flat observations is computed in
    float64 from the observation it would see (rounded to float32) and the result rounded to float32: float32
    products round differently on other CPUs (another BLAS kernel: on one AMD EPYC, MKL's ``MKL_CBWR=COMPATIBLE``
    path changed 16% of an expert's action entries, by up to 8e-6), and MuJoCo's dynamics make such a difference a
    different dataset within an episode, so a dataset remade on another machine would not be the one its runs used.
    In float64 the same CPUs gave identical float32 actions. Other experts act through SB3's ``predict``.
    """

    def __init__(self, expert: BaseAlgorithm) -> None:
        self.expert = expert
        actor = getattr(expert.policy, "actor", None)
        flat = isinstance(getattr(actor, "features_extractor", None), FlattenExtractor)
        self._mu = copy.deepcopy(actor.mu).double().eval() if isinstance(actor, TD3Actor) and flat else None
        self.precision = "float64, rounded to float32" if self._mu is not None else "float32 (SB3's predict)"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self._mu is None:
            action, _ = self.expert.predict(obs, deterministic=True)
            return np.asarray(self.expert.policy.scale_action(action), dtype=np.float32)
        seen = th.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1), dtype=th.float64)
        with th.no_grad():
            return self._mu(seen)[0].numpy().astype(np.float32)


def _expert_record(expert: BaseAlgorithm, path: pathlib.Path | None, provenance: dict[str, Any]) -> dict[str, Any]:
    return {
        "algo": f"{type(expert).__module__}.{type(expert).__name__}",
        "policy": f"{type(expert.policy).__module__}.{type(expert.policy).__name__}",
        "path": None if path is None else str(path),
        "sha256": None if path is None else file_sha256(path),
        "file": MODEL_NAME,
        "provenance": provenance,
    }


def _write_collected(
    out: pathlib.Path,
    buffer: ReplayBuffer,
    extras: dict[str, np.ndarray],
    spec: SimStateSpec,
    provenance: dict[str, Any],
    overwrite: bool,
    expert: BaseAlgorithm | None,
    expert_file: pathlib.Path | None,
) -> dict[str, Any]:
    record = {**provenance, "sim_state": spec.to_json()}
    with tempfile.TemporaryDirectory() as tmp:
        if expert is not None and expert_file is None:
            # An expert given as a model: the dataset keeps a copy of it all the same.
            expert_file = pathlib.Path(tmp) / MODEL_NAME
            expert.save(expert_file)
        write_dataset(out, buffer, record, extras, overwrite=overwrite, model_file=expert_file)
    return json.loads((out / PROVENANCE_NAME).read_text())


def make_imitation(
    expert: str | os.PathLike | BaseAlgorithm,
    size: int,
    out: str | os.PathLike,
    env_id: str | None = None,
    seed: int = 0,
    rank: int = 0,
    overwrite: bool = False,
    progress_bar: bool = True,
) -> DatasetResult:
    """
    Batch 3 (imitation): a trained expert collects ``size`` transitions with no noise; every stored action is the
    expert's deterministic action, scaled.

    :param expert: the expert (see :func:`~sb3_bcq.datasets.experts.load_expert`)
    :param size: number of transitions (1M in the paper)
    :param out: the dataset folder
    :param env_id: the env (None: the one the expert was trained on)
    :param seed: seed of the env
    :param rank: which kept expert of an experts folder
    :param overwrite: replace an existing folder
    :param progress_bar: show a progress bar
    :return: the dataset
    """
    size, seed, out = positive_int("size", size), random_seed("seed", seed), pathlib.Path(out)
    with claimed_output(out, overwrite, folder=True):
        model, env_id, expert_provenance, path = load_expert(expert, env_id, rank)
        act = _ExpertActions(model)
        buffer, extras, spec = _collect(env_id, size, lambda obs: (act(obs), False), seed, progress_bar, "imitation")
        del extras["random_action"]
        provenance = {
            "env_id": env_id,
            "kind": "imitation",
            "paper": "Batch 3 (imitation), Section 3.2 and Appendix C",
            "noise": {"random_action_prob": 0.0, "std": 0.0},
            "seeds": {"env": seed},
            "behavioral": {**_expert_record(model, path, expert_provenance), "actions": act.precision},
        }
        record = _write_collected(out, buffer, extras, spec, provenance, overwrite, model, path)
    return DatasetResult(out, record, model)


def make_noisy_expert(
    expert: str | os.PathLike | BaseAlgorithm,
    size: int,
    out: str | os.PathLike,
    env_id: str | None = None,
    random_action_prob: float = PAPER_NOISY_RANDOM_PROB,
    noise_std: float = PAPER_NOISY_STD,
    seed: int = 0,
    rank: int = 0,
    overwrite: bool = False,
    progress_bar: bool = True,
) -> DatasetResult:
    """
    Batch 4 (robust imitation): the expert collects ``size`` transitions, "selecting actions randomly with
    probability 0.3 and adding Gaussian noise N(0, 0.3) to the remaining actions". A random action is uniform in
    the scaled range [-1, 1]; the others are ``clip(expert + N(0, σ), -1, 1)``. The per-transition flag
    ``random_action`` is stored with the data.

    :param expert: the expert (see :func:`~sb3_bcq.datasets.experts.load_expert`)
    :param size: number of transitions (100k in the paper)
    :param out: the dataset folder
    :param env_id: the env (None: the one the expert was trained on)
    :param random_action_prob: probability of a uniformly random action (0.3)
    :param noise_std: σ of the Gaussian noise on the expert's other actions (0.3)
    :param seed: seed of the env and of the noise
    :param rank: which kept expert of an experts folder
    :param overwrite: replace an existing folder
    :param progress_bar: show a progress bar
    :return: the dataset
    """
    size, seed, out = positive_int("size", size), random_seed("seed", seed), pathlib.Path(out)
    random_action_prob = probability("random_action_prob", random_action_prob)
    noise_std = standard_deviation("noise_std", noise_std)
    with claimed_output(out, overwrite, folder=True):
        model, env_id, expert_provenance, path = load_expert(expert, env_id, rank)
        rng, act = _rng(seed), _ExpertActions(model)
        action_dim = get_action_dim(model.action_space)

        def choose(obs: np.ndarray) -> tuple[np.ndarray, bool]:
            if rng.random() < random_action_prob:
                return rng.uniform(-1.0, 1.0, action_dim).astype(np.float32), True
            noisy = act(obs) + rng.normal(0.0, noise_std, action_dim)
            return np.clip(noisy, -1.0, 1.0).astype(np.float32), False

        buffer, extras, spec = _collect(env_id, size, choose, seed, progress_bar, "noisy-expert")
        provenance = {
            "env_id": env_id,
            "kind": "noisy-expert",
            "paper": "Batch 4 (robust imitation), Appendix C",
            "noise": {
                "random_action_prob": random_action_prob,
                "random_action": "uniform in the scaled range [-1, 1]",
                "std": noise_std,
                "space": "scaled [-1, 1], clipped",
                "random_actions_taken": int(extras["random_action"].sum()),
            },
            "seeds": {"env": seed, "noise": [seed, NOISE_STREAM]},
            "behavioral": {**_expert_record(model, path, expert_provenance), "actions": act.precision},
        }
        record = _write_collected(out, buffer, extras, spec, provenance, overwrite, model, path)
    return DatasetResult(out, record, model)


def make_random(
    env_id: str,
    size: int,
    out: str | os.PathLike,
    seed: int = 0,
    overwrite: bool = False,
    progress_bar: bool = True,
) -> DatasetResult:
    """
    Appendix B: ``size`` transitions of a uniformly random policy (5000 on Pendulum and Reacher in the paper).
    Actions are uniform in the scaled range [-1, 1], i.e. uniform over the env's bounded Box.

    :param env_id: gymnasium id
    :param size: number of transitions (5000)
    :param out: the dataset folder
    :param seed: seed of the env and of the actions
    :param overwrite: replace an existing folder
    :param progress_bar: show a progress bar
    :return: the dataset
    """
    size, seed, out = positive_int("size", size), random_seed("seed", seed), pathlib.Path(out)
    with claimed_output(out, overwrite, folder=True):
        probe = check_env(env_id)
        action_dim = get_action_dim(probe.action_space)
        probe.close()
        rng = _rng(seed)
        buffer, extras, spec = _collect(
            env_id,
            size,
            lambda obs: (rng.uniform(-1.0, 1.0, action_dim).astype(np.float32), True),
            seed,
            progress_bar,
            "random",
        )
        del extras["random_action"]
        provenance = {
            "env_id": env_id,
            "kind": "random",
            "paper": "Appendix B (random behavioural policy)",
            "noise": {"random_action_prob": 1.0, "random_action": "uniform in the scaled range [-1, 1]"},
            "seeds": {"env": seed, "actions": [seed, NOISE_STREAM]},
            "behavioral": {"algo": "uniform random policy"},
        }
        record = _write_collected(out, buffer, extras, spec, provenance, overwrite, None, None)
    return DatasetResult(out, record, None)
