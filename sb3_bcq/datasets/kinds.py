"""The paper's datasets, one function per kind, all collected by SB3's own ``DDPG``.

- :func:`train_behavioral`, :func:`train_experts` (Batch 3's experts): DDPGs trained with N(0, 0.1) exploration;
  the best M of K seeds by evaluation return.
- :func:`make_fixed` (Batch 1, Section 3.2, Appendix C): every transition of a DDPG trained with N(0, 0.5) noise.
- :func:`run_concurrent` (Batch 2): a DDPG with N(0, 0.1) noise learns online while offline learners train on the
  same growing buffer; its final buffer is kept as a dataset.
- :func:`make_imitation` (Batch 3): an expert's transitions, no noise.
- :func:`make_noisy_expert` (Batch 4): an expert's transitions, a uniformly random action with probability 0.3,
  N(0, 0.3) noise on the others.
- :func:`make_random` (Appendix B): a uniformly random policy.

Noise is applied in SB3's scaled action space and the result clipped to [-1, 1]; buffers store those scaled actions
(the env receives them unscaled). Every dataset folder (see :mod:`sb3_bcq.datasets.io`) carries its provenance and,
for restorable envs, the simulator state before each transition (:mod:`sb3_bcq.datasets.simstate`).

Behavioural training (``train_behavioral``, ``make_fixed``, ``run_concurrent``) checkpoints into ``<out>.partial/``
every ``checkpoint_freq`` steps, at an episode boundary; calling again with the same settings resumes from there
(``resume=False`` starts over). The final outputs are written only at the end, atomically.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import DDPG
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.vec_env import DummyVecEnv
from tqdm.auto import tqdm

from sb3_bcq.common.buffers import n_transitions
from sb3_bcq.datasets.behavioral import (
    NOISE_STREAM,
    check_env,
    make_behavioral_ddpg,
    make_vec_env,
    paper_learning_starts,
)
from sb3_bcq.datasets.io import (
    MODEL_NAME,
    building,
    check_output,
    file_sha256,
    package_versions,
    utc_now,
    write_dataset,
    write_json,
)
from sb3_bcq.datasets.simstate import INFO_KEY, SimStateBuffer, SimStateSpec, capture, describe

# Section 3.2 and Appendix C.
PAPER_STEPS = 1_000_000
PAPER_FIXED_STD = 0.5  # Batch 1: "large amounts of Gaussian noise, N(0, 0.5)"
PAPER_EXPLORATION_STD = 0.1  # Table 1's exploration policy; Batch 2's behavioural DDPG; the experts
PAPER_NOISY_RANDOM_PROB = 0.3  # Batch 4: "selecting actions randomly with probability 0.3"
PAPER_NOISY_STD = 0.3  # Batch 4: "adding Gaussian noise N(0, 0.3) to the remaining actions"
PAPER_NOISY_SIZE = 100_000  # Batch 4: "a dataset of 100k transitions"
PAPER_RANDOM_SIZE = 5_000  # Appendix B: "a small batch of 5000 time steps"
PAPER_N_EXPERTS = 15  # Batch 3: "we train DDPG across 15 seeds,
PAPER_KEEP_EXPERTS = 5  # and select the 5 top performing seeds as the expert policies"
PAPER_EVAL_FREQ = 5_000  # Appendix C: "evaluations every 5000 time steps,
PAPER_EVAL_EPISODES = 10  # where an evaluation measures the average reward from 10 episodes with no exploration noise"
# Evaluation envs are seeded seed + 100, as in the author's code, so they never replay the training env's episodes.
EVAL_SEED_OFFSET = 100
DEFAULT_CHECKPOINT_FREQ = 50_000
EXPERTS_INDEX = "experts.json"
PARTIAL_SUFFIX = ".partial"


# --------------------------------------------------------------------------------------------------------------------
# Argument checks: every one raises before anything is trained or written.


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _probability(name: str, value: float) -> float:
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return float(value)


def _std(name: str, value: float) -> float:
    if not float(value) >= 0.0 or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite non-negative standard deviation, got {value!r}")
    return float(value)


def _seed(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value < 2**31:
        raise ValueError(f"seed must be an integer in [0, 2**31), got {value!r}")
    return int(value)


def _partial_dir(out: pathlib.Path) -> pathlib.Path:
    return out.with_name(out.name + PARTIAL_SUFFIX)


def _unscale(space: spaces.Box, scaled: np.ndarray) -> np.ndarray:
    """[-1, 1] -> [low, high], SB3's ``unscale_action``."""
    return (space.low + 0.5 * (scaled + 1.0) * (space.high - space.low)).astype(space.dtype)


def _jsonable(value: Any) -> Any:
    """Settings as they are recorded (and compared on resume): JSON types, anything else by its repr."""
    if isinstance(value, dict):
        return {str(key): _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic):
        return value.item()
    return repr(value)


# --------------------------------------------------------------------------------------------------------------------
# Evaluation


def _eval_env(env_id: str) -> DummyVecEnv:
    return DummyVecEnv([lambda: Monitor(gym.make(env_id))])


def evaluate(
    model: Any, env: DummyVecEnv, n_eval_episodes: int = PAPER_EVAL_EPISODES, seed: int | None = None
) -> dict[str, Any]:
    """
    Appendix C's evaluation: the average return of ``n_eval_episodes`` episodes with no exploration noise.

    :param model: anything with SB3's ``predict`` (DDPG, BCQ, the baselines)
    :param env: the evaluation env (a one-env ``DummyVecEnv`` of Monitor-wrapped envs)
    :param n_eval_episodes: number of episodes
    :param seed: seed of the env for this evaluation (the same seed gives every agent the same start states)
    :return: ``returns``, ``lengths``, ``mean_return``, ``std_return``
    """
    if seed is not None:
        env.seed(seed)
    returns, lengths = evaluate_policy(
        model, env, n_eval_episodes=n_eval_episodes, deterministic=True, return_episode_rewards=True, warn=False
    )
    return {
        "returns": [float(value) for value in returns],
        "lengths": [int(value) for value in lengths],
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
    }


def _write_evaluations(path: pathlib.Path, history: dict[str, list]) -> None:
    """SB3's ``EvalCallback`` layout: ``timesteps`` (n,), ``results`` and ``ep_lengths`` (n, episodes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.npz")
    np.savez(
        tmp,
        timesteps=np.asarray(history["timesteps"], dtype=np.int64),
        results=np.asarray(history["results"], dtype=np.float64),
        ep_lengths=np.asarray(history["ep_lengths"], dtype=np.int64),
    )
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------------------------------
# Behavioural training with simulator states and checkpoints


class _BehavioralCallback(BaseCallback):
    """
    Stops the DDPG after exactly ``max_steps`` transitions, records the simulator state before each one, and
    checkpoints at episode boundaries.

    SB3 calls ``on_step`` after ``env.step`` but before storing the transition, so the row this step will take in
    the buffer is ``replay_buffer.pos``, and returning False drops the step that would exceed ``max_steps``: SB3's
    ``learn`` with episodic training would otherwise run on to the end of the current episode.
    """

    def __init__(self, run: _BehavioralRun) -> None:
        super().__init__()
        self.run = run
        self.last_checkpoint = 0

    def _on_training_start(self) -> None:
        self.last_checkpoint = self.model.num_timesteps

    def _on_step(self) -> bool:
        if self.model.num_timesteps > self.run.steps:
            return False
        if self.run.states is not None:
            row = self.model.replay_buffer.pos
            for column, info in enumerate(self.locals["infos"]):
                self.run.states.record(row, column, info[INFO_KEY])
        return True

    def _on_rollout_start(self) -> None:
        # After the previous rollout's training: the model has learnt from everything in the buffer. Checkpoint
        # only at an episode boundary, so that a resumed run, which starts a new episode, leaves no cut episode.
        run, buffer = self.run, self.model.replay_buffer
        steps = self.model.num_timesteps
        if run.checkpoint_freq <= 0 or steps - self.last_checkpoint < run.checkpoint_freq or steps >= run.steps:
            return
        last = (buffer.pos - 1) % buffer.buffer_size
        if (buffer.pos > 0 or buffer.full) and bool(np.all(buffer.dones[last] > 0.5)):
            run.save_checkpoint()
            self.last_checkpoint = steps


class _BehavioralRun:
    """
    One behavioural DDPG training run that can be checkpointed and resumed: the model, its replay buffer, the
    simulator states aligned with the buffer's rows, and whatever a caller adds through ``save_extra`` /
    ``load_extra`` (the concurrent learners).

    :param env_id: gymnasium id
    :param steps: env steps (= transitions) to train for
    :param seed: seed of the model, the env and the noise
    :param partial: the checkpoint folder (``<out>.partial``)
    :param config: the settings a checkpoint must match to be resumed
    :param model_kwargs: arguments of :func:`make_behavioral_ddpg`
    :param record_states: record simulator states (when the env is restorable)
    :param checkpoint_freq: checkpoint every this many env steps (0: never)
    :param resume: resume from a checkpoint in ``partial`` (False: discard it)
    :param device: torch device
    """

    def __init__(
        self,
        env_id: str,
        steps: int,
        seed: int,
        partial: pathlib.Path,
        config: dict[str, Any],
        model_kwargs: dict[str, Any],
        record_states: bool,
        checkpoint_freq: int,
        resume: bool,
        device: str,
    ) -> None:
        if checkpoint_freq < 0:
            raise ValueError(f"checkpoint_freq must be non-negative (0: never), got {checkpoint_freq}")
        self.env_id, self.steps, self.seed = env_id, steps, seed
        self.partial = partial
        self.config = _jsonable(config)
        self.model_kwargs = model_kwargs
        self.checkpoint_freq = checkpoint_freq
        self.resume = resume
        self.device = device
        probe = check_env(env_id)
        self.spec: SimStateSpec = describe(probe)
        probe.close()
        self.record_states = record_states and self.spec.restorable
        self.model: DDPG
        self.states: SimStateBuffer | None = None
        self.resumed_at: list[int] = []
        self.save_extra: Callable[[pathlib.Path], dict[str, Any]] | None = None
        self.load_extra: Callable[[pathlib.Path, dict[str, Any]], None] | None = None

    @property
    def checkpoint_dir(self) -> pathlib.Path:
        return self.partial / "checkpoint"

    def _checkpoint_state(self) -> dict[str, Any] | None:
        # A swap interrupted between its two renames leaves the previous checkpoint as "checkpoint.old".
        old = self.partial / "checkpoint.old"
        if not self.checkpoint_dir.exists() and old.exists():
            os.replace(old, self.checkpoint_dir)
        state_file = self.checkpoint_dir / "state.json"
        if not state_file.is_file():
            return None
        state = json.loads(state_file.read_text())
        if state["config"] != self.config:
            changed = sorted(
                key
                for key in set(state["config"]) | set(self.config)
                if state["config"].get(key) != self.config.get(key)
            )
            raise ValueError(
                f"{str(self.partial)!r} holds a checkpoint of a run with other settings ({', '.join(changed)} differ); "
                "rerun with the same settings to resume it, or pass resume=False (--no-resume) to discard it"
            )
        return state

    def setup(self) -> None:
        """Create the model, or load it from the checkpoint."""
        if not self.resume:
            shutil.rmtree(self.partial, ignore_errors=True)
        state = self._checkpoint_state()
        env = make_vec_env(self.env_id)
        if state is None:
            self.model = make_behavioral_ddpg(env, seed=self.seed, device=self.device, **self.model_kwargs)
            if self.record_states:
                self.states = SimStateBuffer(self.spec, self.model.replay_buffer.buffer_size, 1)
            return
        folder = self.checkpoint_dir
        # buffer_size=1: do not allocate a second full buffer before the checkpointed one replaces it.
        self.model = DDPG.load(folder / "model.zip", env=env, device=self.device, buffer_size=1)
        self.model.load_replay_buffer(folder / "replay_buffer.pkl")
        self.model.buffer_size = self.model.replay_buffer.buffer_size
        if self.record_states:
            self.states = SimStateBuffer(self.spec, self.model.buffer_size, 1)
            with np.load(folder / "sim_states.npz", allow_pickle=False) as arrays:
                self.states.load_state_dict(dict(arrays))
        # A resumed run starts a new episode; reseed so that it is not a replay of the first one.
        self.model.set_random_seed(self.seed + self.model.num_timesteps)
        self.resumed_at = [*state["resumed_at"], int(self.model.num_timesteps)]
        if self.load_extra is not None:
            self.load_extra(folder, state["extra"])

    def save_checkpoint(self) -> None:
        """Write the checkpoint under a new name, then swap it in: the old one stays valid until the new one is."""
        new, old = self.partial / "checkpoint.new", self.partial / "checkpoint.old"
        shutil.rmtree(new, ignore_errors=True)
        new.mkdir(parents=True)
        self.model.save(new / "model.zip")
        self.model.save_replay_buffer(new / "replay_buffer.pkl")
        if self.states is not None:
            np.savez(new / "sim_states.npz", **self.states.state_dict())
        extra = self.save_extra(new) if self.save_extra is not None else {}
        write_json(
            new / "state.json",
            {
                "config": self.config,
                "num_timesteps": int(self.model.num_timesteps),
                "resumed_at": self.resumed_at,
                "extra": extra,
                "saved": utc_now(),
            },
        )
        if self.checkpoint_dir.exists():
            os.replace(self.checkpoint_dir, old)
        os.replace(new, self.checkpoint_dir)
        shutil.rmtree(old, ignore_errors=True)

    def learn(self, callbacks: Sequence[BaseCallback], progress_bar: bool) -> None:
        """Train until ``steps`` transitions, then checkpoint (so that a failure while writing loses no training)."""
        remaining = self.steps - self.model.num_timesteps
        if remaining > 0:
            self.model.learn(
                remaining,
                callback=[_BehavioralCallback(self), *callbacks],
                reset_num_timesteps=not self.resumed_at,
                progress_bar=progress_bar,
            )
            # The refused step past ``steps`` was counted by SB3 but never stored.
            self.model.num_timesteps = min(self.model.num_timesteps, self.steps)
            if self.model.num_timesteps < self.steps:
                raise RuntimeError(
                    f"training stopped after {self.model.num_timesteps} of {self.steps} steps (a callback returned "
                    "False); nothing was written"
                )
            if self.checkpoint_freq > 0:
                self.save_checkpoint()

    def extras(self) -> dict[str, np.ndarray]:
        """:return: the simulator states of the buffer's transitions (empty when the env is not restorable)"""
        if self.states is None:
            return {}
        buffer = self.model.replay_buffer
        return self.states.extras(buffer.buffer_size if buffer.full else buffer.pos)

    def behavioral_record(self) -> dict[str, Any]:
        """The provenance of the behavioural model."""
        model = self.model
        return {
            "algo": f"{type(model).__module__}.{type(model).__name__}",
            "policy": f"{type(model.policy).__module__}.{type(model.policy).__name__}",
            "steps": int(model.num_timesteps),
            "settings": self.config,
            "learning_starts": int(model.learning_starts),
            "resumed_at": self.resumed_at,
        }

    def finish(self) -> None:
        """Remove the checkpoint once the outputs are in place."""
        shutil.rmtree(self.partial, ignore_errors=True)


def _as_callbacks(callback: MaybeCallback) -> list[BaseCallback]:
    if callback is None:
        return []
    if isinstance(callback, list):
        return list(callback)
    if isinstance(callback, BaseCallback):
        return [callback]
    raise TypeError("callback must be an SB3 BaseCallback or a list of them")


def _model_kwargs(
    paper: bool,
    exploration_std: float,
    learning_starts: int | None,
    buffer_size: int,
    net_arch: list[int] | None,
    ddpg_kwargs: dict[str, Any] | None,
) -> dict[str, Any]:
    return {
        "paper": paper,
        "exploration_std": exploration_std,
        "learning_starts": learning_starts,
        "buffer_size": buffer_size,
        "net_arch": None if net_arch is None else list(net_arch),
        **(ddpg_kwargs or {}),
    }


def _settings(env_id: str, model_kwargs: dict[str, Any], **more: Any) -> dict[str, Any]:
    """The run's settings as recorded; ``learning_starts`` resolved to the value used."""
    settings = {"env_id": env_id, **model_kwargs, **more}
    if settings.get("learning_starts") is None:
        settings["learning_starts"] = paper_learning_starts(env_id) if model_kwargs.get("paper", True) else 100
    return settings


# --------------------------------------------------------------------------------------------------------------------
# Results


@dataclass
class DatasetResult:
    """
    :param path: the dataset folder
    :param provenance: its provenance
    :param model: the behavioural model that collected it (a trained DDPG or the expert; None for ``random``)
    """

    path: pathlib.Path
    provenance: dict[str, Any]
    model: BaseAlgorithm | None = None


@dataclass
class BehavioralResult:
    """
    :param path: the saved ``.zip``
    :param model: the trained DDPG
    :param evaluation: its final evaluation (Appendix C: deterministic, ``n_eval_episodes`` episodes)
    """

    path: pathlib.Path
    model: DDPG
    evaluation: dict[str, Any]


@dataclass
class ExpertsResult:
    """
    :param path: the experts folder (``seed_<s>.zip`` each, and ``experts.json``)
    :param ranking: every seed with its evaluation, best first
    :param kept: the paths of the kept experts, best first
    """

    path: pathlib.Path
    ranking: list[dict[str, Any]]
    kept: list[pathlib.Path]


@dataclass
class ConcurrentResult:
    """
    :param path: the run folder
    :param evaluations: per agent (``behavioral`` and each learner), SB3's evaluation arrays as lists
    :param dataset: the final buffer's dataset folder
    :param learners: the trained offline learners, by name
    :param model: the behavioural DDPG
    """

    path: pathlib.Path
    evaluations: dict[str, dict[str, list]]
    dataset: pathlib.Path
    learners: dict[str, BaseAlgorithm] = field(default_factory=dict)
    model: DDPG | None = None


# --------------------------------------------------------------------------------------------------------------------
# Behavioural agents and experts


def _save_zip(model: BaseAlgorithm, path: pathlib.Path) -> None:
    """``model.save`` to a temporary name, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.zip")
    model.save(tmp)
    os.replace(tmp, path)


def train_behavioral(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    seed: int = 0,
    exploration_std: float = PAPER_EXPLORATION_STD,
    paper: bool = True,
    learning_starts: int | None = None,
    buffer_size: int | None = None,
    net_arch: list[int] | None = None,
    n_eval_episodes: int = PAPER_EVAL_EPISODES,
    checkpoint_freq: int = DEFAULT_CHECKPOINT_FREQ,
    resume: bool = True,
    overwrite: bool = False,
    progress_bar: bool = True,
    callback: MaybeCallback = None,
    device: str = "cpu",
    ddpg_kwargs: dict[str, Any] | None = None,
) -> BehavioralResult:
    """
    Train one behavioural DDPG (Appendix D) and save it as an SB3 ``.zip``, with its provenance beside it
    (``<out without .zip>.json``) and inside it (the model's ``behavioral_provenance`` attribute).

    :param env_id: gymnasium id
    :param steps: env steps (1M in the paper)
    :param out: the ``.zip`` to write
    :param seed: seed of the model, the env and the noise; evaluation uses ``seed + 100``
    :param exploration_std: σ of the Gaussian exploration noise (0.1, Table 1)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings
    :param learning_starts: uniformly random warm-up steps (None: 10k HalfCheetah, 1k otherwise)
    :param buffer_size: replay buffer size (None: ``min(steps, 1M)``)
    :param net_arch: hidden sizes (None: 400-300)
    :param n_eval_episodes: episodes of the final evaluation (10, Appendix C)
    :param checkpoint_freq: checkpoint every this many steps into ``<out>.partial`` (0: never)
    :param resume: resume from a checkpoint of the same settings (False: start over)
    :param overwrite: replace an existing ``out``
    :param progress_bar: show SB3's progress bar
    :param callback: further SB3 callbacks for ``learn``
    :param device: torch device
    :param ddpg_kwargs: further ``DDPG`` arguments
    :return: the path, the model and its final evaluation
    """
    out = pathlib.Path(out)
    if out.suffix != ".zip":
        raise ValueError(f"the behavioural model is an SB3 .zip: {str(out)!r} must end in .zip")
    steps, seed = _positive_int("steps", steps), _seed(seed)
    n_eval_episodes = _positive_int("n_eval_episodes", n_eval_episodes)
    exploration_std = _std("exploration_std", exploration_std)
    check_output(out, overwrite, folder=False)
    buffer_size = min(steps, PAPER_STEPS) if buffer_size is None else _positive_int("buffer_size", buffer_size)
    model_kwargs = _model_kwargs(paper, exploration_std, learning_starts, buffer_size, net_arch, ddpg_kwargs)
    config = _settings(env_id, model_kwargs, kind="behavioral", steps=steps, seed=seed)
    run = _BehavioralRun(
        env_id, steps, seed, _partial_dir(out), config, model_kwargs, False, checkpoint_freq, resume, device
    )
    run.setup()
    run.learn(_as_callbacks(callback), progress_bar)
    evaluation = evaluate(run.model, _eval_env(env_id), n_eval_episodes, seed + EVAL_SEED_OFFSET)
    provenance = {
        "env_id": env_id,
        "kind": "behavioral",
        "seed": seed,
        "exploration": {"distribution": "gaussian", "std": exploration_std, "space": "scaled [-1, 1], clipped"},
        **run.behavioral_record(),
        "evaluation": {"seed": seed + EVAL_SEED_OFFSET, "deterministic": True, **evaluation},
        "versions": package_versions(),
        "created": utc_now(),
    }
    run.model.behavioral_provenance = _jsonable(provenance)  # saved in the .zip, restored by DDPG.load
    check_output(out, overwrite, folder=False)
    _save_zip(run.model, out)
    write_json(out.with_suffix(".json"), {**provenance, "file": out.name, "sha256": file_sha256(out)})
    run.finish()
    return BehavioralResult(out, run.model, evaluation)


def train_experts(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    n_seeds: int = PAPER_N_EXPERTS,
    keep: int = PAPER_KEEP_EXPERTS,
    first_seed: int = 0,
    overwrite: bool = False,
    **kwargs: Any,
) -> ExpertsResult:
    """
    Batch 3's experts: train DDPG on ``n_seeds`` seeds and keep the ``keep`` best by final evaluation return.

    Each seed is saved as ``<out>/seed_<s>.zip`` as soon as it is trained; a rerun skips the seeds already saved
    (and resumes a seed's checkpoint), so an interrupted selection continues. ``<out>/experts.json`` (written last)
    ranks all seeds and lists the kept ones.

    :param env_id: gymnasium id
    :param steps: env steps per seed (1M)
    :param out: the experts folder
    :param n_seeds: K, seeds to train (15)
    :param keep: M, best seeds kept (5)
    :param first_seed: the seeds are ``first_seed .. first_seed + n_seeds - 1``
    :param overwrite: retrain every seed and replace the folder's contents
    :param kwargs: further arguments of :func:`train_behavioral`
    :return: the ranking and the kept experts
    """
    n_seeds, keep = _positive_int("n_seeds", n_seeds), _positive_int("keep", keep)
    if keep > n_seeds:
        raise ValueError(f"cannot keep {keep} experts out of {n_seeds} seeds")
    first_seed = _seed(first_seed)
    _seed(first_seed + n_seeds - 1)
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{str(out)!r} exists and is not a folder")
    check_output(out / EXPERTS_INDEX, overwrite)
    check_env(env_id).close()
    ranking = []
    for seed in range(first_seed, first_seed + n_seeds):
        path = out / f"seed_{seed}.zip"
        record_path = path.with_suffix(".json")
        if path.is_file() and record_path.is_file() and not overwrite:
            record = json.loads(record_path.read_text())
            if record.get("env_id") != env_id or record.get("steps") != steps:
                raise ValueError(
                    f"{str(path)!r} is an expert of another run ({record.get('env_id')}, {record.get('steps')} steps)"
                )
            evaluation = record["evaluation"]
        else:
            evaluation = train_behavioral(env_id, steps, path, seed=seed, overwrite=overwrite, **kwargs).evaluation
        ranking.append(
            {
                "seed": seed,
                "path": path.name,
                "mean_return": evaluation["mean_return"],
                "std_return": evaluation["std_return"],
            }
        )
    ranking.sort(key=lambda entry: entry["mean_return"], reverse=True)
    index = {
        "env_id": env_id,
        "steps": steps,
        "n_seeds": n_seeds,
        "keep": keep,
        "selection": "best final evaluation return (deterministic, evaluation env seeded seed + 100)",
        "ranking": ranking,
        "kept": [entry["path"] for entry in ranking[:keep]],
        "versions": package_versions(),
        "created": utc_now(),
    }
    write_json(out / EXPERTS_INDEX, index)
    return ExpertsResult(out, ranking, [out / name for name in index["kept"]])


def load_expert(
    expert: str | os.PathLike | BaseAlgorithm, env_id: str | None = None, rank: int = 0, device: str = "cpu"
) -> tuple[BaseAlgorithm, str, dict[str, Any], pathlib.Path | None]:
    """
    Load an expert and check it against the env.

    :param expert: an SB3 DDPG/TD3 ``.zip``, an experts folder written by :func:`train_experts` (its kept expert
        of rank ``rank``), or a loaded model
    :param env_id: the env to collect in; None: the env the expert's provenance names
    :param rank: which kept expert of a folder (0: the best)
    :param device: torch device
    :return: the model, the env id, the expert's provenance (empty if unknown) and its file
    """
    path: pathlib.Path | None = None
    if isinstance(expert, BaseAlgorithm):
        model = expert
    else:
        path = pathlib.Path(expert)
        if path.is_dir():
            index_file = path / EXPERTS_INDEX
            if not index_file.is_file():
                raise FileNotFoundError(f"{str(path)!r} is a folder without {EXPERTS_INDEX}: pass an expert .zip")
            kept = json.loads(index_file.read_text())["kept"]
            if not 0 <= rank < len(kept):
                raise ValueError(f"rank must be in [0, {len(kept)}) for {str(path)!r}, got {rank}")
            path = path / kept[rank]
        if not path.is_file():
            raise FileNotFoundError(f"no expert at {str(path)!r}")
        try:
            # buffer_size=1: acting needs no replay buffer.
            model = DDPG.load(path, device=device, buffer_size=1)
        except Exception as error:
            raise ValueError(f"{str(path)!r} is not an SB3 DDPG/TD3 model: {error}") from error
    provenance = dict(getattr(model, "behavioral_provenance", None) or {})
    if not provenance and path is not None and path.with_suffix(".json").is_file():
        provenance = json.loads(path.with_suffix(".json").read_text())
    trained_on = provenance.get("env_id")
    if env_id is None:
        if trained_on is None:
            raise ValueError("the expert does not record the env it was trained on: pass env_id (--env)")
        env_id = trained_on
    elif trained_on is not None and trained_on != env_id:
        raise ValueError(f"the expert was trained on {trained_on}, not on {env_id}")
    env = check_env(env_id)
    for name in ("observation_space", "action_space"):
        if getattr(model, name) != getattr(env, name):
            env.close()
            raise ValueError(
                f"the expert was trained on another env: its {name.replace('_', ' ')} is {getattr(model, name)}, "
                f"{env_id}'s is {getattr(env, name)}"
            )
    env.close()
    return model, env_id, provenance, path


# --------------------------------------------------------------------------------------------------------------------
# Collection with a fixed policy (imitation, noisy expert, random)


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
    spec = describe(env)
    buffer = ReplayBuffer(size, env.observation_space, env.action_space, device="cpu", n_envs=1)
    states = SimStateBuffer(spec, size, 1) if spec.restorable else None
    random_action = np.zeros(size, dtype=bool)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for step in tqdm(range(size), desc=description, disable=not progress_bar, unit="step"):
        if states is not None:
            states.record(step, 0, capture(env, spec))
        scaled, random_action[step] = choose(obs)
        next_obs, reward, terminated, truncated, _ = env.step(_unscale(env.action_space, scaled))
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


def _expert_action(expert: BaseAlgorithm, obs: np.ndarray) -> np.ndarray:
    action, _ = expert.predict(obs, deterministic=True)
    return np.asarray(expert.policy.scale_action(action), dtype=np.float32)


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
    return json.loads((out / "provenance.json").read_text())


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

    :param expert: the expert (see :func:`load_expert`)
    :param size: number of transitions (1M in the paper)
    :param out: the dataset folder
    :param env_id: the env (None: the one the expert was trained on)
    :param seed: seed of the env
    :param rank: which kept expert of an experts folder
    :param overwrite: replace an existing folder
    :param progress_bar: show a progress bar
    :return: the dataset
    """
    size, seed, out = _positive_int("size", size), _seed(seed), pathlib.Path(out)
    check_output(out, overwrite, folder=True)
    model, env_id, expert_provenance, path = load_expert(expert, env_id, rank)
    buffer, extras, spec = _collect(
        env_id, size, lambda obs: (_expert_action(model, obs), False), seed, progress_bar, "imitation"
    )
    del extras["random_action"]
    provenance = {
        "env_id": env_id,
        "kind": "imitation",
        "paper": "Batch 3 (imitation), Section 3.2 and Appendix C",
        "noise": {"random_action_prob": 0.0, "std": 0.0},
        "seeds": {"env": seed},
        "behavioral": _expert_record(model, path, expert_provenance),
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

    :param expert: the expert (see :func:`load_expert`)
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
    size, seed, out = _positive_int("size", size), _seed(seed), pathlib.Path(out)
    random_action_prob = _probability("random_action_prob", random_action_prob)
    noise_std = _std("noise_std", noise_std)
    check_output(out, overwrite, folder=True)
    model, env_id, expert_provenance, path = load_expert(expert, env_id, rank)
    rng = _rng(seed)
    action_dim = int(np.prod(model.action_space.shape))

    def choose(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        if rng.random() < random_action_prob:
            return rng.uniform(-1.0, 1.0, action_dim).astype(np.float32), True
        noisy = _expert_action(model, obs) + rng.normal(0.0, noise_std, action_dim)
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
        "behavioral": _expert_record(model, path, expert_provenance),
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
    size, seed, out = _positive_int("size", size), _seed(seed), pathlib.Path(out)
    check_output(out, overwrite, folder=True)
    probe = check_env(env_id)
    action_dim = int(np.prod(probe.action_space.shape))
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


# --------------------------------------------------------------------------------------------------------------------
# Batch 1: fixed buffer


def make_fixed(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    seed: int = 0,
    exploration_std: float = PAPER_FIXED_STD,
    paper: bool = True,
    learning_starts: int | None = None,
    net_arch: list[int] | None = None,
    checkpoint_freq: int = DEFAULT_CHECKPOINT_FREQ,
    resume: bool = True,
    overwrite: bool = False,
    progress_bar: bool = True,
    callback: MaybeCallback = None,
    device: str = "cpu",
    ddpg_kwargs: dict[str, Any] | None = None,
) -> DatasetResult:
    """
    Batch 1 (fixed buffer): train a DDPG for ``steps`` steps with N(0, 0.5) exploration noise and keep every
    transition it experienced: its own SB3 replay buffer (``buffer_size = steps``, nothing overwritten) is the
    dataset, the trained DDPG is saved with it.

    :param env_id: gymnasium id
    :param steps: env steps = transitions (1M)
    :param out: the dataset folder
    :param seed: seed of the DDPG, the env and the noise
    :param exploration_std: σ of the exploration noise (0.5, Batch 1)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings
    :param learning_starts: uniformly random warm-up steps (None: 10k HalfCheetah, 1k otherwise)
    :param net_arch: hidden sizes (None: 400-300)
    :param checkpoint_freq: checkpoint every this many steps into ``<out>.partial`` (0: never)
    :param resume: resume from a checkpoint of the same settings (False: start over)
    :param overwrite: replace an existing folder
    :param progress_bar: show SB3's progress bar
    :param callback: further SB3 callbacks for ``learn``
    :param device: torch device
    :param ddpg_kwargs: further ``DDPG`` arguments
    :return: the dataset, with the trained DDPG
    """
    steps, seed, out = _positive_int("steps", steps), _seed(seed), pathlib.Path(out)
    exploration_std = _std("exploration_std", exploration_std)
    check_output(out, overwrite, folder=True)
    model_kwargs = _model_kwargs(paper, exploration_std, learning_starts, steps, net_arch, ddpg_kwargs)
    config = _settings(env_id, model_kwargs, kind="fixed", steps=steps, seed=seed)
    run = _BehavioralRun(
        env_id, steps, seed, _partial_dir(out), config, model_kwargs, True, checkpoint_freq, resume, device
    )
    run.setup()
    run.learn(_as_callbacks(callback), progress_bar)
    model_file = run.partial / MODEL_NAME
    _save_zip(run.model, model_file)
    provenance = {
        "env_id": env_id,
        "kind": "fixed",
        "paper": "Batch 1 (fixed buffer), Section 3.2 and Appendix C",
        "noise": {
            "distribution": "gaussian",
            "std": exploration_std,
            "space": "scaled [-1, 1], clipped",
            "uniform_warmup_steps": int(run.model.learning_starts),
        },
        "seeds": {"seed": seed},
        "behavioral": {**run.behavioral_record(), "file": MODEL_NAME},
        "sim_state": run.spec.to_json(),
    }
    write_dataset(out, run.model.replay_buffer, provenance, run.extras(), overwrite=overwrite, model_file=model_file)
    run.finish()
    return DatasetResult(out, json.loads((out / "provenance.json").read_text()), run.model)


# --------------------------------------------------------------------------------------------------------------------
# Batch 2: concurrent learning

LEARNERS: dict[str, type[BaseAlgorithm]] = {}
# Offline baselines (sb3_bcq.baselines) registered by name when that package provides them.
_BASELINE_NAMES = {"ddpg": "OfflineDDPG", "dqn": "DiscretizedDQN", "bc": "BC", "vae_bc": "VAEBC"}


def register_learner(name: str, cls: type[BaseAlgorithm]) -> None:
    """
    Make an offline algorithm available to :func:`run_concurrent` (and ``--learners``) by name. It is built as
    ``cls("MlpPolicy", env, replay_buffer=buffer, seed=seed, device=device, **kwargs)`` and trained with
    ``train(gradient_steps, batch_size)`` on a buffer that grows.

    :param name: the name
    :param cls: the algorithm class
    """
    LEARNERS[name] = cls


def available_learners() -> dict[str, type[BaseAlgorithm]]:
    """:return: the learners by name: ``bcq`` and every baseline that ``sb3_bcq.baselines`` provides"""
    if "bcq" not in LEARNERS:
        from sb3_bcq.bcq import BCQ

        register_learner("bcq", BCQ)
        try:
            import sb3_bcq.baselines as baselines
        except ImportError:
            baselines = None
        for name, class_name in _BASELINE_NAMES.items():
            cls = getattr(baselines, class_name, None)
            if cls is not None and name not in LEARNERS:
                register_learner(name, cls)
    return dict(LEARNERS)


class ConcurrentObserver(BaseCallback):
    """
    A callback for :func:`run_concurrent` that needs the run's offline learners and simulator states (the
    experiments' value estimates and true values): before training starts, ``run_concurrent`` sets
    ``self.learners`` (name -> model, the learners training on the DDPG's growing buffer) and ``self.sim_states``
    (the buffer's :class:`~sb3_bcq.datasets.simstate.SimStateBuffer`, or None when the env cannot be restored) on
    every ``ConcurrentObserver`` among its ``callback``.
    """

    learners: dict[str, BaseAlgorithm]
    sim_states: Any = None


class _ConcurrentCallback(BaseCallback):
    """
    Batch 2: after each of the behavioural DDPG's rollouts, every offline learner takes as many gradient steps on
    the DDPG's own (growing) replay buffer as the DDPG is about to take, under SB3's rule (none until
    ``learning_starts``); every ``eval_freq`` env steps all agents are evaluated on identically seeded envs.
    """

    def __init__(
        self,
        run: _BehavioralRun,
        learners: dict[str, BaseAlgorithm],
        eval_freq: int,
        n_eval_episodes: int,
        eval_seed: int,
        histories: dict[str, dict[str, list]],
        live: pathlib.Path,
    ) -> None:
        super().__init__()
        self.run = run
        self.learners = learners
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.eval_seed = eval_seed
        self.histories = histories
        self.live = live
        self.eval_envs = {name: _eval_env(run.env_id) for name in ["behavioral", *learners]}
        self.rollout_steps = 0

    def _on_rollout_start(self) -> None:
        self.rollout_steps = 0

    def _on_step(self) -> bool:
        steps = self.model.num_timesteps
        if steps > self.run.steps:
            return True  # the behavioural callback refuses this step
        self.rollout_steps += self.training_env.num_envs
        if self.eval_freq > 0 and steps % self.eval_freq == 0:
            self.evaluate_all(steps)
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        # The same condition and count as SB3's OffPolicyAlgorithm.learn for the DDPG's own training.
        if not (model.num_timesteps > 0 and model.num_timesteps > model.learning_starts):
            return
        gradient_steps = model.gradient_steps if model.gradient_steps >= 0 else self.rollout_steps
        if gradient_steps <= 0:
            return
        for learner in self.learners.values():
            if n_transitions(model.replay_buffer) >= learner.batch_size:
                learner.train(gradient_steps=gradient_steps, batch_size=learner.batch_size)
            learner.num_timesteps = model.num_timesteps

    def evaluate_all(self, steps: int) -> None:
        """Evaluate every agent on an env seeded the same way for all of them."""
        seed = self.eval_seed + len(self.histories["behavioral"]["timesteps"])
        agents: dict[str, Any] = {"behavioral": self.model, **self.learners}
        for name, agent in agents.items():
            result = evaluate(agent, self.eval_envs[name], self.n_eval_episodes, seed)
            history = self.histories[name]
            history["timesteps"].append(int(steps))
            history["results"].append(result["returns"])
            history["ep_lengths"].append(result["lengths"])
            _write_evaluations(self.live / name / "evaluations.npz", history)


def run_concurrent(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    learners: Sequence[str] = ("bcq",),
    seed: int = 0,
    exploration_std: float = PAPER_EXPLORATION_STD,
    eval_freq: int = PAPER_EVAL_FREQ,
    n_eval_episodes: int = PAPER_EVAL_EPISODES,
    learner_kwargs: dict[str, dict[str, Any]] | None = None,
    paper: bool = True,
    learning_starts: int | None = None,
    net_arch: list[int] | None = None,
    checkpoint_freq: int = DEFAULT_CHECKPOINT_FREQ,
    resume: bool = True,
    overwrite: bool = False,
    progress_bar: bool = True,
    callback: MaybeCallback = None,
    device: str = "cpu",
    ddpg_kwargs: dict[str, Any] | None = None,
) -> ConcurrentResult:
    """
    Batch 2 (concurrent learning): a behavioural DDPG with N(0, 0.1) exploration trains online for ``steps`` steps
    while each offline learner trains on the same growing buffer, one gradient step per env step, after each
    episode; all are evaluated every ``eval_freq`` steps. The final buffer is kept as a dataset.

    The run folder holds ``behavioral/`` and ``<learner>/`` (``evaluations.npz`` in SB3's ``EvalCallback`` layout,
    ``model.zip``), ``dataset/`` (a dataset folder of the final buffer) and ``run.json``. While it runs, the
    evaluations so far are in ``<out>.partial/live/``.

    :param env_id: gymnasium id
    :param steps: env steps (1M)
    :param out: the run folder
    :param learners: names of offline learners (see :func:`available_learners`)
    :param seed: seed of the DDPG, the env, the noise and the learners; evaluation uses ``seed + 100 + k`` for
        the k-th evaluation
    :param exploration_std: σ of the behavioural exploration noise (0.1, Batch 2)
    :param eval_freq: evaluate every this many env steps (5000, Appendix C; 0: never)
    :param n_eval_episodes: episodes per evaluation (10, Appendix C)
    :param learner_kwargs: per learner name, further constructor arguments (e.g. ``{"bcq": {"policy_kwargs":
        ...}}``)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings
    :param learning_starts: uniformly random warm-up steps (None: 10k HalfCheetah, 1k otherwise)
    :param net_arch: hidden sizes of the DDPG (None: 400-300)
    :param checkpoint_freq: checkpoint the DDPG, buffer, learners and evaluations every this many steps (0: never)
    :param resume: resume from a checkpoint of the same settings (False: start over)
    :param overwrite: replace an existing run folder
    :param progress_bar: show SB3's progress bar
    :param callback: further SB3 callbacks for the DDPG's ``learn``
    :param device: torch device
    :param ddpg_kwargs: further ``DDPG`` arguments
    :return: the evaluations, the dataset and the trained agents
    """
    steps, seed, out = _positive_int("steps", steps), _seed(seed), pathlib.Path(out)
    exploration_std = _std("exploration_std", exploration_std)
    n_eval_episodes = _positive_int("n_eval_episodes", n_eval_episodes)
    if eval_freq < 0:
        raise ValueError(f"eval_freq must be non-negative, got {eval_freq}")
    names = list(learners)
    if not names:
        raise ValueError("run_concurrent needs at least one offline learner")
    registry = available_learners()
    unknown = [name for name in names if name not in registry]
    if unknown or len(set(names)) != len(names):
        raise ValueError(
            f"learners must be distinct names among {sorted(registry)}, got {names}"
            + (f" ({', '.join(unknown)} unknown)" if unknown else "")
        )
    if "behavioral" in names:
        raise ValueError("'behavioral' names the DDPG's own results; it cannot be a learner")
    learner_kwargs = dict(learner_kwargs or {})
    stray = sorted(set(learner_kwargs) - set(names))
    if stray:
        raise ValueError(f"learner_kwargs names learners that are not run: {', '.join(stray)}")
    check_output(out, overwrite, folder=True)
    model_kwargs = _model_kwargs(paper, exploration_std, learning_starts, steps, net_arch, ddpg_kwargs)
    config = _settings(
        env_id,
        model_kwargs,
        kind="concurrent",
        steps=steps,
        seed=seed,
        learners=names,
        learner_kwargs=learner_kwargs,
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
    )
    partial = _partial_dir(out)
    run = _BehavioralRun(env_id, steps, seed, partial, config, model_kwargs, True, checkpoint_freq, resume, device)
    agents: dict[str, BaseAlgorithm] = {}
    histories = {name: {"timesteps": [], "results": [], "ep_lengths": []} for name in ["behavioral", *names]}

    def save_extra(folder: pathlib.Path) -> dict[str, Any]:
        for name, agent in agents.items():
            agent.save(folder / f"learner_{name}.zip")
        return {"histories": histories}

    def load_extra(folder: pathlib.Path, extra: dict[str, Any]) -> None:
        for name in names:
            agents[name] = registry[name].load(
                folder / f"learner_{name}.zip",
                env=gym.make(env_id),
                device=device,
                replay_buffer=run.model.replay_buffer,
            )
        histories.update(extra["histories"])

    run.save_extra, run.load_extra = save_extra, load_extra
    run.setup()
    for name in names:
        if name not in agents:
            agents[name] = registry[name](
                "MlpPolicy",
                gym.make(env_id),
                replay_buffer=run.model.replay_buffer,
                seed=seed,
                device=device,
                **learner_kwargs.get(name, {}),
            )
    concurrent = _ConcurrentCallback(
        run, agents, eval_freq, n_eval_episodes, seed + EVAL_SEED_OFFSET, histories, partial / "live"
    )
    extra_callbacks = _as_callbacks(callback)
    for observer in extra_callbacks:
        if isinstance(observer, ConcurrentObserver):
            observer.learners, observer.sim_states = agents, run.states
    run.learn([concurrent, *extra_callbacks], progress_bar)

    final = {name: {key: list(values) for key, values in history.items()} for name, history in histories.items()}
    dataset_provenance = {
        "env_id": env_id,
        "kind": "concurrent",
        "paper": "Batch 2 (concurrent learning), Section 3.2 and Appendix C",
        "noise": {
            "distribution": "gaussian",
            "std": exploration_std,
            "space": "scaled [-1, 1], clipped",
            "uniform_warmup_steps": int(run.model.learning_starts),
        },
        "seeds": {"seed": seed},
        "behavioral": {**run.behavioral_record(), "file": MODEL_NAME},
        "learners": names,
        "sim_state": run.spec.to_json(),
    }
    with building(out, overwrite) as tmp:
        for name, agent in [("behavioral", run.model), *agents.items()]:
            (tmp / name).mkdir()
            _save_zip(agent, tmp / name / "model.zip")
            if final[name]["timesteps"]:
                _write_evaluations(tmp / name / "evaluations.npz", final[name])
        write_dataset(
            tmp / "dataset",
            run.model.replay_buffer,
            dataset_provenance,
            run.extras(),
            model_file=tmp / "behavioral" / "model.zip",
        )
        write_json(
            tmp / "run.json",
            {
                "kind": "concurrent",
                "settings": run.config,
                "agents": ["behavioral", *names],
                "evaluation": {"freq": eval_freq, "n_episodes": n_eval_episodes, "seed": seed + EVAL_SEED_OFFSET},
                "final_mean_return": {
                    name: float(np.mean(history["results"][-1])) if history["results"] else None
                    for name, history in final.items()
                },
                "resumed_at": run.resumed_at,
                "versions": package_versions(),
                "created": utc_now(),
            },
        )
    run.finish()
    return ConcurrentResult(out, final, out / "dataset", agents, run.model)
