"""Figure 1's toy MDP and batch (Section 3.1 of the paper), and the comparison of KBRL with batch-constrained learning.

The MDP has two states ``s0, s1`` and two actions ``a0, a1``, is deterministic, and pays 1 for ``a1`` at ``s0`` and 0
otherwise. The text fixes ``(s0, a1) -> s1`` and ``(s1, a0) -> s0`` through the batch; the figure itself is not in the
text, so the two unseen transitions are a choice: ``(s0, a0) -> s0`` and ``(s1, a1) -> s1``, i.e. action ``a_i`` always
leads to ``s_i``. It is the reading under which the batch is "the optimal behavior" (``s0 -a1-> s1 -a0-> s0`` earns
``1 / (1 - gamma^2)``) and always taking ``a1`` is "degenerate" (``s0 -a1-> s1`` then ``s1 -a1-> s1`` forever earns
1 from ``s0`` and 0 from ``s1``). There are no terminal states.
"""

from dataclasses import dataclass

import numpy as np

from sb3_bcq.tabular.batch_constrained import batch_constrained_policy_iteration
from sb3_bcq.tabular.kbrl import kbrl
from sb3_bcq.tabular.mdp import Batch, FiniteMDP, greedy_policy, policy_evaluation, value_iteration

S0, S1 = 0, 1
A0, A1 = 0, 1
STATE_NAMES = ("s0", "s1")
ACTION_NAMES = ("a0", "a1")

#: Discount factor used when none is given (the CLI's default).
DEFAULT_GAMMA = 0.99


def toy_mdp(gamma: float = DEFAULT_GAMMA) -> FiniteMDP:
    """Figure 1's MDP: ``(s, a_i) -> s_i`` deterministically, reward 1 for ``(s0, a1)`` and 0 otherwise.

    :param gamma: discount factor in ``[0, 1)``.
    :return: the MDP.
    """
    transitions = np.zeros((2, 2, 2))
    for s in (S0, S1):
        for a in (A0, A1):
            transitions[s, a, a] = 1.0
    rewards = np.zeros((2, 2))
    rewards[S0, A1] = 1.0
    return FiniteMDP(transitions, rewards, gamma)


def toy_batch() -> Batch:
    """Section 3.1's batch ``{(s0, a1, r = 1, s1), (s1, a0, r = 0, s0)}``: one cycle of the optimal behaviour.

    :return: the batch.
    """
    return Batch.from_tuples([(S0, A1, 1.0, S1), (S1, A0, 0.0, S0)], n_states=2, n_actions=2)


def kbrl_closed_form(gamma: float) -> np.ndarray:
    """KBRL's limit as Section 3.1 states it: ``Q(., a1) = 1 / (1 - gamma^2)`` and ``Q(., a0) = gamma / (1 - gamma^2)``.

    Solving Eq. 6, ``Q(s0, a1) = 1 + gamma Q(s1, a0)`` and ``Q(s1, a0) = gamma Q(s0, a1)``, then extrapolating each
    action's value to both states.

    :param gamma: discount factor in ``[0, 1)``.
    :return: ``Q[s, a]``, shape ``(2, 2)``.
    """
    return np.tile([gamma, 1.0], (2, 1)) / (1.0 - gamma**2)


def batch_constrained_closed_form(gamma: float) -> np.ndarray:
    """``Q_B^pi`` on Figure 1's batch for its only batch-constrained policy (``a1`` at ``s0``, ``a0`` at ``s1``).

    Seen pairs have their true values ``Q(s0, a1) = 1 / (1 - gamma^2)`` and ``Q(s1, a0) = gamma / (1 - gamma^2)``
    (Lemma 1); the unseen ``(s0, a0)`` and ``(s1, a1)`` are ``inf`` (Eq. 7).

    :param gamma: discount factor in ``[0, 1)``.
    :return: ``Q_B[s, a]``, shape ``(2, 2)``.
    """
    return np.array([[np.inf, 1.0], [gamma, np.inf]]) / (1.0 - gamma**2)


def optimal_closed_form(gamma: float) -> np.ndarray:
    """``Q*`` of Figure 1's MDP under the transitions of :func:`toy_mdp`.

    ``V*(s0) = 1 / (1 - gamma^2)`` and ``V*(s1) = gamma / (1 - gamma^2)``; the unseen actions stay put and earn 0, so
    ``Q*(s0, a0) = gamma V*(s0)`` and ``Q*(s1, a1) = gamma V*(s1)``.

    :param gamma: discount factor in ``[0, 1)``.
    :return: ``Q*[s, a]``, shape ``(2, 2)``.
    """
    return np.array([[gamma, 1.0], [gamma, gamma**2]]) / (1.0 - gamma**2)


def degenerate_values_closed_form() -> np.ndarray:
    """True ``V^pi(s)`` of KBRL's policy "``a1`` everywhere": 1 from ``s0`` (one reward, then stuck in ``s1``), else 0.

    The reward comes at time 0 and never again, so the values do not depend on ``gamma``.

    :return: ``V[s]``, shape ``(2,)``.
    """
    return np.array([1.0, 0.0])


@dataclass(frozen=True)
class ToyComparison:
    """KBRL against batch-constrained policy iteration on Figure 1's batch, with the true values of what each picks.

    :param gamma: discount factor.
    :param kbrl_q: KBRL's ``Q(s, a)`` at every state and action (Eq. 4-6).
    :param kbrl_policy: KBRL's ``argmax_a Q(s, a)``.
    :param kbrl_true_values: ``V^pi(s)`` of KBRL's policy in the true MDP.
    :param bc_q: ``Q_B^pi`` of batch-constrained policy iteration's final policy (Eq. 7, Theorem 2).
    :param bc_policy: that policy.
    :param bc_true_values: ``V^pi(s)`` of that policy in the true MDP.
    :param optimal_q: ``Q*`` by value iteration on the true MDP.
    :param optimal_policy: ``argmax_a Q*(s, a)``.
    """

    gamma: float
    kbrl_q: np.ndarray
    kbrl_policy: np.ndarray
    kbrl_true_values: np.ndarray
    bc_q: np.ndarray
    bc_policy: np.ndarray
    bc_true_values: np.ndarray
    optimal_q: np.ndarray
    optimal_policy: np.ndarray


def compare_on_toy(gamma: float = DEFAULT_GAMMA) -> ToyComparison:
    """Run KBRL (Section 3.1) and batch-constrained policy iteration (Section 4.1) on Figure 1's batch.

    Both learners see the batch only: KBRL by construction, and policy iteration through the batch's empirical MDP
    (Lemma 1's MDP "with transitions defined by the batch"). The true MDP is used only to score their policies.

    :param gamma: discount factor in ``[0, 1)``.
    :return: values and policies of both learners and of the optimum.
    """
    mdp, batch = toy_mdp(gamma), toy_batch()
    states = np.arange(mdp.n_states)
    kbrl_result = kbrl(batch, gamma)
    bc_result = batch_constrained_policy_iteration(batch.empirical_mdp(gamma), batch)
    optimal_q = value_iteration(mdp)
    return ToyComparison(
        gamma=gamma,
        kbrl_q=kbrl_result.q,
        kbrl_policy=kbrl_result.policy,
        kbrl_true_values=policy_evaluation(mdp, kbrl_result.policy)[states, kbrl_result.policy],
        bc_q=bc_result.q,
        bc_policy=bc_result.policy,
        bc_true_values=policy_evaluation(mdp, bc_result.policy)[states, bc_result.policy],
        optimal_q=optimal_q,
        optimal_policy=greedy_policy(optimal_q),
    )
