"""sb3_bcq: Batch-Constrained deep Q-learning (BCQ) and its offline baselines for Stable-Baselines3."""

from sb3_bcq.bcq import BCQ
from sb3_bcq.version import __version__

__all__ = ["BCQ", "__version__"]
