"""Batch 2, concurrent learning (Section 3.2): offline learners train on the growing buffer of an online DDPG.

The behavioural DDPG (N(0, 0.1) exploration, :class:`~sb3_bcq.datasets.behavioral_run.BehavioralRun`) trains for
``steps`` env steps; after each of its rollouts every offline learner takes as many gradient steps on the DDPG's own
replay buffer as the DDPG takes; all agents are evaluated on identically seeded envs every ``eval_freq`` steps. The
final buffer is kept as a dataset.

The learners come in as objects, not names: :func:`run_concurrent` takes ``{name: factory}``, each factory building
its learner on the shared buffer (:class:`OfflineLearner` is the usual one). Callers that start from names (the
command line, the experiment grids) resolve them once, through :mod:`sb3_bcq.algorithms`.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_bcq.common.arguments import non_negative_int, positive_int, random_seed
from sb3_bcq.common.buffers import n_transitions
from sb3_bcq.common.envs import make_eval_env
from sb3_bcq.common.evaluation import EVAL_SEED_OFFSET, PAPER_EVAL_EPISODES, PAPER_EVAL_FREQ, evaluate
from sb3_bcq.common.files import building, claimed_output, jsonable, savez, write_json
from sb3_bcq.common.offline import OfflineAlgorithm
from sb3_bcq.datasets.behavioral import PAPER_EXPLORATION_STD, BehavioralSettings
from sb3_bcq.datasets.behavioral_run import DEFAULT_CHECKPOINT_FREQ, BehavioralRun, as_callbacks, run_config
from sb3_bcq.datasets.io import MODEL_NAME, package_versions, utc_now, write_dataset

BEHAVIORAL = "behavioral"  # the DDPG's own results, beside the learners'
LIVE_NAME = "live"  # <out>.partial/live/<agent>/evaluations.npz: the evaluations so far

LearnerFactory = Callable[[ReplayBuffer], OfflineAlgorithm]
"""Builds one offline learner on the DDPG's replay buffer (which it must train from, never copy)."""


@dataclass(frozen=True)
class OfflineLearner:
    """
    A learner factory for :func:`run_concurrent`:
    ``algorithm(policy, gym.make(env_id), replay_buffer=buffer, seed=seed, device=device, **kwargs)``, trained with
    ``train(gradient_steps, batch_size)`` on the buffer as it grows.

    :param algorithm: the offline algorithm class (BCQ, a baseline of :mod:`sb3_bcq.baselines`...)
    :param env_id: the env it is evaluated in (it gives the spaces)
    :param seed: the learner's seed
    :param policy: its policy (an alias such as ``"MlpPolicy"`` or a class)
    :param device: torch device
    :param kwargs: further constructor arguments
    """

    algorithm: type[OfflineAlgorithm]
    env_id: str
    seed: int | None = 0
    policy: str | type = "MlpPolicy"
    device: str = "cpu"
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __call__(self, buffer: ReplayBuffer) -> OfflineAlgorithm:
        return self.algorithm(
            self.policy, gym.make(self.env_id), replay_buffer=buffer, seed=self.seed, device=self.device, **self.kwargs
        )

    def settings(self) -> dict[str, Any]:
        """:return: what the learner is built with, as a concurrent run's checkpoint records it"""
        policy = self.policy if isinstance(self.policy, str) else f"{self.policy.__module__}.{self.policy.__qualname__}"
        return {
            "algorithm": f"{self.algorithm.__module__}.{self.algorithm.__qualname__}",
            "env_id": self.env_id,
            "seed": self.seed,
            "policy": policy,
            "device": self.device,
            "kwargs": jsonable(self.kwargs),
        }


def _describe(factory: LearnerFactory) -> Any:
    """A learner factory as a run's settings record it (an arbitrary callable: by its qualified name)."""
    if isinstance(factory, OfflineLearner):
        return factory.settings()
    return f"{getattr(factory, '__module__', '?')}.{getattr(factory, '__qualname__', type(factory).__qualname__)}"


def _check_factories(learners: Mapping[str, LearnerFactory]) -> dict[str, LearnerFactory]:
    """:return: ``run_concurrent``'s ``learners``, name -> learner factory, checked"""
    if not isinstance(learners, Mapping):
        raise ValueError(
            "learners must map names to learner factories, e.g. {'bcq': OfflineLearner(BCQ, env_id)}, got "
            f"{learners!r} (algorithm names are resolved through sb3_bcq.algorithms by the caller)"
        )
    if not learners:
        raise ValueError("run_concurrent needs at least one offline learner")
    if BEHAVIORAL in learners:
        raise ValueError(f"{BEHAVIORAL!r} names the DDPG's own results; it cannot be a learner")
    for name, factory in learners.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"learner names must be non-empty strings without '/', got {name!r}")
        if not callable(factory):
            raise TypeError(f"learner {name!r}: expected a factory of an offline learner, got {factory!r}")
    return dict(learners)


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


def _empty_history() -> dict[str, list]:
    return {"timesteps": [], "results": [], "ep_lengths": []}


def _write_evaluations(path: pathlib.Path, history: dict[str, list]) -> None:
    """SB3's ``EvalCallback`` layout: ``timesteps`` (n,), ``results`` and ``ep_lengths`` (n, episodes)."""
    savez(
        path,
        timesteps=np.asarray(history["timesteps"], dtype=np.int64),
        results=np.asarray(history["results"], dtype=np.float64),
        ep_lengths=np.asarray(history["ep_lengths"], dtype=np.int64),
    )


class _ConcurrentState:
    """
    The offline learners of a concurrent run and the evaluations of every agent: what the run's checkpoints keep
    beside the DDPG (a :class:`~sb3_bcq.datasets.behavioral_run.CheckpointExtra`).

    :param factories: name -> learner factory
    """

    def __init__(self, factories: dict[str, LearnerFactory]) -> None:
        self.factories = factories
        self.learners: dict[str, OfflineAlgorithm] = {}
        self.histories = {name: _empty_history() for name in [BEHAVIORAL, *factories]}

    def _build(self, name: str, buffer: ReplayBuffer) -> OfflineAlgorithm:
        learner = self.factories[name](buffer)
        if not isinstance(learner, OfflineAlgorithm):
            raise TypeError(
                f"the factory of learner {name!r} built a {type(learner).__name__}, not an offline algorithm"
            )
        return learner

    def build(self, buffer: ReplayBuffer) -> None:
        """Build the learners that no checkpoint brought back, on the DDPG's buffer."""
        for name in self.factories:
            if name not in self.learners:
                self.learners[name] = self._build(name, buffer)

    def save(self, folder: pathlib.Path) -> dict[str, Any]:
        for name, learner in self.learners.items():
            learner.save(folder / f"learner_{name}.zip")
        return {"histories": self.histories}

    def load(self, folder: pathlib.Path, record: dict[str, Any], model: TD3) -> None:
        buffer = model.replay_buffer
        assert buffer is not None  # SB3 makes it with the model
        for name in self.factories:
            # Built first for its class, env and device, then replaced by the checkpoint's learner (its networks,
            # optimizers and update count).
            fresh = self._build(name, buffer)
            self.learners[name] = type(fresh).load(
                folder / f"learner_{name}.zip", env=fresh.get_env(), device=fresh.device, replay_buffer=buffer
            )
        self.histories.update(record["histories"])

    def finals(self) -> dict[str, dict[str, list]]:
        """:return: every agent's evaluations, as lists"""
        return {name: {key: list(values) for key, values in entry.items()} for name, entry in self.histories.items()}


class _ConcurrentCallback(BaseCallback):
    """
    Batch 2: after each of the behavioural DDPG's rollouts, every offline learner takes as many gradient steps on
    the DDPG's own (growing) replay buffer as the DDPG is about to take, under SB3's rule (none until
    ``learning_starts``); every ``eval_freq`` env steps all agents are evaluated on identically seeded envs.
    """

    def __init__(
        self,
        run: BehavioralRun,
        state: _ConcurrentState,
        eval_freq: int,
        n_eval_episodes: int,
        eval_seed: int,
        eval_deterministic: bool | None = None,
    ) -> None:
        super().__init__()
        self.run = run
        self.state = state
        self.eval_freq = eval_freq
        self.n_eval_episodes = n_eval_episodes
        self.eval_seed = eval_seed
        self.eval_deterministic = eval_deterministic
        self.live = run.partial / LIVE_NAME
        self.eval_envs = {name: make_eval_env(run.env_id) for name in state.histories}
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
        model = self.run.model  # the model this callback is attached to, as the DDPG it is
        # The same condition and count as SB3's OffPolicyAlgorithm.learn for the DDPG's own training.
        if not (model.num_timesteps > 0 and model.num_timesteps > model.learning_starts):
            return
        gradient_steps = model.gradient_steps if model.gradient_steps >= 0 else self.rollout_steps
        if gradient_steps <= 0:
            return
        for learner in self.state.learners.values():
            if n_transitions(self.run.replay_buffer) >= learner.batch_size:
                learner.train(gradient_steps=gradient_steps, batch_size=learner.batch_size)
            learner.num_timesteps = model.num_timesteps

    def evaluate_all(self, steps: int) -> None:
        """Evaluate every agent on an env seeded the same way for all of them."""
        histories = self.state.histories
        seed = self.eval_seed + len(histories[BEHAVIORAL]["timesteps"])
        agents: dict[str, Any] = {BEHAVIORAL: self.model, **self.state.learners}
        for name, agent in agents.items():
            deterministic = True if name == BEHAVIORAL else self.eval_deterministic  # the DDPG acts without noise
            result = evaluate(agent, self.eval_envs[name], self.n_eval_episodes, seed, deterministic)
            history = histories[name]
            history["timesteps"].append(int(steps))
            history["results"].append(result["returns"])
            history["ep_lengths"].append(result["lengths"])
            _write_evaluations(self.live / name / "evaluations.npz", history)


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
    model: TD3 | None = None


def _write_run(
    out: pathlib.Path,
    overwrite: bool,
    run: BehavioralRun,
    state: _ConcurrentState,
    evaluation: dict[str, Any],
) -> dict[str, dict[str, list]]:
    """
    Build the run folder: ``behavioral/`` and ``<learner>/`` (``model.zip``, ``evaluations.npz``), ``dataset/``
    and ``run.json``.

    :return: every agent's evaluations
    """
    final = state.finals()
    names = list(state.learners)
    provenance = {
        "env_id": run.env_id,
        "kind": "concurrent",
        "paper": "Batch 2 (concurrent learning), Section 3.2 and Appendix C",
        "noise": run.noise_record(),
        "seeds": {"seed": run.seed},
        "behavioral": {**run.behavioral_record(), "file": MODEL_NAME},
        "learners": names,
        "sim_state": run.spec.to_json(),
    }
    with building(out, overwrite) as tmp:
        for name, agent in [(BEHAVIORAL, run.model), *state.learners.items()]:
            (tmp / name).mkdir()
            agent.save(tmp / name / "model.zip")
            if final[name]["timesteps"]:
                _write_evaluations(tmp / name / "evaluations.npz", final[name])
        model_file = tmp / BEHAVIORAL / "model.zip"
        write_dataset(tmp / "dataset", run.replay_buffer, provenance, run.extras(), model_file=model_file)
        write_json(
            tmp / "run.json",
            {
                "kind": "concurrent",
                "settings": run.config,
                "agents": [BEHAVIORAL, *names],
                "evaluation": evaluation,
                "final_mean_return": {
                    name: float(np.mean(history["results"][-1])) if history["results"] else None
                    for name, history in final.items()
                },
                "resumed_at": run.resumed_at,
                "versions": package_versions(),
                "created": utc_now(),
            },
        )
    return final


def run_concurrent(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    learners: Mapping[str, LearnerFactory],
    seed: int = 0,
    exploration_std: float = PAPER_EXPLORATION_STD,
    eval_freq: int = PAPER_EVAL_FREQ,
    n_eval_episodes: int = PAPER_EVAL_EPISODES,
    eval_deterministic: bool | None = None,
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
    evaluations so far are in ``<out>.partial/live/``; its checkpoints there hold the DDPG, its buffer, the learners
    and the evaluations, and a call with the same settings (the same learner names, and for :class:`OfflineLearner`
    factories the same settings) resumes from them.

    :param env_id: gymnasium id
    :param steps: env steps (1M)
    :param out: the run folder
    :param learners: name -> factory of an offline learner, called with the DDPG's replay buffer (e.g.
        ``{"bcq": OfflineLearner(BCQ, env_id, seed=0)}``); a resumed run builds each one again, then loads its
        checkpointed state into the class it built
    :param seed: seed of the DDPG, the env and the noise; evaluation uses ``seed + 100 + k`` for the k-th
        evaluation
    :param exploration_std: σ of the behavioural exploration noise (0.1, Batch 2)
    :param eval_freq: evaluate every this many env steps (5000, Appendix C; 0: never)
    :param n_eval_episodes: episodes per evaluation (10, Appendix C)
    :param eval_deterministic: the learners' ``predict`` flag in evaluations (None: the paper's acting, fresh
        latents for BCQ and VAE-BC; see :func:`sb3_bcq.common.evaluation.paper_deterministic`)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings
    :param learning_starts: uniformly random warm-up steps (None: 10k HalfCheetah, 1k otherwise)
    :param net_arch: hidden sizes of the DDPG (None: 400-300)
    :param checkpoint_freq: checkpoint the DDPG, buffer, learners and evaluations every this many steps (0: never)
    :param resume: resume from a checkpoint of the same settings (False: start over)
    :param overwrite: replace an existing run folder
    :param progress_bar: show SB3's progress bar
    :param callback: further SB3 callbacks for the DDPG's ``learn``
    :param device: torch device of the DDPG
    :param ddpg_kwargs: further ``DDPG`` arguments
    :return: the evaluations, the dataset and the trained agents
    """
    steps, seed, out = positive_int("steps", steps), random_seed("seed", seed), pathlib.Path(out)
    # buffer_size = steps: the learners train on every transition, and the dataset keeps them all.
    behavioral = BehavioralSettings(
        buffer_size=steps,
        exploration_std=exploration_std,
        paper=paper,
        learning_starts=learning_starts,
        net_arch=net_arch,
        ddpg_kwargs=ddpg_kwargs,
    )
    n_eval_episodes = positive_int("n_eval_episodes", n_eval_episodes)
    eval_freq = non_negative_int("eval_freq", eval_freq)
    factories = _check_factories(learners)
    config = run_config(
        env_id,
        behavioral,
        kind="concurrent",
        steps=steps,
        seed=seed,
        learners={name: _describe(factory) for name, factory in factories.items()},
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
    )
    with claimed_output(out, overwrite, folder=True):
        state = _ConcurrentState(factories)
        run = BehavioralRun(
            out, config, behavioral, checkpoint_freq=checkpoint_freq, resume=resume, device=device, extra=state
        )
        run.setup()
        state.build(run.replay_buffer)
        eval_seed = seed + EVAL_SEED_OFFSET
        extra_callbacks = as_callbacks(callback)
        for observer in extra_callbacks:
            if isinstance(observer, ConcurrentObserver):
                observer.learners, observer.sim_states = dict(state.learners), run.states
        concurrent = _ConcurrentCallback(run, state, eval_freq, n_eval_episodes, eval_seed, eval_deterministic)
        run.learn([concurrent, *extra_callbacks], progress_bar)
        evaluation = {"freq": eval_freq, "n_episodes": n_eval_episodes, "seed": eval_seed}
        final = _write_run(out, overwrite, run, state, evaluation)
        run.finish()
    return ConcurrentResult(out, final, out / "dataset", dict(state.learners), run.model)
