"""A run's records, rewritten after each one: ``evaluations.npz`` (SB3's ``EvalCallback`` layout) and ``values.npz``."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

import numpy as np

from sb3_bcq.common.evaluation import ReferenceScores
from sb3_bcq.common.files import savez
from sb3_bcq.evaluation.true_values import TrueValue

EVALUATIONS_NAME = "evaluations.npz"
VALUES_NAME = "values.npz"


def _reference_arrays(scores: ReferenceScores | None) -> dict[str, np.ndarray]:
    """Reference scores as ``evaluations.npz`` stores them (Minari's names), nothing when there are none."""
    if scores is None:
        return {}
    return {"ref_min_score": np.asarray(scores.min), "ref_max_score": np.asarray(scores.max)}


def _matrix(rows: list, dtype: type) -> np.ndarray:
    """A list of equal-length rows as a 2-d array, (0, 0) when empty."""
    return np.asarray(rows, dtype=dtype) if rows else np.zeros((0, 0), dtype=dtype)


class EvaluationLog:
    """
    Evaluations in SB3's ``EvalCallback`` layout: ``timesteps`` (n,), ``results`` and ``ep_lengths``
    (n, episodes).

    :param path: the ``evaluations.npz`` to write
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = pathlib.Path(path)
        self.timesteps: list[int] = []
        self.results: list[list[float]] = []
        self.ep_lengths: list[list[int]] = []
        # predict()'s flag in these evaluations, stored beside SB3's layout when known (rl_zoo3 reads only its keys).
        self.deterministic: bool | None = None
        # The dataset's reference scores, stored beside them when it has some (the tables' normalised returns).
        self.reference_scores: ReferenceScores | None = None

    def __len__(self) -> int:
        return len(self.timesteps)

    def add(self, step: int, returns: Sequence[float], lengths: Sequence[int]) -> None:
        self.timesteps.append(int(step))
        self.results.append([float(value) for value in returns])
        self.ep_lengths.append([int(value) for value in lengths])
        self.save()

    def save(self) -> None:
        savez(
            self.path,
            **{
                "timesteps": np.asarray(self.timesteps, dtype=np.int64),
                "results": _matrix(self.results, np.float64),
                "ep_lengths": _matrix(self.ep_lengths, np.int64),
                **({} if self.deterministic is None else {"deterministic": np.asarray(self.deterministic)}),
                **_reference_arrays(self.reference_scores),
            },
        )

    def resume(self, step: int) -> None:
        """Reload what a previous process wrote, keeping the records up to ``step`` (the checkpoint's)."""
        if not self.path.is_file():
            return
        with np.load(self.path, allow_pickle=False) as data:
            keep = data["timesteps"] <= step
            self.timesteps = data["timesteps"][keep].tolist()
            self.results = data["results"][keep].tolist()
            self.ep_lengths = data["ep_lengths"][keep].tolist()
        self.save()


class ValueLog:
    """
    Value estimates and true values of one agent, written as ``values.npz``:

    - ``timesteps``, ``q_mean``, ``q_std``: Appendix C's value estimates (mean and spread of Q over a mini-batch);
    - ``true_timesteps``, ``true_value`` (mean discounted return), ``true_q`` (mean Q at the same pairs),
      ``true_returns`` and ``true_lengths`` (per rollout), ``true_replay_error``; ``true_kind`` (``restored`` or
      ``start_state``), ``gamma``, ``n_pairs``, ``max_steps`` (-1: none).

    :param path: the ``values.npz`` to write
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = pathlib.Path(path)
        self.timesteps: list[int] = []
        self.q_mean: list[float] = []
        self.q_std: list[float] = []
        self.true_timesteps: list[int] = []
        self.true_value: list[float] = []
        self.true_q: list[float] = []
        self.true_returns: list[list[float]] = []
        self.true_lengths: list[list[int]] = []
        self.true_replay_error: list[float] = []
        self.true_kind = ""
        self.gamma = float("nan")
        self.n_pairs = 0
        self.max_steps = -1

    def add_estimate(self, step: int, mean: float, std: float) -> None:
        self.timesteps.append(int(step))
        self.q_mean.append(mean)
        self.q_std.append(std)
        self.save()

    def add_true_value(self, step: int, estimate: TrueValue, gamma: float, max_steps: int | None) -> None:
        self.true_timesteps.append(int(step))
        self.true_value.append(estimate.mean)
        self.true_q.append(estimate.q_mean)
        self.true_returns.append(estimate.returns.tolist())
        self.true_lengths.append(estimate.lengths.tolist())
        self.true_replay_error.append(estimate.replay_error)
        self.true_kind, self.gamma = estimate.kind, gamma
        self.n_pairs, self.max_steps = len(estimate.returns), -1 if max_steps is None else int(max_steps)
        self.save()

    def save(self) -> None:
        savez(
            self.path,
            **{
                "timesteps": np.asarray(self.timesteps, dtype=np.int64),
                "q_mean": np.asarray(self.q_mean, dtype=np.float64),
                "q_std": np.asarray(self.q_std, dtype=np.float64),
                "true_timesteps": np.asarray(self.true_timesteps, dtype=np.int64),
                "true_value": np.asarray(self.true_value, dtype=np.float64),
                "true_q": np.asarray(self.true_q, dtype=np.float64),
                "true_returns": _matrix(self.true_returns, np.float64),
                "true_lengths": _matrix(self.true_lengths, np.int64),
                "true_replay_error": np.asarray(self.true_replay_error, dtype=np.float64),
                "true_kind": np.asarray(self.true_kind),
                "gamma": np.asarray(self.gamma),
                "n_pairs": np.asarray(self.n_pairs),
                "max_steps": np.asarray(self.max_steps),
            },
        )

    def resume(self, step: int) -> None:
        """Reload what a previous process wrote, keeping the records up to ``step`` (the checkpoint's)."""
        if not self.path.is_file():
            return
        with np.load(self.path, allow_pickle=False) as data:
            keep = data["timesteps"] <= step
            self.timesteps = data["timesteps"][keep].tolist()
            self.q_mean = data["q_mean"][keep].tolist()
            self.q_std = data["q_std"][keep].tolist()
            keep = data["true_timesteps"] <= step
            self.true_timesteps = data["true_timesteps"][keep].tolist()
            self.true_value = data["true_value"][keep].tolist()
            self.true_q = data["true_q"][keep].tolist()
            self.true_returns = data["true_returns"][keep].tolist()
            self.true_lengths = data["true_lengths"][keep].tolist()
            self.true_replay_error = data["true_replay_error"][keep].tolist()
            self.true_kind = str(data["true_kind"])
            self.gamma = float(data["gamma"])
            self.n_pairs, self.max_steps = int(data["n_pairs"]), int(data["max_steps"])
        self.save()


__all__ = ["EVALUATIONS_NAME", "VALUES_NAME", "EvaluationLog", "ValueLog"]
