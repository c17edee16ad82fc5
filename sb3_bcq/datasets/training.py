"""Training the paper's behavioural DDPG: resumable runs, one expert, Batch 3's experts.

- :class:`BehavioralRun`: one SB3 ``DDPG`` training run that stops at exactly ``steps`` transitions, records the
  simulator state before each one, and checkpoints into ``<out>.partial/`` every ``checkpoint_freq`` steps at an
  episode boundary; calling again with the same settings resumes from there (``resume=False`` starts over). It is
  the engine of :func:`train_behavioral`, of the fixed buffer (:mod:`sb3_bcq.datasets.fixed`) and of the concurrent
  run (:mod:`sb3_bcq.datasets.concurrent`), which keeps its learners in the same checkpoints.
- :func:`train_behavioral`: one expert, an SB3 ``.zip`` with its provenance; the final model (the paper's), or with
  ``keep_best`` the best of noise-free evaluations every ``eval_freq`` steps and at the end
  (:class:`BestModelKeeper`, kept in the run's checkpoints so that a resumed run keeps it too).
- :func:`train_experts` (Batch 3): DDPGs trained with N(0, 0.1) exploration on K seeds, the best M kept by the
  evaluation return of each seed's saved model; :func:`load_expert` reads one back for the collectors
  (:mod:`sb3_bcq.datasets.collected`).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_bcq.common.arguments import non_negative_int, positive_int, random_seed, standard_deviation
from sb3_bcq.common.envs import make_eval_env
from sb3_bcq.common.evaluation import EVAL_SEED_OFFSET, PAPER_EVAL_EPISODES, PAPER_EVAL_FREQ, evaluate
from sb3_bcq.common.files import (
    atomic_path,
    building,
    check_output,
    claimed_output,
    jsonable,
    recover,
    remove_temporaries,
    savez,
    write_json,
)
from sb3_bcq.common.model_files import ModelFileError, check_model_file, qualified_name, read_model_data
from sb3_bcq.common.utils import flush_denormal
from sb3_bcq.datasets.behavioral import (
    behavioral_class,
    check_env,
    make_behavioral_agent,
    make_vec_env,
    paper_learning_starts,
)
from sb3_bcq.datasets.io import file_sha256, package_versions, utc_now
from sb3_bcq.datasets.simstate import INFO_KEY, SimStateBuffer, SimStateSpec, describe

# Section 3.2 and Appendix C.
PAPER_STEPS = 1_000_000
PAPER_EXPLORATION_STD = 0.1  # Table 1's exploration policy; Batch 2's behavioural DDPG; the experts
PAPER_N_EXPERTS = 15  # Batch 3: "we train DDPG across 15 seeds,
PAPER_KEEP_EXPERTS = 5  # and select the 5 top performing seeds as the expert policies"
DEFAULT_CHECKPOINT_FREQ = 50_000
EXPERTS_INDEX = "experts.json"
DEFAULT_EVAL_FREQ = PAPER_EVAL_FREQ  # keep_best: evaluate every 5000 env steps, as Appendix C evaluates
BEST_MODEL_NAME = "best_model.zip"  # the kept model in a checkpoint
SELECTION_FINAL = "final"
SELECTION_BEST = "best of periodic evaluations"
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


def ddpg_settings(
    paper: bool,
    exploration_std: float,
    learning_starts: int | None,
    buffer_size: int,
    net_arch: list[int] | None,
    ddpg_kwargs: dict[str, Any] | None,
    algo: str = "ddpg",
) -> dict[str, Any]:
    """
    :return: the arguments of :func:`~sb3_bcq.datasets.behavioral.make_behavioral_agent` for a run; ``algo`` only
        for another agent than the paper's DDPG, whose runs record the settings they always did
    """
    behavioral_class(algo)
    if algo != "ddpg" and not paper:
        raise ValueError(f"paper=False (--stock) is SB3's stock DDPG; the {algo} expert has settings of its own")
    return {
        **({"paper": paper} if algo == "ddpg" else {"algo": algo}),
        "exploration_std": exploration_std,
        "learning_starts": learning_starts,
        "buffer_size": buffer_size,
        "net_arch": None if net_arch is None else list(net_arch),
        **(ddpg_kwargs or {}),
    }


def run_config(env_id: str, model_kwargs: dict[str, Any], **more: Any) -> dict[str, Any]:
    """
    The settings a run records, and that its checkpoint must match to be resumed; ``learning_starts`` resolved to
    the value used.

    :param env_id: gymnasium id
    :param model_kwargs: :func:`ddpg_settings`
    :param more: the kind's own settings
    """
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

    def load(self, folder: pathlib.Path, record: dict[str, Any], model: DDPG) -> None:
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


class BehavioralRun:
    """
    One behavioural DDPG training run that can be checkpointed and resumed: the model, its replay buffer, the
    simulator states aligned with the buffer's rows, and the caller's ``extra`` state.

    :param out: the run's output; its checkpoints live in ``<out>.partial``
    :param config: the settings a checkpoint must match to be resumed (:func:`run_config`: ``env_id``, ``steps``
        (env steps = transitions to train for) and ``seed`` (of the model, the env and the noise) among them)
    :param model_kwargs: arguments of :func:`~sb3_bcq.datasets.behavioral.make_behavioral_agent`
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
        model_kwargs: dict[str, Any],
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
        self.model_kwargs = model_kwargs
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
            self.model = make_behavioral_agent(env, seed=self.seed, device=self.device, **self.model_kwargs)
            if self.record_states:
                self.states = SimStateBuffer(self.spec, self.model.replay_buffer.buffer_size, 1)
            return
        folder = self.checkpoint_dir
        # buffer_size=1: do not allocate a second full buffer before the checkpointed one replaces it.
        agent = behavioral_class(self.model_kwargs.get("algo", "ddpg"))
        check_model_file(folder / "model.zip", agent)
        self.model = agent.load(folder / "model.zip", env=env, device=self.device, buffer_size=1)
        self.model.load_replay_buffer(folder / "replay_buffer.pkl")
        self.model.buffer_size = self.model.replay_buffer.buffer_size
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
            # (the concurrent learners train inside this call too).
            with flush_denormal():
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

    def noise_record(self, exploration_std: float) -> dict[str, Any]:
        """The exploration noise of the run, as a dataset's provenance records it."""
        return {
            "distribution": "gaussian",
            "std": exploration_std,
            "space": "scaled [-1, 1], clipped",
            "uniform_warmup_steps": int(self.model.learning_starts),
        }

    def finish(self) -> None:
        """Remove the checkpoint once the outputs are in place."""
        shutil.rmtree(self.partial, ignore_errors=True)


class BestModelKeeper(BaseCallback):
    """
    Keeps the best model of a behavioural DDPG's periodic noise-free evaluations, for ``train_behavioral(...,
    keep_best=True)``: at every env step that is a multiple of ``eval_freq`` (before ``max_steps``), an evaluation of
    ``n_eval_episodes`` deterministic episodes on one evaluation env seeded ``seed`` each time, the seed of the final
    evaluation, so that every score, the final model's included, is measured on the same start states. A better mean
    return than any before replaces the kept model: a complete SB3 ``.zip`` of the model as it is then, held in
    memory. The caller offers the final model last (:meth:`consider`).

    It is also the run's :class:`CheckpointExtra`: each checkpoint of the run holds the kept model
    (``best_model.zip``, loadable with ``DDPG.load``) and, in its ``state.json``, its step and evaluation and every
    evaluation so far. A resumed run goes on from the checkpoint's record; evaluations made after the checkpoint
    are made again, as the training they measured is.

    Not SB3's ``EvalCallback``, whose machinery does not survive a resume: it counts its own calls, which restart
    at zero in a resumed run, does not reseed its env for each evaluation (its scores and the final evaluation's
    would not share start states), and writes its best model to a file outside the checkpoint, which after an
    interruption may hold a model of steps the resumed run trains again. The evaluation itself is SB3's
    ``evaluate_policy`` (through :func:`~sb3_bcq.common.evaluation.evaluate`), as in ``EvalCallback``.

    :param env_id: the env (evaluations run on :func:`~sb3_bcq.common.envs.make_eval_env`)
    :param eval_freq: evaluate every this many env steps
    :param n_eval_episodes: episodes per evaluation
    :param seed: the evaluation env's seed at every evaluation (the run's seed + 100)
    :param max_steps: the run's length; the final model is evaluated by the caller
    """

    def __init__(self, env_id: str, eval_freq: int, n_eval_episodes: int, seed: int, max_steps: int) -> None:
        super().__init__()
        self.env_id = env_id
        self.eval_freq = positive_int("eval_freq", eval_freq)
        self.n_eval_episodes = positive_int("n_eval_episodes", n_eval_episodes)
        self.seed, self.max_steps = seed, max_steps
        self.history: list[dict[str, Any]] = []
        self.best_step: int | None = None
        self.best_evaluation: dict[str, Any] | None = None
        self._best_zip: bytes | None = None
        self._eval_env: DummyVecEnv | None = None

    def evaluate(self, model: TD3) -> dict[str, Any]:
        """:return: the model's evaluation (:func:`~sb3_bcq.common.evaluation.evaluate`), seeded as every other"""
        if self._eval_env is None:
            self._eval_env = make_eval_env(self.env_id)
        return evaluate(model, self._eval_env, self.n_eval_episodes, self.seed)

    def consider(self, model: TD3, step: int, evaluation: dict[str, Any], snapshot: bool = True) -> bool:
        """
        Record an evaluation, and keep the model if it scores better than the kept one (ties keep the earlier).

        :param model: the evaluated model
        :param step: its env steps
        :param evaluation: its evaluation
        :param snapshot: save the model when it is kept (False for the final model, which stays in place)
        :return: whether it is now the kept model
        """
        self.history.append(
            {"step": int(step), "mean_return": evaluation["mean_return"], "std_return": evaluation["std_return"]}
        )
        if self.best_evaluation is not None and evaluation["mean_return"] <= self.best_evaluation["mean_return"]:
            return False
        self.best_step, self.best_evaluation = int(step), dict(evaluation)
        if snapshot:
            stream = io.BytesIO()
            model.save(stream)
            self._best_zip = stream.getvalue()
        else:
            self._best_zip = None
        return True

    def restore(self, model: TD3) -> None:
        """Give ``model`` the kept model's parameters (policy and optimizers, SB3's ``set_parameters``)."""
        if self._best_zip is None:
            raise RuntimeError("no kept model to restore: the kept model is the model in place")
        model.set_parameters(io.BytesIO(self._best_zip), exact_match=True, device=model.device)

    def _on_step(self) -> bool:
        step = int(self.model.num_timesteps)
        if step < self.max_steps and step % self.eval_freq == 0:
            self.consider(self.model, step, self.evaluate(self.model))
        return True

    def save(self, folder: pathlib.Path) -> dict[str, Any]:
        if self._best_zip is not None:
            (folder / BEST_MODEL_NAME).write_bytes(self._best_zip)
        return {"history": self.history, "best_step": self.best_step, "best_evaluation": self.best_evaluation}

    def load(self, folder: pathlib.Path, record: dict[str, Any], model: TD3) -> None:
        self.history = [dict(entry) for entry in record["history"]]
        self.best_step, self.best_evaluation = record["best_step"], record["best_evaluation"]
        self._best_zip = (folder / BEST_MODEL_NAME).read_bytes() if self.best_step is not None else None

    def close(self) -> None:
        """Close the evaluation env."""
        if self._eval_env is not None:
            self._eval_env.close()
            self._eval_env = None


# --------------------------------------------------------------------------------------------------------------------
# Behavioural agents and experts


@dataclass
class BehavioralResult:
    """
    :param path: the saved ``.zip``
    :param model: the trained DDPG, with the saved model's parameters
    :param evaluation: the saved model's evaluation (Appendix C: deterministic, ``n_eval_episodes`` episodes): the
        final model's, or with ``keep_best`` the kept one's
    :param selection: how the saved model was chosen (the provenance's ``selection``)
    """

    path: pathlib.Path
    model: TD3
    evaluation: dict[str, Any]
    selection: dict[str, Any] = field(default_factory=dict)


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
    keep_best: bool = False,
    eval_freq: int = DEFAULT_EVAL_FREQ,
    algo: str = "ddpg",
) -> BehavioralResult:
    """
    Train one behavioural DDPG (Appendix D) and save it as an SB3 ``.zip``, with its provenance beside it
    (``<out without .zip>.json``) and inside it (the model's ``behavioral_provenance`` attribute).

    The saved model is the final one (the paper's), or with ``keep_best`` the best of noise-free evaluations every
    ``eval_freq`` env steps and of the final model (:class:`BestModelKeeper`): each evaluation ``n_eval_episodes``
    deterministic episodes on the evaluation env seeded ``seed + 100``, as the final evaluation, so that the scores
    compare. The kept model is the run's model with the parameters (policy and optimizers) it had at the kept step;
    its ``num_timesteps`` stays the run's length. The provenance's ``selection`` records the kind (``final`` or
    ``best of periodic evaluations``), and with ``keep_best`` ``eval_freq``, the kept ``step`` and its mean and std
    return, every evaluation (``evaluations``: step, mean and std return) and the final model's evaluation
    (``final``); ``evaluation`` is always the saved model's. The kept model and the evaluations so far are part of
    the run's checkpoints, so a resumed run keeps them; ``keep_best``, ``eval_freq`` and ``n_eval_episodes`` join
    the settings a checkpoint must match.

    :param env_id: gymnasium id
    :param steps: env steps (1M in the paper)
    :param out: the ``.zip`` to write
    :param seed: seed of the model, the env and the noise; evaluation uses ``seed + 100``
    :param exploration_std: σ of the Gaussian exploration noise (0.1, Table 1)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings
    :param learning_starts: uniformly random warm-up steps (None: 10k HalfCheetah, 1k otherwise)
    :param buffer_size: replay buffer size (None: ``min(steps, 1M)``)
    :param net_arch: hidden sizes (None: 400-300)
    :param n_eval_episodes: episodes of the final evaluation, and of each evaluation with ``keep_best`` (10, Appendix C)
    :param checkpoint_freq: checkpoint every this many steps into ``<out>.partial`` (0: never)
    :param resume: resume from a checkpoint of the same settings (False: start over)
    :param overwrite: replace an existing ``out``
    :param progress_bar: show SB3's progress bar
    :param callback: further SB3 callbacks for ``learn``
    :param device: torch device
    :param ddpg_kwargs: further ``DDPG`` arguments
    :param keep_best: save the best of the periodic evaluations and the final one (False: the final model)
    :param eval_freq: with ``keep_best``, evaluate every this many env steps (5000)
    :param algo: ``"ddpg"`` (the paper's behavioural DDPG, or SB3's stock one with ``paper=False``) or ``"td3"``
        (:func:`~sb3_bcq.datasets.behavioral.make_expert_td3`, for experts; ``ddpg_kwargs`` then go to ``TD3``)
    :return: the path, the model, the saved model's evaluation and how it was chosen
    """
    out = pathlib.Path(out)
    if out.suffix != ".zip":
        raise ValueError(f"the behavioural model is an SB3 .zip: {str(out)!r} must end in .zip")
    steps, seed = positive_int("steps", steps), random_seed("seed", seed)
    n_eval_episodes = positive_int("n_eval_episodes", n_eval_episodes)
    exploration_std = standard_deviation("exploration_std", exploration_std)
    buffer_size = min(steps, PAPER_STEPS) if buffer_size is None else positive_int("buffer_size", buffer_size)
    model_kwargs = ddpg_settings(paper, exploration_std, learning_starts, buffer_size, net_arch, ddpg_kwargs, algo)
    eval_seed = seed + EVAL_SEED_OFFSET
    keeper: BestModelKeeper | None = None
    more: dict[str, Any] = {}
    if keep_best:
        keeper = BestModelKeeper(env_id, eval_freq, n_eval_episodes, eval_seed, steps)
        more = {"keep_best": True, "eval_freq": keeper.eval_freq, "n_eval_episodes": n_eval_episodes}
    config = run_config(env_id, model_kwargs, kind="behavioral", steps=steps, seed=seed, **more)
    with claimed_output(out, overwrite, folder=False):
        options = {"checkpoint_freq": checkpoint_freq, "resume": resume, "device": device}
        run = BehavioralRun(out, config, model_kwargs, record_states=False, extra=keeper, **options)
        try:
            run.setup()
            run.learn([*([keeper] if keeper is not None else []), *as_callbacks(callback)], progress_bar)
            final = evaluate(run.model, make_eval_env(env_id), n_eval_episodes, eval_seed)
            evaluation, selection = final, {"kind": SELECTION_FINAL, "step": int(run.model.num_timesteps)}
            if keeper is not None:
                if not keeper.consider(run.model, run.model.num_timesteps, final, snapshot=False):
                    keeper.restore(run.model)
                assert keeper.best_evaluation is not None
                evaluation = keeper.best_evaluation
                selection = {
                    "kind": SELECTION_BEST,
                    "eval_freq": keeper.eval_freq,
                    "n_eval_episodes": n_eval_episodes,
                    "seed": eval_seed,
                    "deterministic": True,
                    "step": keeper.best_step,
                    "mean_return": evaluation["mean_return"],
                    "std_return": evaluation["std_return"],
                    "evaluations": keeper.history,
                    "final": {"step": int(run.model.num_timesteps), "seed": eval_seed, "deterministic": True, **final},
                }
        finally:
            if keeper is not None:
                keeper.close()
        provenance = {
            "env_id": env_id,
            "kind": "behavioral",
            "seed": seed,
            "exploration": {"distribution": "gaussian", "std": exploration_std, "space": "scaled [-1, 1], clipped"},
            **run.behavioral_record(),
            "evaluation": {"seed": eval_seed, "deterministic": True, **evaluation},
            "selection": selection,
            "versions": package_versions(),
            "created": utc_now(),
        }
        run.model.behavioral_provenance = jsonable(provenance)  # saved in the .zip, restored by DDPG.load
        check_output(out, overwrite, folder=False)
        with atomic_path(out) as tmp:
            run.model.save(tmp)
        write_json(out.with_suffix(".json"), {**provenance, "file": out.name, "sha256": file_sha256(out)})
        run.finish()
    return BehavioralResult(out, run.model, evaluation, jsonable(selection))


def expert_selection(keep_best: bool, eval_freq: int) -> dict[str, Any]:
    """:return: how a seed's saved model is chosen, as :func:`train_experts` compares it with a saved seed's"""
    return {"keep_best": True, "eval_freq": int(eval_freq)} if keep_best else {"keep_best": False}


def expert_selection_of(record: dict[str, Any]) -> dict[str, Any]:
    """:return: :func:`expert_selection` of a saved model's provenance (one saved before ``keep_best``: final)"""
    settings = record.get("settings") or {}
    return expert_selection(bool(settings.get("keep_best", False)), settings.get("eval_freq", 0))


def _describe_selection(selection: dict[str, Any]) -> str:
    if selection["keep_best"]:
        return f"the best of evaluations every {selection['eval_freq']} steps"
    return "the final model"


def train_experts(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    n_seeds: int = PAPER_N_EXPERTS,
    keep: int = PAPER_KEEP_EXPERTS,
    first_seed: int = 0,
    overwrite: bool = False,
    keep_best: bool = False,
    eval_freq: int = DEFAULT_EVAL_FREQ,
    algo: str = "ddpg",
    **kwargs: Any,
) -> ExpertsResult:
    """
    Batch 3's experts: train DDPG on ``n_seeds`` seeds and keep the ``keep`` best by the evaluation return of each
    seed's saved model: its final model (the paper's), or with ``keep_best`` the best of its evaluations every
    ``eval_freq`` env steps and at the end (:func:`train_behavioral`).

    Each seed is saved as ``<out>/seed_<s>.zip`` as soon as it is trained; a rerun skips the seeds already saved
    (and resumes a seed's checkpoint), so an interrupted selection continues. A saved seed of another env, length,
    ``keep_best`` or ``eval_freq`` is refused, never ranked with the others. ``<out>/experts.json`` (written last)
    ranks all seeds and lists the kept ones.

    :param env_id: gymnasium id
    :param steps: env steps per seed (1M)
    :param out: the experts folder
    :param n_seeds: K, seeds to train (15)
    :param keep: M, best seeds kept (5)
    :param first_seed: the seeds are ``first_seed .. first_seed + n_seeds - 1``
    :param overwrite: retrain every seed and replace the folder's contents
    :param keep_best: save each seed's best evaluated model rather than its final one
    :param eval_freq: with ``keep_best``, evaluate every this many env steps (5000)
    :param algo: what each seed trains: ``"ddpg"`` (the paper's) or ``"td3"`` (a stated deviation, see
        :func:`~sb3_bcq.datasets.behavioral.make_expert_td3`); a saved seed of the other one is refused
    :param kwargs: further arguments of :func:`train_behavioral`
    :return: the ranking and the kept experts
    """
    n_seeds, keep = positive_int("n_seeds", n_seeds), positive_int("keep", keep)
    behavioral_class(algo)
    wanted = expert_selection(keep_best, positive_int("eval_freq", eval_freq) if keep_best else 0)
    if keep > n_seeds:
        raise ValueError(f"cannot keep {keep} experts out of {n_seeds} seeds")
    first_seed = random_seed("first_seed", first_seed)
    random_seed("the last seed", first_seed + n_seeds - 1)
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{str(out)!r} exists and is not a folder")
    check_output(out / EXPERTS_INDEX, overwrite)
    check_env(env_id).close()
    with claimed_output(out / EXPERTS_INDEX, overwrite):
        ranking = []
        for seed in range(first_seed, first_seed + n_seeds):
            path = out / f"seed_{seed}.zip"
            record_path = path.with_suffix(".json")
            if path.is_file() and record_path.is_file() and not overwrite:
                record = json.loads(record_path.read_text())
                if record.get("env_id") != env_id or record.get("steps") != steps:
                    raise ValueError(
                        f"{str(path)!r} is an expert of another run ({record.get('env_id')}, {record.get('steps')} "
                        "steps)"
                    )
                trained = (record.get("settings") or {}).get("algo", "ddpg")
                if trained != algo:
                    raise ValueError(
                        f"{str(path)!r} is an expert trained with {trained}, not {algo}: train into another folder, "
                        "or pass overwrite=True (--overwrite) to retrain every seed"
                    )
                found = expert_selection_of(record)
                if found != wanted:
                    raise ValueError(
                        f"{str(path)!r} is an expert saved with another selection ({_describe_selection(found)}, "
                        f"not {_describe_selection(wanted)}): train into another folder, or pass overwrite=True "
                        "(--overwrite) to retrain every seed"
                    )
                evaluation = record["evaluation"]
                kept_step = record.get("selection", {}).get("step", record.get("steps"))
            else:
                result = train_behavioral(
                    env_id,
                    steps,
                    path,
                    seed=seed,
                    overwrite=overwrite,
                    keep_best=keep_best,
                    eval_freq=eval_freq,
                    algo=algo,
                    **kwargs,
                )
                evaluation, kept_step = result.evaluation, result.selection["step"]
            ranking.append(
                {
                    "seed": seed,
                    "path": path.name,
                    "step": kept_step,
                    "mean_return": evaluation["mean_return"],
                    "std_return": evaluation["std_return"],
                }
            )
        ranking.sort(key=lambda entry: entry["mean_return"], reverse=True)
        if keep_best:
            selection = (
                f"each seed's best model of its evaluations every {eval_freq} env steps and at the end, seeds ranked "
                "by that kept model's mean return (deterministic, evaluation env seeded seed + 100 at every "
                "evaluation)"
            )
        else:
            selection = "best final evaluation return (deterministic, evaluation env seeded seed + 100)"
        index = {
            "env_id": env_id,
            "steps": steps,
            "n_seeds": n_seeds,
            "keep": keep,
            "selection": selection,
            "keep_best": keep_best,
            "eval_freq": eval_freq if keep_best else None,
            "algo": algo,
            "ranking": ranking,
            "kept": [entry["path"] for entry in ranking[:keep]],
            "versions": package_versions(),
            "created": utc_now(),
        }
        write_json(out / EXPERTS_INDEX, index)
    return ExpertsResult(out, ranking, [out / name for name in index["kept"]])


def _expert_class(path: pathlib.Path) -> type[DDPG] | type[TD3]:
    """
    The class that trained an expert file, from the provenance it holds (read without unpickling): TD3 for an expert
    :func:`train_behavioral` trained with ``algo="td3"``, DDPG otherwise (SB3's DDPG also reads a TD3 file).
    """
    try:
        provenance = read_model_data(path).get("behavioral_provenance")
    except ModelFileError:
        return DDPG  # check_model_file names the problem
    trained = provenance.get("algo") if isinstance(provenance, dict) else None
    return TD3 if trained == qualified_name(TD3) else DDPG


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
        agent = _expert_class(path)
        check_model_file(path, agent)
        try:
            # buffer_size=1: acting needs no replay buffer.
            model = agent.load(path, device=device, buffer_size=1)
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
