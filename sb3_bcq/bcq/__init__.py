from sb3_bcq.bcq.bcq import BCQ
from sb3_bcq.bcq.policies import BCQPolicy, MlpPolicy
from sb3_bcq.bcq.stacked import StackedBCQ

__all__ = ["BCQ", "BCQPolicy", "MlpPolicy", "StackedBCQ"]
