"""Off-policy evaluation: Fitted Q Evaluation of any saved policy from a dataset (``python -m sb3_bcq.evaluate``)."""

from sb3_bcq.evaluation.fqe import FQE, FQEEstimate, episode_starts, value_bounds
from sb3_bcq.evaluation.models import algorithm_by_name, algorithm_of, load_model, model_algorithms
from sb3_bcq.evaluation.policies import EvaluatedPolicy, FQEPolicy, MlpPolicy

__all__ = [
    "FQE",
    "EvaluatedPolicy",
    "FQEEstimate",
    "FQEPolicy",
    "MlpPolicy",
    "algorithm_by_name",
    "algorithm_of",
    "episode_starts",
    "load_model",
    "model_algorithms",
    "value_bounds",
]
