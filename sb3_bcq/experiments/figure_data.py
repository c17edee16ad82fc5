"""The figures' specs and the results they show: a grid folder's finished tasks, read as curves per panel.

Only folders with ``done.json`` are read: partial outputs never reach a figure or a table.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sb3_bcq.common.evaluation import ReferenceScores
from sb3_bcq.experiments.folders import changed_inputs, done_record
from sb3_bcq.experiments.planning import GridError, Task, data_path, planned_tasks, run_path
from sb3_bcq.experiments.records import EVALUATIONS_NAME, VALUES_NAME

BEHAVIORAL = "behavioral"
LABELS = {
    "bcq": "BCQ",
    "offline_ddpg": "DDPG",
    "offline_td3": "TD3",
    "offline_sac": "SAC",
    "dqn_discretized": "DQN",
    "bc": "BC",
    "vae_bc": "VAE-BC",
    "author_bcq": "BCQ (author's code)",
    BEHAVIORAL: "Behavioral",
}


FIGURES: dict[str, dict[str, Any]] = {
    "figure2": {
        "title": "Figure 2: DDPG in three off-policy settings",
        "settings": ["fixed", "concurrent", "imitation"],
        "algorithms": ["offline_ddpg"],
        "style": "trials",
    },
    "figure3": {
        "title": "Figure 3: BCQ and the baselines in the settings of Section 3.2",
        "settings": ["fixed", "concurrent", "imitation"],
        "algorithms": ["bcq", "author_bcq", "offline_ddpg", "dqn_discretized", "bc", "vae_bc"],
        "style": "band",
    },
    "figure4": {
        "title": "Figure 4: imperfect demonstrations (Batch 4)",
        "settings": ["noisy"],
        "algorithms": ["bcq", "author_bcq", "offline_ddpg", "dqn_discretized", "bc", "vae_bc"],
        "style": "trials",
    },
    "figure5": {
        "title": "Figure 5: a random behavioural policy (Appendix B)",
        "settings": ["random"],
        "algorithms": ["bcq", "author_bcq", "offline_ddpg"],
        "style": "band",
        "envs": ["Pendulum-v1", "Reacher-v5"],
        "panels": "envs",
    },
}
"""What each figure shows. The author's code (``author_bcq``) appears where a grid ran it."""


def figure_spec(
    figure: str, settings: Sequence[str] | None = None, algorithms: Sequence[str] | None = None
) -> dict[str, Any]:
    """
    :param figure: ``figure2`` ... ``figure5``
    :param settings: the settings to show instead of the figure's (e.g. one setting of Figure 3)
    :param algorithms: the algorithms to show instead of the figure's (e.g. a grid's variants)
    :return: the figure's spec with those replaced
    """
    if figure not in FIGURES:
        raise GridError(f"unknown figure {figure!r}; figures: {', '.join(FIGURES)}")
    spec = dict(FIGURES[figure])
    if settings:
        spec["settings"] = list(settings)
    if algorithms:
        spec["algorithms"] = list(algorithms)
    return spec


# --------------------------------------------------------------------------------------------------------------------
# Reading results


@dataclass
class Curve:
    """
    One trial's evaluations.

    :param seed: the seed
    :param timesteps: iterations (env steps for behavioural agents)
    :param returns: mean return of each evaluation
    :param reference_scores: the dataset's reference scores, when its ``evaluations.npz`` stores them
    """

    seed: int
    timesteps: np.ndarray
    returns: np.ndarray
    reference_scores: ReferenceScores | None = None


@dataclass
class ValueCurve:
    """
    One trial's value estimates and true values.

    :param seed: the seed
    :param timesteps: iterations of the value estimates
    :param q_mean: mean Q over each mini-batch
    :param true_timesteps: iterations of the true values
    :param true_value: mean discounted Monte Carlo return
    :param true_q: mean Q at the same pairs
    :param true_kind: ``restored`` or ``start_state``
    """

    seed: int
    timesteps: np.ndarray
    q_mean: np.ndarray
    true_timesteps: np.ndarray
    true_value: np.ndarray
    true_q: np.ndarray
    true_kind: str


@dataclass
class PanelResults:
    """
    The finished trials of one setting of one env.

    :param env_id: the env
    :param setting: the setting
    :param returns: per agent (algorithms and ``behavioral``), one curve per finished seed
    :param values: per agent, one value curve per finished seed that has them
    :param batch_returns: per seed, the average return of the complete episodes in the dataset
    :param batch_seeds: the seeds of ``batch_returns``
    :param random_returns: per seed, the average episode return of the same env's ``random`` setting dataset
        (Appendix B's uniformly random policy), where the grid has it: the random reference of this dataset
    """

    env_id: str
    setting: str
    returns: dict[str, list[Curve]] = field(default_factory=dict)
    values: dict[str, list[ValueCurve]] = field(default_factory=dict)
    batch_returns: list[float] = field(default_factory=list)
    batch_seeds: list[int] = field(default_factory=list)
    random_returns: dict[int, float] = field(default_factory=dict)

    @property
    def empty(self) -> bool:
        return not any(self.returns.values())


def read_evaluations(path: pathlib.Path, seed: int) -> Curve | None:
    """An ``evaluations.npz`` (SB3's ``EvalCallback`` layout) as a curve of mean returns."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as data:
        timesteps, results = data["timesteps"], data["results"]
        scores = (
            ReferenceScores(float(data["ref_min_score"]), float(data["ref_max_score"]))
            if "ref_min_score" in data.files and "ref_max_score" in data.files
            else None
        )
    if timesteps.size == 0:
        return None
    return Curve(seed, timesteps.astype(np.int64), results.reshape(len(timesteps), -1).mean(axis=1), scores)


def read_values(path: pathlib.Path, seed: int) -> ValueCurve | None:
    """A protocol ``values.npz``."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as data:
        curve = ValueCurve(
            seed,
            data["timesteps"],
            data["q_mean"],
            data["true_timesteps"],
            data["true_value"],
            data["true_q"],
            str(data["true_kind"]),
        )
    return curve if curve.timesteps.size or curve.true_timesteps.size else None


def _batch_return(dataset: pathlib.Path) -> float | None:
    record = dataset / "provenance.json"
    if not record.is_file():
        return None
    return (json.loads(record.read_text()).get("episodes") or {}).get("mean_return")


def _append(target: dict[str, list], agent: str, item: Any) -> None:
    if item is not None:
        target.setdefault(agent, []).append(item)


def load_panel(
    root: str | os.PathLike, env_id: str, setting: str, algorithms: Sequence[str], tasks: list[Task] | None = None
) -> PanelResults:
    """
    The finished results of one setting of one env in a grid folder.

    :param root: the grid folder
    :param env_id: the env
    :param setting: the setting
    :param algorithms: the algorithms to read
    :param tasks: the planned tasks (None: read ``plan.json``)
    :return: the results (empty lists where nothing finished)
    """
    root = pathlib.Path(root)
    tasks = planned_tasks(root) if tasks is None else tasks
    planned = {task.path: task for task in tasks}
    seeds = sorted(
        {
            int(task.params["seed"])
            for task in tasks
            if task.kind in ("train", "concurrent")
            and task.params.get("env_id") == env_id
            and task.path.startswith(f"runs/{env_id}/{setting}/")
        }
    )
    panel = PanelResults(env_id, setting)
    behavioral_seeds: set[int] = set()

    def finished(path: str) -> bool:
        if path not in planned:
            return False
        record = done_record(root, planned[path])
        # Finished, with the settings of the plan and on the datasets its folder now holds (not a stale result of
        # other settings, nor one on a dataset since remade with other contents).
        if record is None or record.get("config_hash") != planned[path].config_hash:
            return False
        return not changed_inputs(root, planned[path], record)

    for seed in seeds:
        for algo in algorithms:
            path = run_path(env_id, setting, algo, seed)
            if not finished(path):
                continue
            folder = root / path
            if setting == "concurrent":
                _append(panel.returns, algo, read_evaluations(folder / "concurrent" / algo / EVALUATIONS_NAME, seed))
                _append(panel.values, algo, read_values(folder / "protocol" / algo / VALUES_NAME, seed))
                if seed not in behavioral_seeds:
                    # Every cell of a seed runs the same behavioural DDPG (same seed, same settings): draw one.
                    behavioral_seeds.add(seed)
                    evaluations = folder / "concurrent" / BEHAVIORAL / EVALUATIONS_NAME
                    _append(panel.returns, BEHAVIORAL, read_evaluations(evaluations, seed))
                    _append(panel.values, BEHAVIORAL, read_values(folder / "protocol" / BEHAVIORAL / VALUES_NAME, seed))
            else:
                _append(panel.returns, algo, read_evaluations(folder / EVALUATIONS_NAME, seed))
                _append(panel.values, algo, read_values(folder / VALUES_NAME, seed))
        if setting == "concurrent":
            continue
        dataset_task = data_path(env_id, setting, seed)
        if not finished(dataset_task):
            continue
        value = _batch_return(root / dataset_task / "dataset")
        if value is not None:
            panel.batch_returns.append(float(value))
            panel.batch_seeds.append(seed)
        random_task = data_path(env_id, "random", seed)
        if setting != "random" and finished(random_task):
            random_return = _batch_return(root / random_task / "dataset")
            if random_return is not None:
                panel.random_returns[seed] = float(random_return)
        if setting == "fixed":
            folder = root / dataset_task / BEHAVIORAL
            _append(panel.returns, BEHAVIORAL, read_evaluations(folder / EVALUATIONS_NAME, seed))
            _append(panel.values, BEHAVIORAL, read_values(folder / VALUES_NAME, seed))
    return panel


def dataset_scores(panel: PanelResults) -> dict[int, ReferenceScores]:
    """
    Each seed's reference scores for normalising by the dataset itself: those its runs' ``evaluations.npz`` record
    (the dataset's provenance ``reference_scores``), else the random-setting dataset's average return of the same env
    and seed as 0 and this dataset's average episode return (the behavioural policy's) as 100.

    :param panel: the results of one setting of one env
    :return: per seed, its scores; seeds with neither are left out
    """
    scores: dict[int, ReferenceScores] = {}
    for curves in panel.returns.values():
        for curve in curves:
            if curve.reference_scores is not None:
                scores.setdefault(curve.seed, curve.reference_scores)
    for seed, behavioral in zip(panel.batch_seeds, panel.batch_returns, strict=True):
        random = panel.random_returns.get(seed)
        if seed not in scores and random is not None and random != behavioral:
            source = "random-setting dataset's return (0), this dataset's return (100)"
            scores[seed] = ReferenceScores(random, behavioral, source)
    return scores


def figure_panels(
    root: str | os.PathLike, figure: str, envs: Sequence[str] | None = None, spec: dict[str, Any] | None = None
) -> list[tuple[str, list[PanelResults]]]:
    """
    :param root: the grid folder
    :param figure: ``figure2`` ... ``figure5``
    :param envs: the envs (None: the figure's, or every env of the grid)
    :param spec: the figure's spec (None: :data:`FIGURES`'s; see :func:`figure_spec`)
    :return: (file stem, panels) per output file
    """
    spec = figure_spec(figure) if spec is None else spec
    tasks = planned_tasks(root)
    if envs is None:
        grid_envs = sorted({task.params["env_id"] for task in tasks if "env_id" in task.params})
        envs = [env for env in spec.get("envs", grid_envs) if env in grid_envs] or grid_envs
    if spec.get("panels") == "envs":
        panels = [
            load_panel(root, env, setting, spec["algorithms"], tasks) for env in envs for setting in spec["settings"]
        ]
        return [(figure, panels)]
    return [
        (f"{figure}_{env}", [load_panel(root, env, setting, spec["algorithms"], tasks) for setting in spec["settings"]])
        for env in envs
    ]


# --------------------------------------------------------------------------------------------------------------------
# The learners' range


def last_iteration(panel: PanelResults, algorithms: Sequence[str]) -> int:
    """The last iteration any algorithm (not the behavioural agent) recorded: the x-range of a panel."""
    last = 0
    for algo in algorithms:
        for curve in panel.returns.get(algo, []):
            last = max(last, int(curve.timesteps[-1]))
        for values in panel.values.get(algo, []):
            for steps in (values.timesteps, values.true_timesteps):
                if steps.size:
                    last = max(last, int(steps[-1]))
    return last


def _cut_returns(curve: Curve, last: int) -> Curve:
    keep = curve.timesteps <= last
    return replace(curve, timesteps=curve.timesteps[keep], returns=curve.returns[keep])


def _cut_values(curve: ValueCurve, last: int) -> ValueCurve:
    keep, true_keep = curve.timesteps <= last, curve.true_timesteps <= last
    return replace(
        curve,
        timesteps=curve.timesteps[keep],
        q_mean=curve.q_mean[keep],
        true_timesteps=curve.true_timesteps[true_keep],
        true_value=curve.true_value[true_keep],
        true_q=curve.true_q[true_keep],
    )


def cut_behavioral(panel: PanelResults, last: int) -> PanelResults:
    """The panel with the behavioural agent's curves cut at iteration ``last``, so that the y-range is the plotted
    range's (the fixed setting's behavioural DDPG runs longer than the learners train). With ``last`` 0 (no learner
    has recorded anything yet) there is no range to cut to, and the panel is returned as it is."""
    if not last:
        return panel
    returns, values = dict(panel.returns), dict(panel.values)
    if returns.get(BEHAVIORAL):
        cut = [_cut_returns(curve, last) for curve in returns[BEHAVIORAL]]
        returns[BEHAVIORAL] = [curve for curve in cut if curve.timesteps.size]
    if values.get(BEHAVIORAL):
        values[BEHAVIORAL] = [_cut_values(curve, last) for curve in values[BEHAVIORAL]]
    return replace(panel, returns=returns, values=values)


__all__ = [
    "BEHAVIORAL",
    "FIGURES",
    "LABELS",
    "Curve",
    "PanelResults",
    "ValueCurve",
    "cut_behavioral",
    "dataset_scores",
    "figure_panels",
    "figure_spec",
    "last_iteration",
    "load_panel",
    "read_evaluations",
    "read_values",
]
