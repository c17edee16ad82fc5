from sb3_bcq.baselines.bc.bc import BC
from sb3_bcq.baselines.bc.policies import BCPolicy, MlpPolicy

__all__ = ["BC", "BCPolicy", "MlpPolicy"]
