"""The summary tables of a figure's panels: final returns (mean ± sample std over seeds; the IQM with its interval
from 5 seeds, each seed's value under 5), normalised returns (D4RL's reference scores, the dataset's own), and values
against true values."""

from __future__ import annotations

import os
import pathlib
import warnings
from collections.abc import Sequence

import numpy as np

from sb3_bcq.common.evaluation import D4RL_REFERENCE_SCORES, ReferenceScores, d4rl_reference_scores
from sb3_bcq.common.files import write_text
from sb3_bcq.experiments.figure_data import (
    BEHAVIORAL,
    LABELS,
    PanelResults,
    cut_behavioral,
    dataset_scores,
    figure_panels,
    figure_spec,
    last_iteration,
)
from sb3_bcq.experiments.planning import SETTING_TITLES

# The spread over seeds. Standard deviations are the sample's (ddof=1, numpy's default is the population's ddof=0,
# which understates the spread of a few seeds: by a factor sqrt(2/3) for three).
STD_DDOF = 1
# With 5 seeds or more, the IQM and its interval: rliable's 95% stratified bootstrap (percentile), with a fixed seed
# so that the same results give the same table (every cell is resampled from that seed: a cell's text depends on its
# values alone). Each repetition is one call of scipy's trim_mean, so a cell costs 2000 of them (2-4 s on a busy
# 2-core machine); between bootstrap seeds the interval's ends move by a few percent of the std over seeds. Under 5
# seeds the IQM trims at most one run a side (none under 4: it is the mean) and a bootstrap of so few runs is about
# their range, not a 95% interval: the cell lists the seeds' values instead.
INTERVAL_MIN_SEEDS = 5
IQM_REPS = 2000
IQM_SEED = 0
STATS_NOTE = (
    f"mean ± sample standard deviation over seeds (ddof={STD_DDOF}; number of seeds in parentheses); with "
    f"{INTERVAL_MIN_SEEDS} seeds or more, IQM: interquartile mean over seeds [95% stratified bootstrap CI, rliable, "
    f"{IQM_REPS} repetitions]; with fewer, no interval but each seed's value (per seed, in seed order)"
)
IQM_NOTE = STATS_NOTE  # the name of earlier versions
SAME_CELLS = f"cells as in the first table (mean ± sample std, ddof={STD_DDOF}; IQM [CI] or per seed)"
D4RL_NOTE = (
    "Final D4RL-normalised return, 100 x (R - random) / (expert - random) with D4RL's published reference scores "
    "(random / expert: "
    + ", ".join(f"{name} {s.min:.2f} / {s.max:.1f}" for name, s in D4RL_REFERENCE_SCORES.items())
    + "). They are the scores of D4RL's -v2 tasks; these runs are on Gymnasium's -v5 envs (Hopper-v5, HalfCheetah-v5, "
    "Walker2d-v5), close to them but not the same, so the scores are on D4RL's scale, not D4RL results"
)
DATASET_NOTE = (
    "Final return normalised by each dataset's own reference scores, 100 x (R - random) / (behavioural - random), "
    "per seed: the scores its runs' evaluations.npz record (the dataset's provenance reference_scores), else the "
    "average episode return of the same env and seed's random-setting dataset (uniformly random actions) as 0 and "
    "this dataset's average episode return (provenance.json's episodes) as 100"
)


def _mean_std(values: Sequence[float]) -> str:
    """``mean ± std (n)`` with the sample std (ddof=1); one seed has no std: ``mean ± – (1)``."""
    if not values:
        return "–"
    array = np.asarray(values, dtype=np.float64)
    std = f"{array.std(ddof=STD_DDOF):.1f}" if array.size > STD_DDOF else "–"
    return f"{array.mean():.1f} ± {std} ({array.size})"


def _iqm_interval(values: Sequence[float]) -> str:
    """
    The interquartile mean over seeds (rliable's ``aggregate_iqm``, the mean of the middle half: a 25% trimmed
    mean) and its 95% stratified bootstrap interval (``get_interval_estimates``, the seeds as runs of one task),
    e.g. ``IQM 1200.1 [1100.0, 1300.2]``; one seed: ``IQM 1234.5 [–]``. The tables show it from
    :data:`INTERVAL_MIN_SEEDS` seeds on.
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
    """
    A final-return cell, ``–`` without seeds: mean ± std (seeds), then from :data:`INTERVAL_MIN_SEEDS` seeds the
    IQM with its interval (``19.9 ± 34.6 (8); IQM 4.5 [1.7, 31.2]``), under them each seed's value
    (``47.3 ± 49.1 (3); per seed 40.0, 2.0, 100.0``); one seed is its value (``-500.0 ± – (1)``).
    """
    if not values:
        return "–"
    if len(values) >= INTERVAL_MIN_SEEDS:
        return f"{_mean_std(values)}; {_iqm_interval(values)}"
    if len(values) == 1:
        return _mean_std(values)
    return f"{_mean_std(values)}; per seed " + ", ".join(f"{value:.1f}" for value in values)


def _final_returns(panel: PanelResults, agent: str) -> list[tuple[int, float]]:
    """
    (seed, final return) of an agent in a panel, in seed order; for :data:`BEHAVIORAL` outside the concurrent
    setting, the batch's average episode return (in it, the behavioural agent's final evaluation).
    """
    if agent == BEHAVIORAL and panel.setting != "concurrent":
        return sorted(zip(panel.batch_seeds, panel.batch_returns, strict=True))
    return sorted((curve.seed, float(curve.returns[-1])) for curve in panel.returns.get(agent, []))


BEHAVIORAL_ROW = "Behavioral (batch; concurrent: agent)"


def _returns_rows(
    panels: list[PanelResults],
    algorithms: Sequence[str],
    scores: list[dict[int, ReferenceScores]] | None = None,
    keep_empty: bool = True,
) -> list[str]:
    """
    One row per algorithm and the behavioural row, of final returns, or normalised returns (each seed's return with
    that panel's scores of the seed; seeds without are left out) when ``scores`` is given.
    """
    lines = []
    for agent in [*algorithms, BEHAVIORAL]:
        cells = []
        for index, panel in enumerate(panels):
            finals = _final_returns(panel, agent)
            if scores is not None:
                finals = [(seed, scores[index][seed].normalize(r)) for seed, r in finals if seed in scores[index]]
            cells.append(_cell([value for _, value in finals]))
        if keep_empty or any(cell != "–" for cell in cells):
            label = BEHAVIORAL_ROW if agent == BEHAVIORAL else LABELS.get(agent, agent)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def summary_table(panels: list[PanelResults], algorithms: Sequence[str]) -> str:
    """
    Markdown tables: the final return of each algorithm in each panel (mean ± sample std over seeds, seeds in
    parentheses, then the IQM over seeds with its 95% stratified bootstrap interval from 5 seeds, each seed's return
    under 5) beside the behavioural return (the batch's average episode return; in the concurrent setting, the
    behavioural agent's final evaluation); the same normalised with D4RL's reference scores (Hopper, HalfCheetah,
    Walker2d) and with each dataset's own (:func:`~sb3_bcq.experiments.figure_data.dataset_scores`); the final value
    estimate beside the final true value; each seed apart.

    :param panels: the columns
    :param algorithms: the rows
    :return: the markdown
    """
    header = "| | " + " | ".join(f"{p.env_id} {SETTING_TITLES.get(p.setting, p.setting)}" for p in panels) + " |"
    rule = "|---|" + "---|" * len(panels)
    lines = [f"Final average return; {STATS_NOTE}.", "", header, rule, *_returns_rows(panels, algorithms)]
    d4rl = [d4rl_reference_scores(p.env_id) for p in panels]
    if any(d4rl):
        per_seed = [
            {} if scores is None else dict.fromkeys(_seeds(panel, algorithms), scores)
            for panel, scores in zip(panels, d4rl, strict=True)
        ]
        lines += ["", f"{D4RL_NOTE}; {SAME_CELLS}.", "", header, rule]
        lines += _returns_rows(panels, algorithms, per_seed, keep_empty=False)
    own = [dataset_scores(p) for p in panels]
    rows = _returns_rows(panels, algorithms, own, keep_empty=False)
    if rows:
        lines += ["", f"{DATASET_NOTE}; {SAME_CELLS}.", "", header, rule, *rows]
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


def _seeds(panel: PanelResults, algorithms: Sequence[str]) -> set[int]:
    """Every seed with a final return in the panel (the algorithms' and the behavioural row's)."""
    return {seed for agent in [*algorithms, BEHAVIORAL] for seed, _ in _final_returns(panel, agent)}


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


__all__ = ["IQM_NOTE", "STATS_NOTE", "summary_table", "write_table"]
