from sb3_bcq.bcq.bcq import BCQ
from sb3_bcq.bcq.policies import BCQPolicy, MlpPolicy

__all__ = ["BCQ", "BCQPolicy", "MlpPolicy"]
