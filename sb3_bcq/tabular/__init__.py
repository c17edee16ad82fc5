"""Finite MDPs, KBRL and batch-constrained policy iteration: Sections 3.1 and 4.1 of the BCQ paper, in numpy only.

* :mod:`~sb3_bcq.tabular.mdp`: finite MDPs, exact policy evaluation, value iteration, batches of ``(s, a, r, s')``.
* :mod:`~sb3_bcq.tabular.kbrl`: kernel-based RL as Eq. 4-5 state it.
* :mod:`~sb3_bcq.tabular.batch_constrained`: the batch Bellman operator (Eq. 7), Lemmas 1-2 and Theorem 2.
* :mod:`~sb3_bcq.tabular.toy`: Figure 1's MDP and batch; ``python -m sb3_bcq.tabular`` prints the comparison.
"""

from sb3_bcq.tabular.batch_constrained import (
    PolicyIterationResult,
    batch_bellman_operator,
    batch_constrained_improvement,
    batch_constrained_policies,
    batch_constrained_policy_iteration,
    batch_policy_evaluation,
    initial_batch_constrained_policy,
    is_batch_constrained,
)
from sb3_bcq.tabular.kbrl import KBRLResult, gaussian_density, kbrl, kbrl_weights
from sb3_bcq.tabular.mdp import (
    Batch,
    FiniteMDP,
    check_policy,
    greedy_policy,
    policy_evaluation,
    random_batch,
    random_mdp,
    trajectory_batch,
    value_iteration,
)
from sb3_bcq.tabular.toy import (
    ToyComparison,
    batch_constrained_closed_form,
    compare_on_toy,
    degenerate_values_closed_form,
    kbrl_closed_form,
    optimal_closed_form,
    toy_batch,
    toy_mdp,
)

__all__ = [
    "Batch",
    "FiniteMDP",
    "KBRLResult",
    "PolicyIterationResult",
    "ToyComparison",
    "batch_bellman_operator",
    "batch_constrained_closed_form",
    "batch_constrained_improvement",
    "batch_constrained_policies",
    "batch_constrained_policy_iteration",
    "batch_policy_evaluation",
    "check_policy",
    "compare_on_toy",
    "degenerate_values_closed_form",
    "gaussian_density",
    "greedy_policy",
    "initial_batch_constrained_policy",
    "is_batch_constrained",
    "kbrl",
    "kbrl_closed_form",
    "kbrl_weights",
    "optimal_closed_form",
    "policy_evaluation",
    "random_batch",
    "random_mdp",
    "toy_batch",
    "toy_mdp",
    "trajectory_batch",
    "value_iteration",
]
