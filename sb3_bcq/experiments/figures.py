"""Figures 2-5 drawn as in the paper, from the panels :mod:`sb3_bcq.experiments.figure_data` reads.

Each figure has one column per panel (a setting of one env, or for Figure 5 one env of the random batch) and two
rows: the average return over iterations, and the value estimates. As in the paper:

- returns: each trial thin with the mean in bold (Figures 2 and 4), or the mean with a shaded band of half a
  sample standard deviation over seeds (ddof=1; Figures 3 and 5); the behavioural agent's own curve (fixed and
  concurrent settings) in black; the average return of the episodes in the batch as a straight dashed line;
- values: each trial's value estimate thin, the mean in bold; the true value (Monte Carlo returns, Appendix C)
  dotted in the algorithm's colour; the behavioural DDPG's estimates in black where it has them. The axis is
  logarithmic (symmetric-logarithmic when values are negative) when the values span more than two decades.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_bcq.common.files import atomic_path
from sb3_bcq.experiments.figure_data import (
    BEHAVIORAL,
    LABELS,
    PanelResults,
    cut_behavioral,
    figure_panels,
    figure_spec,
    last_iteration,
)
from sb3_bcq.experiments.planning import SETTING_TITLES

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
            # Half the sample std over seeds (ddof=1, as the tables); one seed has no spread to show.
            half_std = 0.5 * ys.std(axis=0, ddof=1) if len(ys) > 1 else np.zeros_like(mean)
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
        last = last_iteration(panel, algorithms)
        panel = cut_behavioral(panel, last)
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


__all__ = ["COLORS", "agent_color", "plot_figure", "plot_panels", "value_scale"]
