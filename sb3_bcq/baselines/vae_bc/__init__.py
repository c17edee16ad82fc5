from sb3_bcq.baselines.vae_bc.policies import MlpPolicy, VAEBCPolicy
from sb3_bcq.baselines.vae_bc.vae_bc import VAEBC

__all__ = ["VAEBC", "MlpPolicy", "VAEBCPolicy"]
