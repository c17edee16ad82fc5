"""A behavioural agent's training run that checkpoints and resumes: the engine of every run of :mod:`sb3_bcq.datasets`.

:class:`BehavioralRun` is one SB3 ``DDPG`` (or expert ``TD3``) training run that stops at exactly ``steps``
transitions, records the simulator state before each one, and checkpoints into ``<out>.partial/`` every
``checkpoint_freq`` steps at an episode boundary; calling again with the same settings resumes from there
(``resume=False`` starts over). It trains the experts (:func:`~sb3_bcq.datasets.training.train_behavioral`), the
fixed buffer (:mod:`sb3_bcq.datasets.fixed`) and the concurrent run (:mod:`sb3_bcq.datasets.concurrent`), which
keeps its learners in the same checkpoints.
"""

from __future__ import annotations

import json
import pathlib
import shutil
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_bcq.common.arguments import non_negative_int
from sb3_bcq.common.files import building, jsonable, recover, remove_temporaries, savez, write_json
from sb3_bcq.common.model_files import check_model_file
from sb3_bcq.common.progress import ProgressBar
from sb3_bcq.common.threads import RebalanceThreads, training_threads
from sb3_bcq.common.utils import flush_denormal
from sb3_bcq.datasets.behavioral import (
    BehavioralSettings,
    behavioral_class,
    check_env,
    make_behavioral_agent,
    make_vec_env,
    paper_learning_starts,
)
from sb3_bcq.datasets.io import utc_now
from sb3_bcq.datasets.simstate import INFO_KEY, SimStateBuffer, SimStateSpec, describe

DEFAULT_CHECKPOINT_FREQ = 50_000
PARTIAL_SUFFIX = ".partial"
STOCK_LEARNING_STARTS = 100  # SB3's DDPG default


def partial_dir(out: pathlib.Path) -> pathlib.Path:
    """:return: the checkpoint folder of an output, ``<out>.partial``"""
    return out.with_name(out.name + PARTIAL_SUFFIX)


def as_callbacks(callback: MaybeCallback) -> list[BaseCallback]:
    """:return: an SB3 ``callback`` argument (None, one callback or a list) as a list"""
    if callback is None:
        return []
    if isinstance(callback, list):
        return list(callback)
    if isinstance(callback, BaseCallback):
        return [callback]
    raise TypeError("callback must be an SB3 BaseCallback or a list of them")


def run_config(env_id: str, behavioral: BehavioralSettings, **more: Any) -> dict[str, Any]:
    """
    The settings a run records, and that its checkpoint must match to be resumed; ``learning_starts`` resolved to
    the value used.

    :param env_id: gymnasium id
    :param behavioral: the agent it trains
    :param more: the kind's own settings
    """
    model_kwargs = behavioral.to_kwargs()
    settings = {"env_id": env_id, **model_kwargs, **more}
    if settings.get("learning_starts") is None:
        paper = model_kwargs.get("paper", True)
        settings["learning_starts"] = paper_learning_starts(env_id) if paper else STOCK_LEARNING_STARTS
    return settings


class CheckpointExtra(Protocol):
    """What a caller keeps in a :class:`BehavioralRun`'s checkpoints beside the DDPG (the concurrent learners)."""

    def save(self, folder: pathlib.Path) -> dict[str, Any]:
        """
        Write into the checkpoint being built.

        :param folder: the checkpoint folder
        :return: a JSON record kept in the checkpoint's ``state.json``
        """

    def load(self, folder: pathlib.Path, record: dict[str, Any], model: TD3) -> None:
        """
        Read back what :meth:`save` wrote.

        :param folder: the checkpoint folder
        :param record: what :meth:`save` returned
        :param model: the resumed DDPG (its replay buffer restored)
        """


class _BehavioralCallback(BaseCallback):
    """
    Stops the DDPG after exactly ``max_steps`` transitions, records the simulator state before each one, and
    checkpoints at episode boundaries.

    SB3 calls ``on_step`` after ``env.step`` but before storing the transition, so the row this step will take in
    the buffer is ``replay_buffer.pos``, and returning False drops the step that would exceed ``max_steps``: SB3's
    ``learn`` with episodic training would otherwise run on to the end of the current episode.
    """

    def __init__(self, run: BehavioralRun) -> None:
        super().__init__()
        self.run = run
        self.last_checkpoint = 0

    def _on_training_start(self) -> None:
        self.last_checkpoint = self.model.num_timesteps

    def _on_step(self) -> bool:
        if self.model.num_timesteps > self.run.steps:
            return False
        if self.run.states is not None:
            row = self.run.replay_buffer.pos
            for column, info in enumerate(self.locals["infos"]):
                self.run.states.record(row, column, info[INFO_KEY])
        return True

    def _on_rollout_start(self) -> None:
        # After the previous rollout's training: the model has learnt from everything in the buffer. Checkpoint
        # only at an episode boundary, so that a resumed run, which starts a new episode, leaves no cut episode.
        run, buffer = self.run, self.run.replay_buffer
        steps = self.model.num_timesteps
        if run.checkpoint_freq <= 0 or steps - self.last_checkpoint < run.checkpoint_freq or steps >= run.steps:
            return
        last = (buffer.pos - 1) % buffer.buffer_size
        if (buffer.pos > 0 or buffer.full) and bool(np.all(buffer.dones[last] > 0.5)):
            run.save_checkpoint()
            self.last_checkpoint = steps


class _StepsBar(ProgressBar):
    """The progress bar of a behavioural run: the step that :class:`_BehavioralCallback` refuses is not counted."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps

    def _on_step(self) -> bool:
        if self.model.num_timesteps <= self.steps:
            self.pbar.update(self.training_env.num_envs)
        return True


class BehavioralRun:
    """
    One behavioural DDPG training run that can be checkpointed and resumed: the model, its replay buffer, the
    simulator states aligned with the buffer's rows, and the caller's ``extra`` state.

    :param out: the run's output; its checkpoints live in ``<out>.partial``
    :param config: the settings a checkpoint must match to be resumed (:func:`run_config`: ``env_id``, ``steps``
        (env steps = transitions to train for) and ``seed`` (of the model, the env and the noise) among them)
    :param behavioral: the agent it trains
    :param checkpoint_freq: checkpoint every this many env steps (0: never)
    :param resume: resume from a checkpoint in ``<out>.partial`` (False: discard it)
    :param device: torch device
    :param record_states: record simulator states (when the env is restorable)
    :param extra: what the caller keeps in the checkpoints beside the DDPG (None: nothing)
    """

    def __init__(
        self,
        out: pathlib.Path,
        config: dict[str, Any],
        behavioral: BehavioralSettings,
        *,
        checkpoint_freq: int,
        resume: bool,
        device: str,
        record_states: bool = True,
        extra: CheckpointExtra | None = None,
    ) -> None:
        self.env_id, self.steps, self.seed = config["env_id"], config["steps"], config["seed"]
        self.partial = partial_dir(out)
        self.config = jsonable(config)
        self.behavioral = behavioral
        self.checkpoint_freq = non_negative_int("checkpoint_freq", checkpoint_freq)
        self.resume = resume
        self.device = device
        self.extra = extra
        probe = check_env(self.env_id)
        self.spec: SimStateSpec = describe(probe)
        probe.close()
        self.record_states = record_states and self.spec.restorable
        self.model: TD3  # the paper's DDPG (an SB3 TD3 subclass) or an expert TD3
        self.states: SimStateBuffer | None = None
        self.resumed_at: list[int] = []

    @property
    def replay_buffer(self) -> ReplayBuffer:
        """The model's replay buffer, which SB3 makes with the model (:meth:`setup`)."""
        buffer = self.model.replay_buffer
        assert buffer is not None
        return buffer

    @property
    def checkpoint_dir(self) -> pathlib.Path:
        return self.partial / "checkpoint"

    def _checkpoint_state(self) -> dict[str, Any] | None:
        # A checkpoint swap interrupted between its two renames leaves the previous checkpoint aside.
        recover(self.checkpoint_dir)
        remove_temporaries(self.checkpoint_dir)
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
            kwargs = self.behavioral.to_kwargs()
            self.model = make_behavioral_agent(env, seed=self.seed, device=self.device, **kwargs)
            if self.record_states:
                self.states = SimStateBuffer(self.spec, self.replay_buffer.buffer_size, 1)
            return
        folder = self.checkpoint_dir
        # buffer_size=1: do not allocate a second full buffer before the checkpointed one replaces it.
        agent = behavioral_class(self.behavioral.algo)
        check_model_file(folder / "model.zip", agent)
        self.model = agent.load(folder / "model.zip", env=env, device=self.device, buffer_size=1)
        self.model.load_replay_buffer(folder / "replay_buffer.pkl")
        self.model.buffer_size = self.replay_buffer.buffer_size
        if self.record_states:
            self.states = SimStateBuffer(self.spec, self.model.buffer_size, 1)
            with np.load(folder / "sim_states.npz", allow_pickle=False) as arrays:
                self.states.load_state_dict(dict(arrays))
        if self.extra is not None:
            self.extra.load(folder, state["extra"], self.model)
        # A resumed run starts a new episode; reseed (after the extra state is built) so that it is not a replay of
        # the first one.
        self.model.set_random_seed(self.seed + self.model.num_timesteps)
        self.resumed_at = [*state["resumed_at"], int(self.model.num_timesteps)]

    def save_checkpoint(self) -> None:
        """Build the checkpoint under a temporary name, then swap it in: the old one stays valid until then."""
        with building(self.checkpoint_dir, overwrite=True) as new:
            self.model.save(new / "model.zip")
            self.model.save_replay_buffer(new / "replay_buffer.pkl")
            if self.states is not None:
                savez(new / "sim_states.npz", **self.states.state_dict())
            extra = self.extra.save(new) if self.extra is not None else {}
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

    def learn(self, callbacks: Sequence[BaseCallback], progress_bar: bool) -> None:
        """Train until ``steps`` transitions, then checkpoint (so that a failure while writing loses no training)."""
        remaining = self.steps - self.model.num_timesteps
        if remaining > 0:
            # SB3's own learn(): the critic's L2 weight drives weights into subnormal floats, so flush them here
            # (the concurrent learners train inside this call too), on the threads the idle cores allow, re-chosen as it
            # trains.
            with training_threads(), flush_denormal():
                bar = [_StepsBar(self.steps)] if progress_bar else []
                self.model.learn(
                    remaining,
                    callback=[_BehavioralCallback(self), RebalanceThreads(), *callbacks, *bar],
                    reset_num_timesteps=not self.resumed_at,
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
        buffer = self.replay_buffer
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

    def noise_record(self) -> dict[str, Any]:
        """The exploration noise of the run, as a dataset's provenance records it."""
        return {
            "distribution": "gaussian",
            "std": self.behavioral.exploration_std,
            "space": "scaled [-1, 1], clipped",
            "uniform_warmup_steps": int(self.model.learning_starts),
        }

    def finish(self) -> None:
        """Remove the checkpoint once the outputs are in place."""
        shutil.rmtree(self.partial, ignore_errors=True)


__all__ = [
    "DEFAULT_CHECKPOINT_FREQ",
    "BehavioralRun",
    "CheckpointExtra",
    "as_callbacks",
    "partial_dir",
    "run_config",
]
