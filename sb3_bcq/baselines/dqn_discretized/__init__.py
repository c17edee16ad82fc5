from sb3_bcq.baselines.dqn_discretized.dqn_discretized import DiscretizedDQN
from sb3_bcq.baselines.dqn_discretized.policies import DiscretizedDQNPolicy, MlpPolicy, QNetwork

__all__ = ["DiscretizedDQN", "DiscretizedDQNPolicy", "MlpPolicy", "QNetwork"]
