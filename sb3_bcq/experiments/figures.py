"""Figures 2-5 and the summary table, from a grid's finished tasks only.

Each figure has one column per panel (a setting of one env, or for Figure 5 one env of the random batch) and two
rows: the average return over iterations, and the value estimates. As in the paper:

- returns: each trial thin with the mean in bold (Figures 2 and 4), or the mean with a shaded band of half a
  standard deviation over seeds (Figures 3 and 5); the behavioural agent's own curve (fixed and concurrent
  settings) in black; the average return of the episodes in the batch as a straight dashed line;
- values: each trial's value estimate thin, the mean in bold; the true value (Monte Carlo returns, Appendix C)
  dotted in the algorithm's colour; the behavioural DDPG's estimates in black where it has them. The axis is
  logarithmic (symmetric-logarithmic when values are negative) when the values span more than two decades.

Only folders with ``done.json`` are read: partial outputs never reach a figure or a table.
"""

from __future__ import annotations

import json
import os
import pathlib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sb3_bcq.common.evaluation import ReferenceScores
from sb3_bcq.common.files import atomic_path, write_text
from sb3_bcq.experiments.folders import DONE_NAME
from sb3_bcq.experiments.planning import SETTING_TITLES, GridError, Task, data_path, planned_tasks, run_path
from sb3_bcq.experiments.protocol import EVALUATIONS_NAME, VALUES_NAME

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
COLORS = {
    "bcq": "tab:red",
    "offline_ddpg": "tab:blue",
    "offline_td3": "tab:cyan",
    "offline_sac": "tab:brown",
    "dqn_discretized": "tab:orange",
    "bc": "tab:green",
    "vae_bc": "tab:purple",
    "author_bcq": "tab:pink",
    BEHAVIORAL: "black",
}
_NAMED = frozenset(COLORS)
# Colours for agents outside COLORS (a grid's variants), in order of first use: the same agent keeps its colour in
# every panel of a figure, and none repeats a named agent's.
SPARE_COLORS = ("tab:olive", "tab:gray", "gold", "navy", "teal", "maroon")
LOG_SPAN = 100.0  # two decades


def agent_color(agent: str) -> str:
    """The colour of ``agent``'s lines: its own in :data:`COLORS`, else the next spare one, kept from then on."""
    if agent not in COLORS:
        free = [color for color in SPARE_COLORS if color not in COLORS.values()]
        COLORS[agent] = free[0] if free else SPARE_COLORS[len(COLORS) % len(SPARE_COLORS)]
    return COLORS[agent]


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
    """

    env_id: str
    setting: str
    returns: dict[str, list[Curve]] = field(default_factory=dict)
    values: dict[str, list[ValueCurve]] = field(default_factory=dict)
    batch_returns: list[float] = field(default_factory=list)
    batch_seeds: list[int] = field(default_factory=list)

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
        record = root / path / DONE_NAME
        # Finished, and with the settings of the plan (not a stale result of other settings).
        return record.is_file() and json.loads(record.read_text()).get("config_hash") == planned[path].config_hash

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
        if setting == "fixed":
            folder = root / dataset_task / BEHAVIORAL
            _append(panel.returns, BEHAVIORAL, read_evaluations(folder / EVALUATIONS_NAME, seed))
            _append(panel.values, BEHAVIORAL, read_values(folder / VALUES_NAME, seed))
    return panel


# --------------------------------------------------------------------------------------------------------------------
# Plotting


def _stack(curves: list[Any], x: str, y: str) -> tuple[np.ndarray, np.ndarray]:
    """Trials on their common x (the shortest trial's grid, so that a mean is over every trial)."""
    length = min(len(getattr(curve, x)) for curve in curves)
    return getattr(curves[0], x)[:length], np.stack([np.asarray(getattr(curve, y))[:length] for curve in curves])


def value_scale(values: Sequence[np.ndarray]) -> str:
    """``log`` (or ``symlog`` with negative values) when finite values span more than two decades, else ``linear``."""
    finite = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in values] or [np.zeros(0)])
    finite = finite[np.isfinite(finite)]
    magnitude = np.abs(finite[finite != 0])
    if magnitude.size < 2:
        return "linear"
    span = magnitude.max() / max(np.percentile(magnitude, 10), 1e-12)
    if span <= LOG_SPAN:
        return "linear"
    return "log" if finite.min() > 0 else "symlog"


def _last_iteration(panel: PanelResults, algorithms: Sequence[str]) -> int:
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


def _clipped(panel: PanelResults, last: int) -> PanelResults:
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


def _marker(x: np.ndarray) -> str | None:
    """A marker for a curve of one or two points, which a line alone would hide."""
    return "o" if len(x) <= 2 else None


def _plot_returns(ax: Any, panel: PanelResults, algorithms: Sequence[str], style: str) -> None:
    for agent in [*algorithms, BEHAVIORAL]:
        curves = panel.returns.get(agent) or []
        if not curves:
            continue
        color, label = agent_color(agent), LABELS.get(agent, agent)
        x, ys = _stack(curves, "timesteps", "returns")
        mean = ys.mean(axis=0)
        if style == "band":
            half_std = 0.5 * ys.std(axis=0)
            ax.fill_between(x, mean - half_std, mean + half_std, color=color, alpha=0.2, linewidth=0)
            ax.plot(x, mean, color=color, linewidth=1.8, label=label, marker=_marker(x))
        else:
            for curve in curves:
                ax.plot(curve.timesteps, curve.returns, color=color, linewidth=0.6, alpha=0.5)
            ax.plot(x, mean, color=color, linewidth=2.0, label=label, marker=_marker(x))
    if panel.batch_returns:
        ax.axhline(float(np.mean(panel.batch_returns)), color="0.35", linestyle="--", linewidth=1.2, label="Batch")


def _plot_values(ax: Any, panel: PanelResults, algorithms: Sequence[str]) -> None:
    plotted = []
    for agent in [*algorithms, BEHAVIORAL]:
        curves = panel.values.get(agent) or []
        estimated = [curve for curve in curves if curve.timesteps.size]
        color, label = agent_color(agent), LABELS.get(agent, agent)
        if estimated:
            for curve in estimated:
                ax.plot(curve.timesteps, curve.q_mean, color=color, linewidth=0.6, alpha=0.5)
            x, ys = _stack(estimated, "timesteps", "q_mean")
            ax.plot(x, ys.mean(axis=0), color=color, linewidth=2.0, label=label)
            plotted.append(ys)
        true = [curve for curve in curves if curve.true_timesteps.size]
        if true:
            x, ys = _stack(true, "true_timesteps", "true_value")
            kind = "start states" if true[0].true_kind == "start_state" else "true"
            ax.plot(x, ys.mean(axis=0), color=color, linestyle=":", linewidth=2.0, label=f"{label} ({kind} value)")
            plotted.append(ys)
    scale = value_scale(plotted)
    if scale == "symlog":
        magnitude = np.abs(np.concatenate([p.ravel() for p in plotted]))
        # Linear within ±1 at least: values near zero of either sign would otherwise crowd the ticks.
        threshold = float(np.percentile(magnitude[magnitude > 0], 25)) if np.any(magnitude > 0) else 1.0
        ax.set_yscale("symlog", linthresh=max(threshold, 1.0))
    elif scale == "log":
        ax.set_yscale("log")


def plot_panels(
    panels: list[PanelResults],
    algorithms: Sequence[str],
    path_stem: str | os.PathLike,
    title: str = "",
    style: str = "band",
    formats: Sequence[str] = ("png", "pdf"),
) -> list[pathlib.Path]:
    """
    Draw panels side by side, returns above values, and save them.

    :param panels: one per column
    :param algorithms: the algorithms to draw (with the behavioural agent wherever it has results)
    :param path_stem: the output path without suffix
    :param title: the figure's title
    :param style: ``band`` (mean, half standard deviation shaded) or ``trials`` (each trial thin, mean bold)
    :param formats: file formats (suffixes) to write
    :return: the written files
    """
    # The plots extra, imported only to draw: tables and the rest of the experiments run without matplotlib.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if style not in ("band", "trials"):
        raise ValueError(f"style must be 'band' or 'trials', got {style!r}")
    # Wide enough for the title and a legend row even with one panel.
    figure = Figure(figsize=(max(4.2 * len(panels), 8.0), 6.8), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, len(panels), squeeze=False)
    for column, panel in enumerate(panels):
        top, bottom = axes[0, column], axes[1, column]
        last = _last_iteration(panel, algorithms)
        panel = _clipped(panel, last)
        _plot_returns(top, panel, algorithms, style)
        _plot_values(bottom, panel, algorithms)
        top.set_title(f"{panel.env_id}: {SETTING_TITLES.get(panel.setting, panel.setting)}")
        if last:
            # The behavioural DDPG of the fixed setting runs longer than the learners train: show the learners' range.
            for ax in (top, bottom):
                ax.set_xlim(0, last)
        top.set_ylabel("Average return")
        bottom.set_ylabel("Estimated value")
        bottom.set_xlabel("Iterations")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
            if panel.empty:
                ax.text(0.5, 0.5, "no finished runs", transform=ax.transAxes, ha="center", va="center")
    handles: dict[str, Any] = {}
    for ax in axes.ravel():
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    if handles:
        # Two columns of labels per panel at most: a one-panel figure's long labels cut off at its edges otherwise.
        ncols = min(len(handles), 4, 2 * len(panels))
        figure.legend(list(handles.values()), list(handles), loc="outside lower center", ncols=ncols)
    if title:
        figure.suptitle(title)
    stem = pathlib.Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for suffix in formats:
        path = stem.with_name(f"{stem.name}.{suffix}")
        with atomic_path(path) as tmp:
            figure.savefig(tmp, format=suffix, bbox_inches="tight")
        written.append(path)
    return written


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


def plot_figure(
    root: str | os.PathLike,
    figure: str,
    envs: Sequence[str] | None = None,
    out: str | os.PathLike | None = None,
    formats: Sequence[str] = ("png", "pdf"),
    settings: Sequence[str] | None = None,
    algorithms: Sequence[str] | None = None,
) -> list[pathlib.Path]:
    """
    Draw one of the paper's figures from a grid folder's finished tasks.

    :param root: the grid folder
    :param figure: ``figure2`` ... ``figure5``
    :param envs: the envs (None: the figure's, or every env of the grid)
    :param out: the output folder (None: ``root/figures``)
    :param formats: file formats to write
    :param settings: the settings to show instead of the figure's
    :param algorithms: the algorithms to show instead of the figure's
    :return: the written files
    """
    spec = figure_spec(figure, settings, algorithms)
    out = pathlib.Path(root) / "figures" if out is None else pathlib.Path(out)
    written = []
    for stem, panels in figure_panels(root, figure, envs, spec):
        written += plot_panels(panels, spec["algorithms"], out / stem, spec["title"], spec["style"], formats)
    return written


# --------------------------------------------------------------------------------------------------------------------
# The summary table


# The IQM's interval: rliable's 95% stratified bootstrap (percentile), with a fixed seed so that the same results
# give the same table (every cell is resampled from that seed: a cell's text depends on its values alone). Each
# repetition is one call of scipy's trim_mean, so a cell of several seeds costs 2000 of them (2-4 s on a busy
# 2-core machine); between bootstrap seeds the interval's ends move by a few percent of the std over seeds.
IQM_REPS = 2000
IQM_SEED = 0
IQM_NOTE = (
    f"IQM: interquartile mean over seeds [95% stratified bootstrap CI, rliable, {IQM_REPS} repetitions]; "
    "under 4 seeds the IQM is the mean, one seed has no interval [–]"
)


def _mean_std(values: Sequence[float]) -> str:
    if not values:
        return "–"
    array = np.asarray(values, dtype=np.float64)
    return f"{array.mean():.1f} ± {array.std():.1f} ({array.size})"


def _iqm_interval(values: Sequence[float]) -> str:
    """
    The interquartile mean over seeds (rliable's ``aggregate_iqm``, the mean of the middle half: a 25% trimmed
    mean, which trims nothing under 4 seeds) and its 95% stratified bootstrap interval (``get_interval_estimates``,
    the seeds as runs of one task), e.g. ``IQM 1200.1 [1100.0, 1300.2]``; one seed: ``IQM 1234.5 [–]``.
    """
    if not values:
        return "–"
    # The plots extra, imported only for a table: the rest of the experiments run without rliable.
    from rliable import library, metrics

    scores = np.asarray(values, dtype=np.float64).reshape(-1, 1)  # runs x tasks

    def iqm(runs: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(runs)])

    if scores.shape[0] == 1:  # a bootstrap of one run is that run: a zero-width interval that says nothing
        return f"IQM {iqm(scores)[0]:.1f} [–]"
    # rliable 1.2.0's StratifiedBootstrap draws from NumPy's global RandomState, not from the random_state it is
    # given (which it only hands to arch): seed the global one for the call, and put it back after.
    state = np.random.get_state()
    np.random.seed(IQM_SEED)
    try:
        with warnings.catch_warnings():
            # arch deprecates random_state= for generator=, which rliable does not pass.
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            point, interval = library.get_interval_estimates(
                {"cell": scores}, iqm, reps=IQM_REPS, random_state=np.random.RandomState(IQM_SEED)
            )
    finally:
        np.random.set_state(state)
    low, high = np.asarray(interval["cell"], dtype=np.float64).ravel()
    return f"IQM {point['cell'][0]:.1f} [{low:.1f}, {high:.1f}]"


def _cell(values: Sequence[float]) -> str:
    """A final-return cell: mean ± std (seeds) and the IQM with its interval, or ``–`` without seeds."""
    return f"{_mean_std(values)}; {_iqm_interval(values)}" if values else "–"


def summary_table(panels: list[PanelResults], algorithms: Sequence[str]) -> str:
    """
    Markdown tables: the final return of each algorithm in each panel (mean ± std over seeds, seeds in
    parentheses, then the IQM over seeds with its 95% stratified bootstrap interval) beside the behavioural return
    (the batch's average episode return; in the concurrent setting, the behavioural agent's final evaluation), and
    the final value estimate beside the final true value.

    :param panels: the columns
    :param algorithms: the rows
    :return: the markdown
    """
    header = "| | " + " | ".join(f"{p.env_id} {SETTING_TITLES.get(p.setting, p.setting)}" for p in panels) + " |"
    rule = "|---|" + "---|" * len(panels)
    lines = [f"Final average return, mean ± std over seeds (number of seeds); {IQM_NOTE}.", "", header, rule]
    for algo in algorithms:
        cells = [_cell([float(curve.returns[-1]) for curve in p.returns.get(algo, [])]) for p in panels]
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    behavioral = []
    for p in panels:
        if p.setting == "concurrent":
            behavioral.append(_cell([float(curve.returns[-1]) for curve in p.returns.get(BEHAVIORAL, [])]))
        else:
            behavioral.append(_cell(p.batch_returns))
    lines.append("| Behavioral (batch; concurrent: agent) | " + " | ".join(behavioral) + " |")
    lines += _normalized_table(panels, algorithms, header, rule)
    lines += ["", "Final value estimate / final true value, means over seeds.", "", header, rule]
    for algo in algorithms:
        cells = []
        for p in panels:
            curves = p.values.get(algo, [])
            q = [float(c.q_mean[-1]) for c in curves if c.q_mean.size]
            true = [float(c.true_value[-1]) for c in curves if c.true_value.size]
            cells.append(
                "–"
                if not q and not true
                else f"{np.mean(q) if q else float('nan'):.1f} / {np.mean(true) if true else float('nan'):.1f}"
            )
        if any(cell != "–" for cell in cells):
            lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    return "\n".join(lines + _per_seed_tables(panels, algorithms, header, rule)) + "\n"


def _normalized_table(panels: list[PanelResults], algorithms: Sequence[str], header: str, rule: str) -> list[str]:
    """
    The final returns normalised with the datasets' reference scores (D4RL's score, 100 x (R - random) /
    (expert - random)), for the trials whose ``evaluations.npz`` stores them; no table when none does.
    """

    def normalized(curves: list[Curve]) -> list[float]:
        return [
            float(curve.reference_scores.normalize(curve.returns[-1]))
            for curve in curves
            if curve.reference_scores is not None
        ]

    rows = [
        (algo, [_cell(normalized(p.returns.get(algo, []))) for p in panels])
        for algo in algorithms
        if any(normalized(p.returns.get(algo, [])) for p in panels)
    ]
    if not rows:
        return []
    title = (
        f"Final normalised return (100: the expert's reference score, 0: random), mean ± std over seeds; {IQM_NOTE}."
    )
    lines = ["", title, "", header, rule]
    return lines + [f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |" for algo, cells in rows]


def _seeds_row(label: str, cells: list[list[str]]) -> list[str]:
    """One markdown row of per-seed cells (``seed k: ...`` joined by an escaped bar), or none if all are empty."""
    if not any(cells):
        return []
    return [f"| {label} | " + " | ".join(" \\| ".join(cell) or "–" for cell in cells) + " |"]


def _per_seed_tables(panels: list[PanelResults], algorithms: Sequence[str], header: str, rule: str) -> list[str]:
    """
    Each trial apart, because a mean over two or three seeds and one final point hide a lot: every evaluation of
    every seed (the behavioural agent's within the learners' range), the batch's return per seed, and each seed's
    final value estimate against its final true value.
    """
    clipped = [_clipped(p, _last_iteration(p, algorithms)) for p in panels]
    lines = ["", "Every evaluation per seed, in order (seed k: the returns at each evaluation).", "", header, rule]
    for agent in [*algorithms, BEHAVIORAL]:
        cells = [
            [f"seed {c.seed}: " + " ".join(f"{r:.0f}" for r in c.returns) for c in p.returns.get(agent, [])]
            for p in clipped
        ]
        lines += _seeds_row(LABELS.get(agent, agent), cells)
    batch = [[f"seed {k}: {r:.1f}" for k, r in zip(p.batch_seeds, p.batch_returns, strict=True)] for p in panels]
    lines += _seeds_row("Batch's average return", batch)
    lines += ["", "Final value estimate / final true value per seed.", "", header, rule]
    for agent in algorithms:
        cells = [
            [
                f"seed {c.seed}: "
                + (f"{c.q_mean[-1]:.1f}" if c.q_mean.size else "–")
                + " / "
                + (f"{c.true_value[-1]:.1f}" if c.true_value.size else "–")
                for c in p.values.get(agent, [])
            ]
            for p in panels
        ]
        lines += _seeds_row(LABELS.get(agent, agent), cells)
    return lines


def write_table(
    root: str | os.PathLike,
    figure: str,
    envs: Sequence[str] | None = None,
    out: str | os.PathLike | None = None,
    settings: Sequence[str] | None = None,
    algorithms: Sequence[str] | None = None,
) -> tuple[pathlib.Path, str]:
    """
    Write a figure's summary table as markdown (``root/tables/<figure>.md`` by default).

    :param settings: the settings to show instead of the figure's
    :param algorithms: the algorithms to show instead of the figure's
    :return: the file and its text
    """
    spec = figure_spec(figure, settings, algorithms)
    panels = [panel for _, group in figure_panels(root, figure, envs, spec) for panel in group]
    text = f"# {spec['title']}\n\n" + summary_table(panels, spec["algorithms"])
    path = (pathlib.Path(root) / "tables" / f"{figure}.md") if out is None else pathlib.Path(out)
    write_text(path, text)
    return path, text


__all__ = [
    "FIGURES",
    "Curve",
    "PanelResults",
    "ValueCurve",
    "figure_panels",
    "load_panel",
    "plot_figure",
    "plot_panels",
    "read_evaluations",
    "read_values",
    "summary_table",
    "value_scale",
    "write_table",
]
