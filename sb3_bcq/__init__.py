"""sb3_bcq: Batch-Constrained deep Q-learning (BCQ) and its offline baselines for Stable-Baselines3.

The algorithms are imported on first use, so that torch-free parts (``sb3_bcq.tabular``) start quickly.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_bcq.version import __version__

_EXPORTS = {
    "BCQ": "sb3_bcq.bcq",
    "StackedBCQ": "sb3_bcq.bcq",
    "DiscreteBCQ": "sb3_bcq.discrete_bcq",
    "DiscreteBC": "sb3_bcq.baselines",
    "OfflineDQN": "sb3_bcq.baselines",
    "BC": "sb3_bcq.baselines",
    "VAEBC": "sb3_bcq.baselines",
    "DiscretizedDQN": "sb3_bcq.baselines",
    "OfflineDDPG": "sb3_bcq.baselines",
    "OfflineTD3": "sb3_bcq.baselines",
    "OfflineSAC": "sb3_bcq.baselines",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sb3_bcq' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
