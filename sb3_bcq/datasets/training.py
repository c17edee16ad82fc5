"""Training one behavioural agent into an SB3 ``.zip`` with its provenance: the final model, or the best evaluated.

:func:`train_behavioral` saves the final model (the paper's), or with ``keep_best`` the best of noise-free
evaluations every ``eval_freq`` steps and at the end (:class:`BestModelKeeper`, kept in the run's checkpoints so that
a resumed run keeps it too). Batch 3 trains its experts with it (:mod:`sb3_bcq.datasets.experts`).
"""

from __future__ import annotations

import io
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any, cast

from stable_baselines3 import TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_bcq.common.arguments import positive_int, random_seed
from sb3_bcq.common.envs import make_eval_env
from sb3_bcq.common.evaluation import EVAL_SEED_OFFSET, PAPER_EVAL_EPISODES, PAPER_EVAL_FREQ, evaluate
from sb3_bcq.common.files import atomic_path, check_output, claimed_output, jsonable, write_json
from sb3_bcq.datasets.behavioral import PAPER_EXPLORATION_STD, BehavioralSettings
from sb3_bcq.datasets.behavioral_run import DEFAULT_CHECKPOINT_FREQ, BehavioralRun, as_callbacks, run_config
from sb3_bcq.datasets.io import file_sha256, package_versions, utc_now

PAPER_STEPS = 1_000_000  # Section 3.2 and Appendix C
DEFAULT_EVAL_FREQ = PAPER_EVAL_FREQ  # keep_best: evaluate every 5000 env steps, as Appendix C evaluates
BEST_MODEL_NAME = "best_model.zip"  # the kept model in a checkpoint
SELECTION_FINAL = "final"
SELECTION_BEST = "best of periodic evaluations"


class BestModelKeeper(BaseCallback):
    """
    Keeps the best model of a behavioural DDPG's periodic noise-free evaluations, for ``train_behavioral(...,
    keep_best=True)``: at every env step that is a multiple of ``eval_freq`` (before ``max_steps``), an evaluation of
    ``n_eval_episodes`` deterministic episodes on one evaluation env seeded ``seed`` each time, the seed of the final
    evaluation, so that every score, the final model's included, is measured on the same start states. A better mean
    return than any before replaces the kept model: a complete SB3 ``.zip`` of the model as it is then, held in
    memory. The caller offers the final model last (:meth:`consider`).

    It is also the run's :class:`~sb3_bcq.datasets.behavioral_run.CheckpointExtra`: each checkpoint of the run holds
    the kept model (``best_model.zip``, loadable with ``DDPG.load``) and, in its ``state.json``, its step and
    evaluation and every evaluation so far. A resumed run goes on from the checkpoint's record; evaluations made
    after the checkpoint are made again, as the training they measured is.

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

    def evaluate(self, model: BaseAlgorithm) -> dict[str, Any]:
        """:return: the model's evaluation (:func:`~sb3_bcq.common.evaluation.evaluate`), seeded as every other"""
        if self._eval_env is None:
            self._eval_env = make_eval_env(self.env_id)
        return evaluate(model, self._eval_env, self.n_eval_episodes, self.seed)

    def consider(self, model: BaseAlgorithm, step: int, evaluation: dict[str, Any], snapshot: bool = True) -> bool:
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
        # What set_parameters does with a file, here with the bytes in memory (its annotation names only paths).
        _, parameters, _ = load_from_zip_file(io.BytesIO(self._best_zip), device=model.device)
        model.set_parameters(parameters, exact_match=True, device=model.device)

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
    behavioral = BehavioralSettings(
        buffer_size=min(steps, PAPER_STEPS) if buffer_size is None else buffer_size,
        exploration_std=exploration_std,
        paper=paper,
        learning_starts=learning_starts,
        net_arch=net_arch,
        ddpg_kwargs=ddpg_kwargs,
        algo=algo,
    )
    eval_seed = seed + EVAL_SEED_OFFSET
    keeper: BestModelKeeper | None = None
    more: dict[str, Any] = {}
    if keep_best:
        keeper = BestModelKeeper(env_id, eval_freq, n_eval_episodes, eval_seed, steps)
        more = {"keep_best": True, "eval_freq": keeper.eval_freq, "n_eval_episodes": n_eval_episodes}
    config = run_config(env_id, behavioral, kind="behavioral", steps=steps, seed=seed, **more)
    with claimed_output(out, overwrite, folder=False):
        run = BehavioralRun(
            out,
            config,
            behavioral,
            checkpoint_freq=checkpoint_freq,
            resume=resume,
            device=device,
            record_states=False,
            extra=keeper,
        )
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
            "exploration": {
                "distribution": "gaussian",
                "std": behavioral.exploration_std,
                "space": "scaled [-1, 1], clipped",
            },
            **run.behavioral_record(),
            "evaluation": {"seed": eval_seed, "deterministic": True, **evaluation},
            "selection": selection,
            "versions": package_versions(),
            "created": utc_now(),
        }
        # An attribute of our own on SB3's model: saved in the .zip, restored by DDPG.load.
        cast(Any, run.model).behavioral_provenance = jsonable(provenance)
        check_output(out, overwrite, folder=False)
        with atomic_path(out) as tmp:
            run.model.save(tmp)
        write_json(out.with_suffix(".json"), {**provenance, "file": out.name, "sha256": file_sha256(out)})
        run.finish()
    return BehavioralResult(out, run.model, evaluation, jsonable(selection))


__all__ = ["BehavioralResult", "BestModelKeeper", "train_behavioral"]
