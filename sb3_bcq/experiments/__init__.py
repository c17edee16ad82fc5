"""The paper's experiments: Appendix C's protocol, grids of runs, and Figures 2-5.

- :mod:`sb3_bcq.experiments.protocol`: evaluations, value estimates and true values as SB3 callbacks (the estimates
  themselves are the library's, :mod:`sb3_bcq.evaluation.q_estimates` and :mod:`sb3_bcq.evaluation.true_values`), and
  :mod:`sb3_bcq.experiments.records` the files they write;
- :mod:`sb3_bcq.experiments.planning`: grid files and stage planning (datasets, then runs);
- :mod:`sb3_bcq.experiments.grid`: running the planned tasks resumably on local workers or Ray, and their status
  (:mod:`sb3_bcq.experiments.folders`: the task folders; :mod:`sb3_bcq.experiments.task`: one task's process);
- :mod:`sb3_bcq.experiments.figures`: the figures, from the results :mod:`sb3_bcq.experiments.figure_data` reads;
  :mod:`sb3_bcq.experiments.tables`: the summary tables;
- :mod:`sb3_bcq.experiments.scales`: the ``tiny``, ``small``, ``medium`` and ``paper`` sizes.

The command line is ``python -m sb3_bcq.experiments --help`` (one command per figure).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ProtocolCallback": "sb3_bcq.experiments.protocol",
    "BehavioralProtocolCallback": "sb3_bcq.experiments.protocol",
    "ConcurrentProtocolCallback": "sb3_bcq.experiments.protocol",
    "TrueValueEstimator": "sb3_bcq.evaluation.true_values",
    "q_estimate": "sb3_bcq.evaluation.q_estimates",
    "rollout_returns": "sb3_bcq.evaluation.true_values",
    "value_estimate": "sb3_bcq.evaluation.q_estimates",
    "GridSpec": "sb3_bcq.experiments.planning",
    "plan": "sb3_bcq.experiments.planning",
    "run_grid": "sb3_bcq.experiments.grid",
    "grid_status": "sb3_bcq.experiments.grid",
    "plot_figure": "sb3_bcq.experiments.figures",
    "write_table": "sb3_bcq.experiments.tables",
    "SCALES": "sb3_bcq.experiments.scales",
    "Scale": "sb3_bcq.experiments.scales",
    "get_scale": "sb3_bcq.experiments.scales",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sb3_bcq.experiments' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
