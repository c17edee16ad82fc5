"""The summary tables of a figure's panels: final returns with their IQM intervals, and values against true values."""

from __future__ import annotations

import os
import pathlib
import warnings
from collections.abc import Sequence

import numpy as np

from sb3_bcq.common.files import write_text
from sb3_bcq.experiments.figure_data import (
    BEHAVIORAL,
    LABELS,
    Curve,
    PanelResults,
    cut_behavioral,
    figure_panels,
    figure_spec,
    last_iteration,
)
from sb3_bcq.experiments.planning import SETTING_TITLES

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
    clipped = [cut_behavioral(p, last_iteration(p, algorithms)) for p in panels]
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


__all__ = ["IQM_NOTE", "summary_table", "write_table"]
