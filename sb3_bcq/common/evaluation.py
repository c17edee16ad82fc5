"""Appendix C's evaluation: the average return of episodes without exploration noise, on a separately seeded env.

Beside it, D4RL's normalised score (Fu et al. 2020, as Minari's ``get_normalized_score``, here in percent):
100 x (R - random) / (expert - random), for datasets that carry reference scores (:class:`ReferenceScores`), logged
as ``eval/normalized_return`` (:class:`NormalizedReturnCallback` for SB3's ``EvalCallback``); D4RL's published reference
scores of Hopper, HalfCheetah and Walker2d by env id (:func:`d4rl_reference_scores`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

PAPER_EVAL_FREQ = 5_000  # Appendix C: "evaluations every 5000 time steps,
PAPER_EVAL_EPISODES = 10  # where an evaluation measures the average reward from 10 episodes with no exploration noise"
# Evaluation envs are seeded seed + 100, as in the author's code, so they never replay the training env's episodes.
EVAL_SEED_OFFSET = 100


def paper_deterministic(model: Any) -> bool:
    """
    The ``deterministic`` flag of ``predict`` that acts as the paper does: False for the algorithms whose policy
    samples (BCQ's Eq. 9 and VAE-BC draw fresh latents at every step, as the paper and the author's code act), True
    for the others (DDPG, DQN, BC: no exploration noise). Read from the model's ``paper_deterministic`` attribute.

    :param model: anything with SB3's ``predict``
    """
    return bool(getattr(model, "paper_deterministic", True))


def evaluate(
    model: Any,
    env: VecEnv,
    n_eval_episodes: int = PAPER_EVAL_EPISODES,
    seed: int | None = None,
    deterministic: bool | None = None,
) -> dict[str, Any]:
    """
    Appendix C's evaluation: the average return of ``n_eval_episodes`` episodes with no exploration noise.

    :param model: anything with SB3's ``predict`` (DDPG, BCQ, the baselines)
    :param env: the evaluation env (:func:`sb3_bcq.common.envs.make_eval_env`)
    :param n_eval_episodes: number of episodes
    :param seed: seed of the env for this evaluation (the same seed gives every agent the same start states)
    :param deterministic: ``predict``'s flag (None: the paper's acting, :func:`paper_deterministic`)
    :return: ``returns``, ``lengths``, ``mean_return``, ``std_return``
    """
    if seed is not None:
        env.seed(seed)
    if deterministic is None:
        deterministic = paper_deterministic(model)
    # evaluate_policy's annotation joins its two kinds of result; return_episode_rewards=True gives the lists.
    returns, lengths = cast(
        tuple[list[float], list[int]],
        evaluate_policy(
            model,
            env,
            n_eval_episodes=n_eval_episodes,
            deterministic=deterministic,
            return_episode_rewards=True,
            warn=False,
        ),
    )
    return {
        "returns": [float(value) for value in returns],
        "lengths": [int(value) for value in lengths],
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
    }


NORMALIZED_RETURN_KEY = "eval/normalized_return"


@dataclass(frozen=True)
class ReferenceScores:
    """
    The two reference returns of D4RL's normalised score: 0 is a random policy's average return, 100 an expert's.

    :param min: the random policy's average episode return (Minari's ``ref_min_score``)
    :param max: the expert's (or the behavioural policy's) average episode return (Minari's ``ref_max_score``)
    :param source: where the two came from (Minari metadata, D4RL's constants, the dataset's episodes...)
    """

    min: float
    max: float
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("min", "max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not math.isfinite(value):
                raise ValueError(f"reference score {name} must be a finite number, got {value!r}")
        if self.max == self.min:
            raise ValueError(f"reference scores min and max are equal ({self.min:g}): no score can be normalised")

    def normalize(self, returns: Any) -> Any:
        """:return: 100 x (returns - min) / (max - min), for a number or an array"""
        scaled = 100.0 * (np.asarray(returns, dtype=np.float64) - self.min) / (self.max - self.min)
        return float(scaled) if scaled.ndim == 0 else scaled

    def to_json(self) -> dict[str, Any]:
        """:return: the scores as a dataset's provenance records them (``reference_scores``)"""
        return {"min": float(self.min), "max": float(self.max), "source": self.source}

    @classmethod
    def from_json(cls, record: Any) -> ReferenceScores | None:
        """:return: the scores of a provenance's ``reference_scores`` record (None when there is none)"""
        if not isinstance(record, dict) or record.get("min") is None or record.get("max") is None:
            return None
        return cls(float(record["min"]), float(record["max"]), str(record.get("source", "")))


# D4RL's published reference scores of its MuJoCo locomotion tasks (Fu et al. 2020; d4rl/gym_mujoco/__init__.py's
# *_RANDOM_SCORE and *_EXPERT_SCORE, d4rl/infos.py's REF_MIN_SCORE and REF_MAX_SCORE): one pair per env, the same for
# every dataset of it (hopper-medium-v2, hopper-expert-v2...). They were measured on D4RL's -v2 tasks (Gym's MuJoCo -v3
# envs under mujoco-py); Gymnasium's -v5 envs of the same names (other MuJoCo bindings, small model fixes) are close
# but not the same, so a score normalised with them is on D4RL's scale, not a D4RL result. Keyed by the env's name
# without its version: Hopper-v5, HalfCheetah-v5 and Walker2d-v5 take them.
D4RL_REFERENCE_SCORES = {
    "Hopper": ReferenceScores(-20.272305, 3234.3, "D4RL hopper-*-v2"),
    "HalfCheetah": ReferenceScores(-280.178953, 12135.0, "D4RL halfcheetah-*-v2"),
    "Walker2d": ReferenceScores(1.629008, 4592.3, "D4RL walker2d-*-v2"),
}


def d4rl_reference_scores(env_id: str) -> ReferenceScores | None:
    """
    :param env_id: a Gymnasium id (``Hopper-v5``)
    :return: D4RL's published reference scores of the env (:data:`D4RL_REFERENCE_SCORES`), or None for envs D4RL
        has none for (Pendulum, Reacher...)
    """
    name = re.sub(r"-v\d+$", "", env_id)
    return D4RL_REFERENCE_SCORES.get(name)


class NormalizedReturnCallback(BaseCallback):
    """
    Logs ``eval/normalized_return`` after each evaluation of SB3's ``EvalCallback``: its child callback
    (``EvalCallback(..., callback_after_eval=NormalizedReturnCallback(scores))``), reading the mean return the
    evaluation just logged. ``EvalCallback`` has dumped its own keys by then, so this one is dumped at the same step.

    :param reference_scores: the dataset's reference scores
    :param verbose: 1 prints each normalised return
    """

    def __init__(self, reference_scores: ReferenceScores, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.reference_scores = reference_scores
        self.last_normalized_return = float("nan")

    def _on_step(self) -> bool:
        mean_return = getattr(self.parent, "last_mean_reward", None)
        if mean_return is None or not math.isfinite(mean_return):
            return True
        self.last_normalized_return = self.reference_scores.normalize(mean_return)
        self.logger.record(NORMALIZED_RETURN_KEY, self.last_normalized_return)
        self.logger.dump(self.num_timesteps)
        if self.verbose:
            print(f"Normalized return: {self.last_normalized_return:.1f}")
        return True
