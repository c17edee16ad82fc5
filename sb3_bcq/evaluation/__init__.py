"""Evaluating a policy from data: Fitted Q Evaluation of any saved policy (``python -m sb3_bcq.evaluate``), a
model's own Q estimates, and true values by Monte Carlo rollouts from restored simulator states."""

from sb3_bcq.evaluation.fqe import FQE, FQEEstimate, episode_starts, value_bounds
from sb3_bcq.evaluation.models import algorithm_by_name, algorithm_of, load_model, model_algorithms
from sb3_bcq.evaluation.policies import EvaluatedPolicy, FQEPolicy, MlpPolicy
from sb3_bcq.evaluation.q_estimates import q_estimate, q_function, value_estimate
from sb3_bcq.evaluation.true_values import TrueValue, TrueValueEstimator, rollout_returns

__all__ = [
    "FQE",
    "EvaluatedPolicy",
    "FQEEstimate",
    "FQEPolicy",
    "MlpPolicy",
    "TrueValue",
    "TrueValueEstimator",
    "algorithm_by_name",
    "algorithm_of",
    "episode_starts",
    "load_model",
    "model_algorithms",
    "q_estimate",
    "q_function",
    "rollout_returns",
    "value_bounds",
    "value_estimate",
]
