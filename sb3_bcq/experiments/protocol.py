"""Appendix C's protocol as SB3 callbacks: when a run records its evaluations, value estimates and true values.

- **Evaluation**: every 5000 iterations, the average return of 10 episodes without noise, on an env seeded
  ``seed + 100 + k`` for the k-th evaluation (:func:`sb3_bcq.common.evaluation.evaluate`, the seeding of the
  concurrent setting), so that every agent of a seed meets the same start states and none replays the dataset's
  episodes.
- **Value estimate**: every 2500 iterations, the mean of Q(s, a) over a mini-batch of 100 pairs of the buffer
  (:func:`~sb3_bcq.evaluation.q_estimates.value_estimate`, for every algorithm with a critic: BCQ, offline DDPG,
  discretized DQN).
- **True value**: the discounted return of the current policy from 100 buffer pairs, the simulator restored into
  each (:class:`~sb3_bcq.evaluation.true_values.TrueValueEstimator`, with its start-state fallback for envs that
  cannot be restored), beside Q at the same pairs.

:class:`ProtocolCallback` serves offline runs (the zoo's ``callback:`` key); :class:`BehavioralProtocolCallback`
the behavioural DDPG of the fixed setting (its own learning curve and value estimates);
:class:`ConcurrentProtocolCallback` the concurrent setting (value estimates of the learners and of the behavioural
DDPG, true values of the learners). Each writes ``evaluations.npz`` (SB3's ``EvalCallback`` layout) and
``values.npz`` atomically after every record (:mod:`sb3_bcq.experiments.records`); a resumed behavioural run
truncates them to its checkpoint.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_bcq.common.buffers import n_transitions
from sb3_bcq.common.envs import make_eval_env
from sb3_bcq.common.evaluation import (
    EVAL_SEED_OFFSET,
    NORMALIZED_RETURN_KEY,
    PAPER_EVAL_EPISODES,
    PAPER_EVAL_FREQ,
    ReferenceScores,
    evaluate,
    paper_deterministic,
)
from sb3_bcq.common.minari_source import is_minari_source
from sb3_bcq.datasets.concurrent import ConcurrentObserver
from sb3_bcq.datasets.imported import reference_scores as dataset_reference_scores
from sb3_bcq.datasets.io import load_sim_states
from sb3_bcq.datasets.minari import load_minari
from sb3_bcq.datasets.simstate import SimStates, describe
from sb3_bcq.evaluation.q_estimates import PAPER_VALUE_BATCH, VALUE_STREAM, q_function, value_estimate
from sb3_bcq.evaluation.true_values import DEFAULT_GAMMA, PAPER_TRUE_VALUE_PAIRS, TrueValueEstimator
from sb3_bcq.experiments.records import EVALUATIONS_NAME, VALUES_NAME, EvaluationLog, ValueLog

PAPER_VALUE_FREQ = 2_500  # "Value estimates are averaged over mini-batches of 100 and sampled every 2500 iterations"
DEFAULT_TRUE_VALUE_FREQ = 25_000  # not given by the paper; the rollouts of BCQ cost ~2 minutes on Hopper


def _dataset_folder(source: Any) -> pathlib.Path | None:
    if source is None or not isinstance(source, str | os.PathLike):
        return None
    path = pathlib.Path(source)
    return path if path.is_dir() else path.parent


def _sim_states(dataset: Any) -> SimStates | None:
    """The simulator states of a dataset folder or Minari source, or None when it has none (not restorable, or not
    our format)."""
    if is_minari_source(dataset):
        return load_minari(dataset).sim_states
    folder = _dataset_folder(dataset)
    if folder is None:
        return None
    try:
        return load_sim_states(folder)
    except FileNotFoundError:
        return None


def _replay_buffer(model: OffPolicyAlgorithm) -> ReplayBuffer:
    """:return: a behavioural model's replay buffer, which SB3 makes with the model"""
    assert model.replay_buffer is not None
    return model.replay_buffer


class ProtocolCallback(BaseCallback):
    """
    Appendix C's protocol for an offline run (one call per gradient step): evaluations, value estimates and true
    values, written to ``log_path/evaluations.npz`` and ``log_path/values.npz``. Attach it to a zoo run with the
    config key ``callback`` (how :mod:`sb3_bcq.experiments.grid` runs every offline cell)::

        callback:
          - sb3_bcq.experiments.protocol.ProtocolCallback:
              log_path: runs/Hopper-v5/fixed/bcq/seed_0

    and ``--eval-freq -1``, so that rl_zoo3 adds no evaluation of its own (whose env it seeds like training).

    :param log_path: the folder to write to
    :param env_id: the env (None: the training env's id)
    :param dataset: the dataset folder, for its simulator states (None: the model's ``dataset_path``)
    :param eval_freq: evaluate every this many iterations (5000; 0: never)
    :param n_eval_episodes: episodes per evaluation (10)
    :param eval_seed: seed of the first evaluation, the k-th uses ``eval_seed + k`` (None: the model's seed + 100)
    :param value_freq: value estimate every this many iterations (2500; 0: never)
    :param value_batch_size: pairs per value estimate (100)
    :param true_value_freq: true value every this many iterations (0: never); also after the last iteration
    :param n_true_value_pairs: pairs per true value (100)
    :param true_value_max_steps: cut true-value rollouts after this many steps (None: to the episode's end)
    :param deterministic: ``predict``'s flag in evaluations and true-value rollouts (None: the paper's acting,
        fresh latents for BCQ and VAE-BC, :func:`~sb3_bcq.common.evaluation.paper_deterministic`; True: BCQ's fixed
        latents). The flag used is stored in ``evaluations.npz`` as ``deterministic``.
    :param reference_scores: ``{"min": ..., "max": ...}``, the returns that normalise evaluations to 0 and 100
        (None: the dataset's, when it carries some). Each evaluation then also logs ``eval/normalized_return``, and
        ``evaluations.npz`` stores them as ``ref_min_score`` and ``ref_max_score``.
    :param verbose: 1 prints each record
    """

    # An offline model of SB3's kind, or the author's code (sb3_bcq.experiments.author_code.AuthorBCQ), which has
    # what this callback reads of one.
    model: Any

    def __init__(
        self,
        log_path: str | os.PathLike,
        env_id: str | None = None,
        dataset: str | os.PathLike | None = None,
        eval_freq: int = PAPER_EVAL_FREQ,
        n_eval_episodes: int = PAPER_EVAL_EPISODES,
        eval_seed: int | None = None,
        value_freq: int = PAPER_VALUE_FREQ,
        value_batch_size: int = PAPER_VALUE_BATCH,
        true_value_freq: int = DEFAULT_TRUE_VALUE_FREQ,
        n_true_value_pairs: int = PAPER_TRUE_VALUE_PAIRS,
        true_value_max_steps: int | None = None,
        deterministic: bool | None = None,
        reference_scores: dict[str, float] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.reference_scores = ReferenceScores.from_json(reference_scores)
        for name, value in (("eval_freq", eval_freq), ("value_freq", value_freq), ("true_value_freq", true_value_freq)):
            if value < 0:
                raise ValueError(f"{name} must be non-negative (0: never), got {value}")
        self.deterministic = deterministic
        self.log_path = pathlib.Path(log_path)
        self.env_id = env_id
        self.dataset = dataset
        self.eval_freq, self.n_eval_episodes, self.eval_seed = eval_freq, n_eval_episodes, eval_seed
        self.value_freq, self.value_batch_size = value_freq, value_batch_size
        self.true_value_freq, self.n_true_value_pairs = true_value_freq, n_true_value_pairs
        self.true_value_max_steps = true_value_max_steps
        self.evaluations = EvaluationLog(self.log_path / EVALUATIONS_NAME)
        self.values = ValueLog(self.log_path / VALUES_NAME)
        self.estimator: TrueValueEstimator | None = None
        self.eval_env: DummyVecEnv | None = None
        self.has_q = False
        self._last_record = -1

    def _init_callback(self) -> None:
        model = self.model
        if self.env_id is None:
            spec = self.training_env.get_attr("spec")[0] if self.training_env is not None else None
            if spec is None:
                raise ValueError("ProtocolCallback needs env_id: the training env has no spec to read it from")
            self.env_id = spec.id
        seed = int(model.seed or 0)
        if self.eval_seed is None:
            self.eval_seed = seed + EVAL_SEED_OFFSET
        if self.deterministic is None:
            self.deterministic = paper_deterministic(model)
        self.evaluations.deterministic = self.deterministic
        self.rng = np.random.default_rng([seed, VALUE_STREAM])
        self.has_q = q_function(model) is not None
        if self.dataset is None:
            self.dataset = getattr(model, "dataset_path", None)
        if self.reference_scores is None and self.dataset is not None:
            self.reference_scores = dataset_reference_scores(self.dataset)
        self.evaluations.reference_scores = self.reference_scores
        self.eval_env = make_eval_env(self.env_id) if self.eval_freq else None
        if self.has_q and self.true_value_freq:
            env_id = self.env_id
            self.estimator = TrueValueEstimator(
                lambda: gym.make(env_id),
                _sim_states(self.dataset),
                self.n_true_value_pairs,
                self.true_value_max_steps,
                seed=seed,
            )
        self.log_path.mkdir(parents=True, exist_ok=True)

    def _due(self, freq: int) -> bool:
        step = self.num_timesteps
        return freq > 0 and (step % freq == 0 or step == getattr(self.model, "_total_timesteps", -1))

    def _on_step(self) -> bool:
        self.record(self.num_timesteps)
        return True

    def record(self, step: int) -> None:
        """Take the records due at ``step``."""
        if step == self._last_record:
            return
        self._last_record = step
        model, buffer = self.model, self.model.replay_buffer
        if self.eval_env is not None and self._due(self.eval_freq):
            assert self.eval_seed is not None  # set with eval_env, when training starts
            seed = self.eval_seed + len(self.evaluations)
            result = evaluate(model, self.eval_env, self.n_eval_episodes, seed, self.deterministic)
            self.evaluations.add(step, result["returns"], result["lengths"])
            # SB3's keys, in the model's logger (the author's code, run through this callback too, has none).
            logger = getattr(self.model, "logger", None)
            if logger is not None:
                logger.record("eval/mean_reward", result["mean_return"])
                if self.reference_scores is not None:
                    logger.record(NORMALIZED_RETURN_KEY, self.reference_scores.normalize(result["mean_return"]))
            if self.verbose:
                print(f"[protocol] step {step}: return {result['mean_return']:.1f}")
        if self.has_q and self._due(self.value_freq):
            mean_std = value_estimate(model, buffer, self.rng, self.value_batch_size)
            if mean_std is not None:  # has_q: it is not
                self.values.add_estimate(step, *mean_std)
        if self.estimator is not None and self._due(self.true_value_freq):
            gamma = float(getattr(model, "gamma", DEFAULT_GAMMA))
            estimate = self.estimator.estimate(model, buffer, gamma, deterministic=self.deterministic)
            self.values.add_true_value(step, estimate, gamma, self.true_value_max_steps)
            if self.verbose:
                print(f"[protocol] step {step}: true value {estimate.mean:.2f}, Q {estimate.q_mean:.2f}")

    def _on_training_end(self) -> None:
        if self.estimator is not None:
            self.estimator.close()
        if self.eval_env is not None:
            self.eval_env.close()


class BehavioralProtocolCallback(BaseCallback):
    """
    The learning curve and value estimates of a behavioural DDPG while it collects data (the fixed setting's
    behavioural agent, Section 3.2: "we additionally graph the learning performance of the behavioral agent"):
    every ``eval_freq`` env steps an evaluation, every ``value_freq`` a value estimate of its critic on its own
    buffer. A run resumed from a checkpoint keeps the records up to the checkpoint and redoes the rest.

    :param log_path: the folder for ``evaluations.npz`` and ``values.npz``
    :param env_id: the env
    :param max_steps: the run's length (the behavioural training refuses the step after it)
    :param seed: the run's seed; the k-th evaluation uses ``seed + 100 + k``
    :param eval_freq: evaluate every this many env steps (5000; 0: never)
    :param n_eval_episodes: episodes per evaluation (10)
    :param value_freq: value estimate every this many env steps (2500; 0: never)
    :param value_batch_size: pairs per value estimate (100)
    """

    model: OffPolicyAlgorithm  # the behavioural DDPG

    def __init__(
        self,
        log_path: str | os.PathLike,
        env_id: str,
        max_steps: int,
        seed: int = 0,
        eval_freq: int = PAPER_EVAL_FREQ,
        n_eval_episodes: int = PAPER_EVAL_EPISODES,
        value_freq: int = PAPER_VALUE_FREQ,
        value_batch_size: int = PAPER_VALUE_BATCH,
    ) -> None:
        super().__init__()
        self.log_path = pathlib.Path(log_path)
        self.env_id, self.max_steps, self.seed = env_id, max_steps, seed
        self.eval_freq, self.n_eval_episodes = eval_freq, n_eval_episodes
        self.value_freq, self.value_batch_size = value_freq, value_batch_size
        self.evaluations = EvaluationLog(self.log_path / EVALUATIONS_NAME)
        self.values = ValueLog(self.log_path / VALUES_NAME)
        self.rng = np.random.default_rng([seed, VALUE_STREAM])
        self.eval_env: DummyVecEnv | None = None

    def _on_training_start(self) -> None:
        step = int(self.model.num_timesteps)
        self.evaluations.resume(step)
        self.values.resume(step)
        self.eval_env = make_eval_env(self.env_id) if self.eval_freq else None

    def _on_step(self) -> bool:
        step = self.num_timesteps
        if step > self.max_steps:
            return True
        if self.eval_env is not None and step % self.eval_freq == 0:
            seed = self.seed + EVAL_SEED_OFFSET + len(self.evaluations)
            result = evaluate(self.model, self.eval_env, self.n_eval_episodes, seed)
            self.evaluations.add(step, result["returns"], result["lengths"])
        buffer = _replay_buffer(self.model)
        if self.value_freq and step % self.value_freq == 0 and n_transitions(buffer) > 0:
            estimate = value_estimate(self.model, buffer, self.rng, self.value_batch_size)
            if estimate is not None:
                self.values.add_estimate(step, *estimate)
        return True

    def _on_training_end(self) -> None:
        if self.eval_env is not None:
            self.eval_env.close()


class ConcurrentProtocolCallback(ConcurrentObserver):
    """
    Appendix C's value estimates and true values in the concurrent setting, for
    ``run_concurrent(..., callback=ConcurrentProtocolCallback(...))``: every ``value_freq`` env steps (one env step
    is one iteration there) the value estimate of every learner and of the behavioural DDPG on the buffer they
    share; every ``true_value_freq`` steps the true value of each learner, from pairs of the buffer as it is then.
    The evaluations are ``run_concurrent``'s own. Writes ``log_path/<agent>/values.npz``.

    :param log_path: the folder
    :param env_id: the env
    :param max_steps: the run's length
    :param seed: seeds the samplers
    :param value_freq: value estimates every this many env steps (2500; 0: never)
    :param value_batch_size: pairs per value estimate (100)
    :param true_value_freq: true values every this many env steps and at the last one (0: never)
    :param n_true_value_pairs: pairs per true value (100)
    :param true_value_max_steps: cut true-value rollouts after this many steps (None: to the episode's end)
    """

    model: OffPolicyAlgorithm  # the behavioural DDPG

    def __init__(
        self,
        log_path: str | os.PathLike,
        env_id: str,
        max_steps: int,
        seed: int = 0,
        value_freq: int = PAPER_VALUE_FREQ,
        value_batch_size: int = PAPER_VALUE_BATCH,
        true_value_freq: int = DEFAULT_TRUE_VALUE_FREQ,
        n_true_value_pairs: int = PAPER_TRUE_VALUE_PAIRS,
        true_value_max_steps: int | None = None,
        deterministic: bool | None = None,
    ) -> None:
        super().__init__()
        self.deterministic = deterministic
        self.log_path = pathlib.Path(log_path)
        self.env_id, self.max_steps, self.seed = env_id, max_steps, seed
        self.value_freq, self.value_batch_size = value_freq, value_batch_size
        self.true_value_freq, self.n_true_value_pairs = true_value_freq, n_true_value_pairs
        self.true_value_max_steps = true_value_max_steps
        self.rng = np.random.default_rng([seed, VALUE_STREAM])
        self.learners: dict[str, BaseAlgorithm] = {}
        self.logs: dict[str, ValueLog] = {}
        self.estimators: dict[str, TrueValueEstimator] = {}
        self.kind: str | None = None

    def _on_training_start(self) -> None:
        if not self.learners:
            raise RuntimeError(
                "ConcurrentProtocolCallback must be passed as run_concurrent(..., callback=...), which hands it the "
                "learners"
            )
        probe = gym.make(self.env_id)
        self.kind = describe(probe).kind
        probe.close()
        step = int(self.model.num_timesteps)
        for name in ["behavioral", *self.learners]:
            self.logs[name] = ValueLog(self.log_path / name / VALUES_NAME)
            self.logs[name].resume(step)
        env_id = self.env_id
        for name, learner in self.learners.items():
            if self.true_value_freq and q_function(learner) is not None:
                # The restore function reads the states of the moment (the buffer grows), see _states_now.
                estimator = TrueValueEstimator(
                    lambda: gym.make(env_id), None, self.n_true_value_pairs, self.true_value_max_steps, self.seed
                )
                self.estimators[name] = estimator

    def _states_now(self, rows: int) -> SimStates | None:
        if self.sim_states is None or self.kind is None:
            return None
        return SimStates(self.kind, **self.sim_states.extras(rows))

    def _on_step(self) -> bool:
        step = self.num_timesteps
        buffer = _replay_buffer(self.model)
        available = n_transitions(buffer)
        if step > self.max_steps or available == 0:
            return True
        if self.value_freq and step % self.value_freq == 0:
            for name, agent in [("behavioral", self.model), *self.learners.items()]:
                estimate = value_estimate(agent, buffer, self.rng, self.value_batch_size, available)
                if estimate is not None:
                    self.logs[name].add_estimate(step, *estimate)
        if self.true_value_freq and (step % self.true_value_freq == 0 or step == self.max_steps):
            states = self._states_now(buffer.pos if not buffer.full else buffer.buffer_size)
            for name, estimator in self.estimators.items():
                learner = self.learners[name]
                estimator.states = states
                estimator.restore = None if states is None else states.restore
                gamma = float(getattr(learner, "gamma", DEFAULT_GAMMA))
                result = estimator.estimate(learner, buffer, gamma, available, deterministic=self.deterministic)
                self.logs[name].add_true_value(step, result, gamma, self.true_value_max_steps)
        return True

    def _on_training_end(self) -> None:
        for estimator in self.estimators.values():
            estimator.close()


__all__ = [
    "DEFAULT_TRUE_VALUE_FREQ",
    "PAPER_VALUE_FREQ",
    "BehavioralProtocolCallback",
    "ConcurrentProtocolCallback",
    "ProtocolCallback",
]
