"""Kernel-based reinforcement learning (KBRL, Ormoneit & Sen, 2002) as Section 3.1 of the paper states it (Eq. 4-5).

Choices the paper leaves open, made here:

* **State coordinates and norm.** Eq. 5 needs ``||s - s_B||``, but a finite MDP's states have no coordinates. States are
  embedded one-hot by default (every two distinct states are ``sqrt(2)`` apart, so no state is privileged) with the
  Euclidean norm; any ``(n_states, d)`` feature matrix can be passed instead.
* **Density ``phi`` and bandwidth ``tau``.** Not given for the toy example; the default is the Gaussian density
  ``phi(x) = exp(-x^2 / 2)`` with ``tau = 1``. On Figure 1's batch the result cannot depend on them: each action has a
  single example, so every normalised weight of Eq. 5 is 1 ("noting that there is only one example of each action").
  ``phi`` must be positive wherever it is used, or Eq. 5 divides by zero.
* **Which actions ``V`` maximises over.** Eq. 5's text defines ``V(s'_B) = max_{a s.t. (s'_B, a) in B} Q(s'_B, a)``,
  while the next sentence speaks of "evaluating ``Q(s'_B, a)`` for all ... ``a in A``". Only the first gives Eq. 6 and
  the limits ``1 / (1 - gamma^2)`` and ``gamma / (1 - gamma^2)`` the paper reports, so it is the default
  (``bootstrap="batch"``); ``bootstrap="all"`` is the other reading (the maximum over all actions of KBRL's original
  formulation), which on Figure 1 converges to ``1 / (1 - gamma)`` instead. The full table ``Q(s, a)`` for every state
  and action is always computed by Eq. 4: that is the extrapolation the paper points at, and what
  ``argmax_a Q(s, a)`` acts on.
* **Actions with no example.** Eq. 4 is an empty sum there and Eq. 5 has no normaliser; such ``Q(s, a)`` are
  ``-inf``, so KBRL never bootstraps from or picks an action it cannot evaluate.
* **Terminal next states** (tuples with ``done = True``) bootstrap 0.
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sb3_bcq.tabular.mdp import Batch, greedy_policy

#: A non-negative density ``phi: R+ -> R+`` applied elementwise to scaled distances (Eq. 5).
Density = Callable[[np.ndarray], np.ndarray]


def gaussian_density(x: np.ndarray) -> np.ndarray:
    """The default ``phi`` of Eq. 5: ``exp(-x^2 / 2)``, positive everywhere so that every state gets a weight.

    :param x: scaled distances ``||s - s_B|| / tau``.
    :return: ``phi(x)``, same shape as ``x``.
    """
    return np.exp(-0.5 * np.square(x))


def kbrl_weights(
    batch: Batch, features: np.ndarray | None = None, tau: float = 1.0, phi: Density = gaussian_density
) -> np.ndarray:
    """The normalised kernel weights ``kappa_tau^a(s, s_B^a)`` of Eq. 5, for every state, action and batch tuple.

    ``weights[s, a, i] = k_tau(s, s_i) / sum_{j: a_j = a} k_tau(s, s_j)`` if tuple ``i`` has action ``a`` and 0
    otherwise, with ``k_tau(s, s_i) = phi(||x_s - x_{s_i}|| / tau)``. Rows of actions with no example in the batch are
    all zero.

    :param batch: the batch ``B``.
    :param features: state coordinates ``x_s``, shape ``(n_states, d)``; one-hot when ``None``.
    :param tau: bandwidth ``tau > 0``.
    :param phi: density ``phi``.
    :return: weights, shape ``(n_states, n_actions, len(batch))``.
    """
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    features = np.eye(batch.n_states) if features is None else np.asarray(features, dtype=float)
    if features.ndim != 2 or features.shape[0] != batch.n_states:
        raise ValueError(f"features must have shape (n_states, d), got {features.shape}")
    distances = np.linalg.norm(features[:, None, :] - features[None, batch.states, :], axis=2)  # (S, N)
    kernel = phi(distances / tau)
    if np.any(kernel < 0):
        raise ValueError("phi must be non-negative (Eq. 5)")
    same_action = batch.actions[None, :] == np.arange(batch.n_actions)[:, None]  # (A, N)
    unnormalised = kernel[:, None, :] * same_action[None, :, :]  # (S, A, N)
    totals = unnormalised.sum(axis=2, keepdims=True)
    has_example = same_action.any(axis=1)[None, :, None]
    if np.any(has_example & (totals <= 0)):
        raise ValueError("phi vanishes on every example of some action at some state: Eq. 5 is undefined there")
    return np.divide(unnormalised, totals, out=np.zeros_like(unnormalised), where=totals > 0)


@dataclass(frozen=True)
class KBRLResult:
    """Outcome of :func:`kbrl`.

    :param q: ``Q(s, a)`` of Eq. 4 at every state and action, shape ``(n_states, n_actions)``; ``-inf`` for actions
        with no example.
    :param n_iterations: number of sweeps until successive tables differed by less than the tolerance.
    """

    q: np.ndarray
    n_iterations: int

    @property
    def policy(self) -> np.ndarray:
        """:return: KBRL's behaviour ``argmax_a Q(s, a)`` over every action (Section 3.1), lowest index on ties."""
        return greedy_policy(self.q)


def kbrl(
    batch: Batch,
    gamma: float,
    features: np.ndarray | None = None,
    tau: float = 1.0,
    phi: Density = gaussian_density,
    bootstrap: Literal["batch", "all"] = "batch",
    tol: float = 1e-12,
    max_iterations: int = 1_000_000,
) -> KBRLResult:
    """KBRL's iteration (Section 3.1, Eq. 4-5): ``Q(s, a) = sum_i kappa^a(s, s_i) [r_i + gamma V(s'_i)]`` to a fixpoint.

    Each sweep recomputes Eq. 4 for every ``(s, a)`` from the current ``V``, then ``V(s') = max_a Q(s', a)`` over the
    actions chosen by ``bootstrap`` (see the module docstring). The kernel weights of each row sum to one, so a sweep is
    a ``gamma``-contraction and the iteration converges from ``Q = 0``.

    :param batch: the batch ``B``.
    :param gamma: discount factor in ``[0, 1)``.
    :param features: state coordinates for Eq. 5's norm, shape ``(n_states, d)``; one-hot when ``None``.
    :param tau: bandwidth of Eq. 5.
    :param phi: density of Eq. 5.
    :param bootstrap: ``"batch"``: maximise over actions seen at ``s'`` (Eq. 5's text, the default); ``"all"``: over
        every action with an example.
    :param tol: sup-norm threshold between successive tables.
    :param max_iterations: safeguard against a tolerance that cannot be met in floating point.
    :return: the converged table and the number of sweeps.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    if len(batch) == 0:
        raise ValueError("KBRL needs at least one transition")
    weights = kbrl_weights(batch, features, tau, phi)
    evaluable = weights.sum(axis=2) > 0  # (S, A): actions with at least one example
    if bootstrap == "batch":
        allowed = batch.pair_mask()
    elif bootstrap == "all":
        allowed = evaluable
    else:
        raise ValueError(f"bootstrap must be 'batch' or 'all', got {bootstrap!r}")
    needs_value = batch.next_states[~batch.dones]
    if not np.all(allowed[needs_value].any(axis=1)):
        raise ValueError("V(s') of Eq. 5 has no action to maximise over at some non-terminal next state")
    bootstraps = ~batch.dones
    q = np.where(evaluable, 0.0, -np.inf)
    for iteration in range(1, max_iterations + 1):
        values = np.where(allowed, q, -np.inf).max(axis=1)  # (S,)
        # Terminal or not, index values for every tuple; the mask zeroes the terminal ones (whose V may be -inf).
        targets = batch.rewards + gamma * np.where(bootstraps, values[batch.next_states], 0.0)  # (N,)
        q_next = np.where(evaluable, weights @ targets, -np.inf)
        if np.max(np.abs(q_next[evaluable] - q[evaluable])) < tol:
            return KBRLResult(q_next, iteration)
        q = q_next
    raise RuntimeError(f"KBRL did not reach tol={tol} in {max_iterations} iterations")
