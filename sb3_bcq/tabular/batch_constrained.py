"""Batch-constrained reinforcement learning for finite MDPs (Section 4.1 and Appendix A of the paper).

How "``inf``" is modelled. Eq. 7 returns ``inf`` at every pair not in the batch. We store it as IEEE ``+inf`` in float
arrays, so a value that depends on an unseen pair is ``+inf`` exactly, never a large finite number or a divergent
sequence. Three conventions make the arithmetic well defined:

* a next state of zero probability contributes nothing, even when its value is ``inf`` (``0 * inf = 0``), because
  ``E_{s'}`` in Eq. 7 only ranges over next states that can occur;
* a terminal next state contributes 0 without reading ``Q``: Section 4.1 exempts terminal states from the closure
  assumption, so their value must be known without data, and an absorbing zero-reward state is worth 0;
* with ``gamma = 0`` the future is not looked at, so an infinite next value does not make the target infinite.

Whose expectation. Eq. 7 takes ``E_{s'}`` under the MDP's dynamics at seen pairs; the batch only decides which pairs are
seen. Every function here therefore takes a :class:`~sb3_bcq.tabular.mdp.FiniteMDP` for the dynamics and a
:class:`~sb3_bcq.tabular.mdp.Batch` for the constraint. Passing the true MDP checks the theorems as stated; passing
``batch.empirical_mdp(gamma)`` (Lemma 1's "MDP with transitions defined by the batch") gives the algorithm that only
sees data, and the two agree on a deterministic MDP.
"""

import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from sb3_bcq.tabular.mdp import Batch, FiniteMDP, check_policy


def is_batch_constrained(policy: np.ndarray, batch: Batch) -> bool:
    """Membership in ``Pi_B`` (Section 4.1): ``(s, pi(s)) in B`` for every ``s in B``; other states are unconstrained.

    :param policy: deterministic policy, shape ``(n_states,)``.
    :param batch: the batch.
    :return: whether ``pi in Pi_B``.
    """
    policy = check_policy(policy, batch.n_states, batch.n_actions)
    in_batch = batch.state_mask()
    return bool(np.all(batch.pair_mask()[np.flatnonzero(in_batch), policy[in_batch]]))


def initial_batch_constrained_policy(batch: Batch, default_action: int = 0) -> np.ndarray:
    """A member of ``Pi_B`` to start Theorem 2's iteration from: the lowest-index seen action at each batch state.

    :param batch: the batch.
    :param default_action: action at states not in the batch (``Pi_B`` does not constrain them).
    :return: deterministic policy, shape ``(n_states,)``.
    """
    mask = batch.pair_mask()
    return np.where(mask.any(axis=1), np.argmax(mask, axis=1), default_action).astype(np.int64)


def batch_constrained_policies(batch: Batch, default_action: int = 0) -> Iterator[np.ndarray]:
    """Every deterministic policy of ``Pi_B`` (Section 4.1), up to its actions outside the batch.

    Under the closure assumption, actions at states outside the batch never affect a value at a batch state, so they
    are all set to ``default_action``. There are ``prod_{s in B} |{a : (s, a) in B}|`` such policies: use this for
    brute-force checks on small batches only.

    :param batch: the batch.
    :param default_action: action at states not in the batch.
    :return: iterator over policies of shape ``(n_states,)``.
    """
    mask = batch.pair_mask()
    batch_states = np.flatnonzero(mask.any(axis=1))
    for choice in itertools.product(*(np.flatnonzero(mask[s]) for s in batch_states)):
        policy = np.full(batch.n_states, default_action, dtype=np.int64)
        policy[batch_states] = choice
        yield policy


def _discounted_expectation(mdp: FiniteMDP, next_values: np.ndarray) -> np.ndarray:
    """``gamma E_{s' ~ p(.|s, a)}[V(s')]`` for every pair, with the ``inf`` conventions of the module docstring.

    :param mdp: the dynamics.
    :param next_values: ``V(s')`` per state, finite or ``+inf``, shape ``(n_states,)``.
    :return: shape ``(n_states, n_actions)``.
    """
    infinite = np.isposinf(next_values)
    finite_part = mdp.gamma * (mdp.transitions @ np.where(infinite, 0.0, next_values))
    if mdp.gamma == 0.0:
        return finite_part
    reaches_infinite = (mdp.transitions[:, :, infinite] > 0).any(axis=2)
    return np.where(reaches_infinite, np.inf, finite_part)


def batch_bellman_operator(q: np.ndarray, policy: np.ndarray, mdp: FiniteMDP, batch: Batch) -> np.ndarray:
    """The batch Bellman operator ``T_B^pi`` of Eq. 7.

    ``T_B^pi Q(s, a) = E_{s'}[r + gamma Q(s', pi(s'))]`` if ``(s, a) in B``, and ``+inf`` otherwise; terminal next
    states contribute 0 (see the module docstring).

    :param q: current estimate ``Q_k``, shape ``(n_states, n_actions)``; entries may be ``+inf``.
    :param policy: deterministic policy ``pi``, shape ``(n_states,)``.
    :param mdp: dynamics used for ``E_{s'}`` and ``r``.
    :param batch: the batch ``B``.
    :return: ``Q_{k+1} = T_B^pi Q_k``, shape ``(n_states, n_actions)``.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (mdp.n_states, mdp.n_actions) or np.any(np.isnan(q) | np.isneginf(q)):
        raise ValueError("q must have shape (n_states, n_actions) with real or +inf entries")
    policy = check_policy(policy, mdp.n_states, mdp.n_actions)
    next_values = np.where(mdp.terminal, 0.0, q[np.arange(mdp.n_states), policy])
    target = mdp.rewards + _discounted_expectation(mdp, next_values)
    return np.where(batch.pair_mask(), target, np.inf)


def batch_policy_evaluation(mdp: FiniteMDP, batch: Batch, policy: np.ndarray) -> np.ndarray:
    """The fixed point ``Q_B^pi`` of the batch Bellman operator of Eq. 7 (Lemma 1, Theorem 1), computed exactly.

    Iterating Eq. 7 from any real ``Q_0`` makes ``Q_k(s, pi(s))`` infinite, for good, at every non-terminal ``s`` with
    ``(s, pi(s))`` unseen after one step, and then at every state whose ``pi``-successors can reach such a state with
    positive probability. The remaining ("finite") states only reach finite or terminal states, so on them Eq. 7 is an
    ordinary ``gamma``-contraction whose fixed point solves a linear system: that is Lemma 1's sub-MDP. We find the
    infinite states by reachability and solve the system on the finite ones, which is the limit of the iteration.

    For ``pi in Pi_B`` and a batch that satisfies Section 4.1's closure assumption, no batch state is infinite and the
    result equals ``Q^pi`` on every ``(s, a) in B`` (Lemma 1). For ``pi not in Pi_B``, ``Q_B^pi(s, pi(s)) = inf`` at
    some ``s in B`` (Theorem 1, "only if").

    :param mdp: dynamics used for ``E_{s'}`` and ``r``.
    :param batch: the batch ``B``.
    :param policy: deterministic policy ``pi``, shape ``(n_states,)``.
    :return: ``Q_B^pi``, shape ``(n_states, n_actions)``; ``+inf`` at unseen pairs and at pairs that can reach one.
    """
    policy = check_policy(policy, mdp.n_states, mdp.n_actions)
    states = np.arange(mdp.n_states)
    seen = batch.pair_mask()
    non_terminal = ~mdp.terminal
    p_pi = mdp.transitions[states, policy]  # (S, S)
    infinite = non_terminal & ~seen[states, policy]
    # With gamma = 0 the future is ignored, so infinity cannot travel backwards.
    while mdp.gamma > 0.0:
        grown = infinite | (non_terminal & (p_pi[:, infinite] > 0).any(axis=1))
        if np.array_equal(grown, infinite):
            break
        infinite = grown
    finite = np.flatnonzero(non_terminal & ~infinite)
    values = np.zeros(mdp.n_states)  # terminal states keep 0
    values[infinite] = np.inf
    system = np.eye(len(finite)) - mdp.gamma * p_pi[np.ix_(finite, finite)]
    values[finite] = np.linalg.solve(system, mdp.rewards[finite, policy[finite]])
    return np.where(seen, mdp.rewards + _discounted_expectation(mdp, values), np.inf)


def batch_constrained_improvement(q: np.ndarray, batch: Batch, policy: np.ndarray, atol: float = 1e-10) -> np.ndarray:
    """Batch-constrained policy improvement (Lemma 2): ``pi'(s) = argmax_{a s.t. (s, a) in B} Q(s, a)`` for ``s in B``.

    Ties keep the current action when it is within ``atol`` (relative to the value's magnitude) of the best, and go to
    the lowest index otherwise; without this, round-off between equally good actions could make Theorem 2's iteration
    alternate forever. States outside the batch keep their action, as ``Pi_B`` leaves them free.

    :param q: values of the current policy on batch pairs (``Q^pi`` or ``Q_B^pi``), shape ``(n_states, n_actions)``.
    :param batch: the batch ``B``.
    :param policy: the current policy ``pi``, shape ``(n_states,)``.
    :param atol: tolerance for treating the current action as a maximiser.
    :return: the improved policy ``pi'``, shape ``(n_states,)``.
    """
    policy = check_policy(policy, batch.n_states, batch.n_actions)
    seen = batch.pair_mask()
    if not np.all(np.isfinite(q[seen])):
        raise ValueError("Lemma 2 needs finite values on batch pairs, i.e. the value of a batch-constrained policy")
    states = np.arange(batch.n_states)
    constrained = np.where(seen, q, -np.inf)
    best = np.argmax(constrained, axis=1)
    best_value = constrained[states, best]
    keep = constrained[states, policy] >= best_value - atol * (1.0 + np.abs(best_value))
    return np.where(seen.any(axis=1) & ~keep, best, policy).astype(np.int64)


@dataclass(frozen=True)
class PolicyIterationResult:
    """Outcome of :func:`batch_constrained_policy_iteration`.

    :param policy: the final policy ``pi_B^*``.
    :param q: its value ``Q_B^{pi_B^*}`` (equal to ``Q^{pi_B^*}`` on batch pairs, by Lemma 1).
    :param policies: ``pi_0, pi_1, ...``, the last one being ``policy``.
    :param q_values: ``Q_B^{pi_0}, Q_B^{pi_1}, ...``, one per entry of ``policies``.
    :param converged: whether the policy stopped changing within the iteration budget.
    """

    policy: np.ndarray
    q: np.ndarray
    policies: list[np.ndarray]
    q_values: list[np.ndarray]
    converged: bool

    @property
    def n_iterations(self) -> int:
        """:return: the number of improvement steps that changed the policy."""
        return len(self.policies) - 1


def batch_constrained_policy_iteration(
    mdp: FiniteMDP, batch: Batch, initial_policy: np.ndarray | None = None, max_iterations: int = 1000
) -> PolicyIterationResult:
    """Batch-constrained policy iteration (Theorem 2): alternate policy evaluation and Lemma 2's improvement.

    Evaluation is the fixed point of Eq. 7 (:func:`batch_policy_evaluation`) rather than plain ``Q^pi``: the two agree
    on batch pairs for every iterate, which stays in ``Pi_B`` (Theorem 1), and Eq. 7 reads the dynamics at batch pairs
    only, so the whole iteration can run on ``batch.empirical_mdp(gamma)``. It stops when the improvement leaves the
    policy unchanged; since ``Pi_B`` is finite and each change strictly improves some state, that happens after at most
    ``|Pi_B|`` steps, at the best batch-constrained policy (Theorem 2; Corollaries 1 and 2 for special batches).

    :param mdp: dynamics used for ``E_{s'}`` and ``r``.
    :param batch: the batch ``B``; it should satisfy Section 4.1's closure assumption (:meth:`Batch.is_closed`).
    :param initial_policy: ``pi_0 in Pi_B``; :func:`initial_batch_constrained_policy` when ``None``.
    :param max_iterations: safeguard on the number of improvement steps.
    :return: the final policy, its value and the whole sequence of iterates.
    """
    if initial_policy is None:
        policy = initial_batch_constrained_policy(batch)
    else:
        policy = check_policy(initial_policy, mdp.n_states, mdp.n_actions)
        if not is_batch_constrained(policy, batch):
            raise ValueError("Theorem 2 starts from a batch-constrained policy")
    policies = [policy]
    q_values = [batch_policy_evaluation(mdp, batch, policy)]
    for _ in range(max_iterations):
        improved = batch_constrained_improvement(q_values[-1], batch, policies[-1])
        if np.array_equal(improved, policies[-1]):
            return PolicyIterationResult(policies[-1], q_values[-1], policies, q_values, converged=True)
        policies.append(improved)
        q_values.append(batch_policy_evaluation(mdp, batch, improved))
    return PolicyIterationResult(policies[-1], q_values[-1], policies, q_values, converged=False)
