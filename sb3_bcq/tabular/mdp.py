"""Finite MDPs and batches of transitions, as used by Sections 2 and 4.1 of the paper.

A :class:`FiniteMDP` holds a transition tensor ``P[s, a, s']``, a reward table ``R[s, a]`` (the paper's rewards depend
on the state and the action only, Section 2), a discount factor and a mask of terminal states. A :class:`Batch` holds
the tuples ``(s, a, r, s')`` of Section 4.1 as parallel integer/float arrays.

Terminal states (Section 4.1 allows successors "unless ``s'`` is a terminal state") are modelled as absorbing states
with zero reward. Their value is therefore 0 under every policy, which the exact solvers below get from the linear
system itself, and which the batch operators of :mod:`sb3_bcq.tabular.batch_constrained` use without needing any data
about them.

Policies are deterministic, ``pi: S -> A`` (Section 2), stored as an integer array of shape ``(n_states,)``.
"""

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

#: Tolerance used when checking that probabilities are valid.
_PROBABILITY_ATOL = 1e-10

#: The default of the optional mask fields (``FiniteMDP.terminal``, ``Batch.dones``), "omitted": ``__post_init__``
#: replaces it (or ``None``) by an all-``False`` mask of the right length. An array, so that the fields keep their
#: array type; recognised by identity, so that an empty mask given on purpose is still checked.
_OMITTED: np.ndarray = np.zeros(0, dtype=bool)


@dataclass(frozen=True)
class FiniteMDP:
    """A finite, discounted MDP ``(S, A, p, r, gamma)`` (Section 2).

    :param transitions: ``P[s, a, s'] = p(s' | s, a)``, shape ``(n_states, n_actions, n_states)``; each ``P[s, a]`` sums
        to one.
    :param rewards: ``R[s, a] = r(s, a)``, shape ``(n_states, n_actions)``.
    :param gamma: discount factor in ``[0, 1)``.
    :param terminal: boolean mask of terminal states, shape ``(n_states,)``; all ``False`` when omitted. A terminal
        state must be absorbing (``P[t, a, t] = 1``) with zero reward, so that its value is 0 under every policy.
    """

    transitions: np.ndarray
    rewards: np.ndarray
    gamma: float
    terminal: np.ndarray = field(default_factory=lambda: _OMITTED)

    def __post_init__(self) -> None:
        transitions = np.asarray(self.transitions, dtype=float)
        rewards = np.asarray(self.rewards, dtype=float)
        if transitions.ndim != 3 or transitions.shape[0] != transitions.shape[2]:
            raise ValueError(f"transitions must have shape (S, A, S), got {transitions.shape}")
        n_states, n_actions, _ = transitions.shape
        if rewards.shape != (n_states, n_actions):
            raise ValueError(f"rewards must have shape {(n_states, n_actions)}, got {rewards.shape}")
        if not 0.0 <= self.gamma < 1.0:
            # gamma = 1 would make (I - gamma P_pi) singular for recurrent policies.
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if np.any(transitions < 0) or not np.allclose(transitions.sum(axis=2), 1.0, atol=_PROBABILITY_ATOL):
            raise ValueError("each transitions[s, a] must be a probability distribution over next states")
        omitted = self.terminal is None or self.terminal is _OMITTED
        terminal = np.zeros(n_states, dtype=bool) if omitted else np.asarray(self.terminal, dtype=bool)
        if terminal.shape != (n_states,):
            raise ValueError(f"terminal must have shape ({n_states},), got {terminal.shape}")
        for t in np.flatnonzero(terminal):
            if not np.allclose(transitions[t, :, t], 1.0) or np.any(rewards[t] != 0.0):
                raise ValueError(f"terminal state {t} must be absorbing with zero reward")
        # Frozen dataclass: normalise the arrays in place of the user's inputs.
        object.__setattr__(self, "transitions", transitions)
        object.__setattr__(self, "rewards", rewards)
        object.__setattr__(self, "gamma", float(self.gamma))
        object.__setattr__(self, "terminal", terminal)

    @property
    def n_states(self) -> int:
        """:return: the number of states ``|S|``."""
        return self.transitions.shape[0]

    @property
    def n_actions(self) -> int:
        """:return: the number of actions ``|A|``."""
        return self.transitions.shape[1]

    @property
    def is_deterministic(self) -> bool:
        """:return: whether every ``p(. | s, a)`` puts all its mass on one next state (needed by Corollary 2)."""
        return bool(np.all(np.isclose(self.transitions.max(axis=2), 1.0)))


def check_policy(policy: np.ndarray, n_states: int, n_actions: int) -> np.ndarray:
    """Validate a deterministic policy ``pi: S -> A``.

    :param policy: one action index per state.
    :param n_states: number of states.
    :param n_actions: number of actions.
    :return: the policy as an integer array of shape ``(n_states,)``.
    """
    policy = np.asarray(policy)
    if policy.shape != (n_states,) or not np.issubdtype(policy.dtype, np.integer):
        raise ValueError(f"a policy must be an integer array of shape ({n_states},), got {policy.dtype} {policy.shape}")
    if np.any(policy < 0) or np.any(policy >= n_actions):
        raise ValueError(f"policy actions must lie in [0, {n_actions})")
    return policy.astype(np.int64)


def policy_evaluation(mdp: FiniteMDP, policy: np.ndarray) -> np.ndarray:
    """Exact ``Q^pi``: the unique fixed point of the Bellman operator ``T^pi`` of Eq. 1.

    Solves ``(I - gamma P_pi) V = R_pi`` with ``P_pi[s, s'] = P[s, pi(s), s']`` and returns
    ``Q^pi = R + gamma P V``. Terminal states get value 0 from the system itself, being absorbing with zero reward.

    :param mdp: the MDP.
    :param policy: deterministic policy, shape ``(n_states,)``.
    :return: ``Q^pi``, shape ``(n_states, n_actions)``.
    """
    policy = check_policy(policy, mdp.n_states, mdp.n_actions)
    states = np.arange(mdp.n_states)
    p_pi = mdp.transitions[states, policy]  # (S, S)
    r_pi = mdp.rewards[states, policy]  # (S,)
    values = np.linalg.solve(np.eye(mdp.n_states) - mdp.gamma * p_pi, r_pi)
    return mdp.rewards + mdp.gamma * mdp.transitions @ values


def value_iteration(mdp: FiniteMDP, tol: float = 1e-12, max_iterations: int = 1_000_000) -> np.ndarray:
    """``Q*`` by iterating the Bellman optimality operator ``T Q = R + gamma P max_a' Q(., a')`` (Section 2).

    Stops when successive iterates differ by less than ``tol`` in sup-norm, so the error to ``Q*`` is at most
    ``gamma tol / (1 - gamma)``.

    :param mdp: the MDP.
    :param tol: sup-norm threshold between successive iterates.
    :param max_iterations: safeguard against a tolerance that cannot be met in floating point.
    :return: ``Q*``, shape ``(n_states, n_actions)``.
    """
    q = np.zeros((mdp.n_states, mdp.n_actions))
    for _ in range(max_iterations):
        q_next = mdp.rewards + mdp.gamma * mdp.transitions @ q.max(axis=1)
        if np.max(np.abs(q_next - q)) < tol:
            return q_next
        q = q_next
    raise RuntimeError(f"value iteration did not reach tol={tol} in {max_iterations} iterations")


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """``pi(s) = argmax_a Q(s, a)`` over every action (Section 2); ties go to the lowest action index.

    :param q: action values, shape ``(n_states, n_actions)``.
    :return: deterministic policy, shape ``(n_states,)``.
    """
    return np.argmax(q, axis=1).astype(np.int64)


def random_mdp(
    n_states: int,
    n_actions: int,
    gamma: float,
    seed: int | np.random.Generator,
    n_successors: int | None = None,
    n_terminal: int = 0,
    reward_range: tuple[float, float] = (-1.0, 1.0),
) -> FiniteMDP:
    """A random finite MDP, for checking the results of Section 4.1 numerically.

    Each non-terminal ``(s, a)`` moves to ``n_successors`` distinct next states drawn uniformly, with Dirichlet(1)
    probabilities (probability 1 when ``n_successors == 1``, which gives a deterministic MDP); its reward is uniform in
    ``reward_range``. The last ``n_terminal`` states are terminal (absorbing, zero reward).

    :param n_states: number of states.
    :param n_actions: number of actions.
    :param gamma: discount factor in ``[0, 1)``.
    :param seed: seed or ``numpy.random.Generator``; the same seed gives the same MDP.
    :param n_successors: support size of each ``p(. | s, a)``; all states when ``None``.
    :param n_terminal: number of terminal states.
    :param reward_range: ``(low, high)`` of the uniform rewards.
    :return: the MDP.
    """
    rng = np.random.default_rng(seed)
    n_successors = n_states if n_successors is None else n_successors
    if not 1 <= n_successors <= n_states:
        raise ValueError(f"n_successors must be in [1, {n_states}], got {n_successors}")
    if not 0 <= n_terminal < n_states:
        raise ValueError(f"n_terminal must be in [0, {n_states}), got {n_terminal}")
    transitions = np.zeros((n_states, n_actions, n_states))
    rewards = rng.uniform(*reward_range, size=(n_states, n_actions))
    for s in range(n_states):
        for a in range(n_actions):
            support = rng.choice(n_states, size=n_successors, replace=False)
            transitions[s, a, support] = rng.dirichlet(np.ones(n_successors))
    terminal = np.zeros(n_states, dtype=bool)
    terminal[n_states - n_terminal :] = True
    transitions[terminal] = 0.0
    transitions[terminal, :, terminal] = 1.0
    rewards[terminal] = 0.0
    return FiniteMDP(transitions, rewards, gamma, terminal)


@dataclass(frozen=True)
class Batch:
    """A batch ``B`` of transition tuples ``(s, a, r, s')`` (Sections 2 and 4.1), as parallel arrays.

    Following Section 2's shorthand, ``(s, a) in B`` when some tuple starts with ``(s, a)``, and ``s in B`` when some
    tuple *starts* in ``s``. Section 2 says "a transition tuple containing ``s``", which could also count next states;
    we do not, because the batch-constraint of Section 4.1 (``(s, pi(s)) in B`` for every ``s in B``) could never be
    met at a state seen only as a next state, and Section 4.1's closure assumption makes such states batch states
    anyway (terminal ones excepted).

    :param states: ``s`` of each tuple, shape ``(N,)``.
    :param actions: ``a`` of each tuple, shape ``(N,)``.
    :param rewards: ``r`` of each tuple, shape ``(N,)``.
    :param next_states: ``s'`` of each tuple, shape ``(N,)``.
    :param n_states: number of states of the underlying MDP.
    :param n_actions: number of actions of the underlying MDP.
    :param dones: whether ``s'`` is terminal, shape ``(N,)``; all ``False`` when omitted.
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    n_states: int
    n_actions: int
    dones: np.ndarray = field(default_factory=lambda: _OMITTED)

    def __post_init__(self) -> None:
        states = np.asarray(self.states, dtype=np.int64)
        actions = np.asarray(self.actions, dtype=np.int64)
        rewards = np.asarray(self.rewards, dtype=float)
        next_states = np.asarray(self.next_states, dtype=np.int64)
        omitted = self.dones is None or self.dones is _OMITTED
        dones = np.zeros(len(states), dtype=bool) if omitted else np.asarray(self.dones, dtype=bool)
        shapes = {arr.shape for arr in (states, actions, rewards, next_states, dones)}
        if len(shapes) != 1 or states.ndim != 1:
            raise ValueError(f"batch arrays must be 1-D of one length, got shapes {shapes}")
        for name, arr, upper in (
            ("states", states, self.n_states),
            ("actions", actions, self.n_actions),
            ("next_states", next_states, self.n_states),
        ):
            if np.any(arr < 0) or np.any(arr >= upper):
                raise ValueError(f"batch {name} must lie in [0, {upper})")
        for name, arr in (("states", states), ("actions", actions), ("rewards", rewards)):
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "next_states", next_states)
        object.__setattr__(self, "dones", dones)

    def __len__(self) -> int:
        """:return: the number of tuples ``N``."""
        return len(self.states)

    @classmethod
    def from_tuples(
        cls, tuples: Iterable[tuple[int, int, float, int]], n_states: int, n_actions: int, terminal: Iterable[int] = ()
    ) -> "Batch":
        """Build a batch from ``(s, a, r, s')`` tuples.

        :param tuples: the transitions.
        :param n_states: number of states.
        :param n_actions: number of actions.
        :param terminal: states that are terminal; a tuple whose ``s'`` is one of them gets ``done = True``.
        :return: the batch.
        """
        rows = list(tuples)
        terminal_set = set(terminal)
        columns = [np.array([row[i] for row in rows]) for i in range(4)] if rows else [np.zeros(0)] * 4
        states, actions, rewards, next_states = columns
        dones = np.array([row[3] in terminal_set for row in rows], dtype=bool)
        return cls(states, actions, rewards, next_states, n_states=n_states, n_actions=n_actions, dones=dones)

    @classmethod
    def from_pairs(cls, mdp: FiniteMDP, pairs: Iterable[tuple[int, int]]) -> "Batch":
        """A batch that lists, for each given ``(s, a)``, one tuple per next state of positive probability.

        Such a batch records which pairs were seen and every outcome they can have, which is what Section 4.1's
        assumption ("if ``(s, a) in B`` then ``s' in B`` if ``p(s'|s, a) > 0``") is about. The batch operators use the
        MDP's own expectation at seen pairs, so the number of copies of each outcome does not matter to them.

        :param mdp: the MDP the pairs come from.
        :param pairs: seen ``(s, a)`` pairs; duplicates are kept once.
        :return: the batch.
        """
        tuples = []
        for s, a in dict.fromkeys((int(s), int(a)) for s, a in pairs):
            for s_next in np.flatnonzero(mdp.transitions[s, a] > 0):
                tuples.append((s, a, mdp.rewards[s, a], int(s_next)))
        return cls.from_tuples(tuples, mdp.n_states, mdp.n_actions, terminal=np.flatnonzero(mdp.terminal))

    def pair_mask(self) -> np.ndarray:
        """:return: boolean ``(n_states, n_actions)`` mask of ``(s, a) in B``."""
        mask = np.zeros((self.n_states, self.n_actions), dtype=bool)
        mask[self.states, self.actions] = True
        return mask

    def state_mask(self) -> np.ndarray:
        """:return: boolean ``(n_states,)`` mask of ``s in B`` (``s`` starts some tuple, see the class docstring)."""
        mask = np.zeros(self.n_states, dtype=bool)
        mask[self.states] = True
        return mask

    def is_closed(self, mdp: FiniteMDP) -> bool:
        """Section 4.1's assumption: if ``(s, a) in B`` and ``p(s'|s, a) > 0`` then ``s' in B`` unless it is terminal.

        :param mdp: the MDP the batch comes from.
        :return: whether the batch satisfies the assumption.
        """
        reachable = (mdp.transitions[self.pair_mask()] > 0).any(axis=0)  # (S,): successors of seen pairs
        return bool(np.all(self.state_mask() | mdp.terminal | ~reachable))

    def empirical_mdp(self, gamma: float) -> FiniteMDP:
        """The MDP "with transitions defined by the batch" of Lemma 1's proof: counts of ``s'`` and mean rewards.

        Unseen pairs get a placeholder self-loop with zero reward: nothing in :mod:`sb3_bcq.tabular.batch_constrained`
        reads them, as Eq. 7 returns ``inf`` there, but :class:`FiniteMDP` needs a distribution in every row. Next
        states of tuples with ``done = True`` become terminal.

        :param gamma: discount factor of the returned MDP.
        :return: the empirical MDP.
        """
        counts = np.zeros((self.n_states, self.n_actions, self.n_states))
        np.add.at(counts, (self.states, self.actions, self.next_states), 1.0)
        reward_sums = np.zeros((self.n_states, self.n_actions))
        np.add.at(reward_sums, (self.states, self.actions), self.rewards)
        visits = counts.sum(axis=2)
        seen = visits > 0
        terminal = np.zeros(self.n_states, dtype=bool)
        terminal[self.next_states[self.dones]] = True
        if np.any(terminal & self.state_mask()):
            raise ValueError("a state marked terminal by `dones` also starts a transition in the batch")
        transitions = np.zeros_like(counts)
        transitions[seen] = counts[seen] / visits[seen][:, None]
        unseen_s, unseen_a = np.nonzero(~seen)
        transitions[unseen_s, unseen_a, unseen_s] = 1.0
        rewards = np.where(seen, reward_sums / np.maximum(visits, 1.0), 0.0)
        return FiniteMDP(transitions, rewards, gamma, terminal)


def random_batch(
    mdp: FiniteMDP,
    seed: int | np.random.Generator,
    pair_probability: float = 0.3,
    required_pairs: Iterable[tuple[int, int]] = (),
) -> Batch:
    """A random batch that satisfies Section 4.1's closure assumption (:meth:`Batch.is_closed`).

    Each non-terminal ``(s, a)`` is seen with probability ``pair_probability`` (plus ``required_pairs``); then, until
    the batch is closed, each non-terminal successor of a seen pair that is not yet a batch state gets one uniformly
    random seen action. Tuples are listed as in :meth:`Batch.from_pairs`.

    :param mdp: the MDP.
    :param seed: seed or ``numpy.random.Generator``.
    :param pair_probability: probability that each pair is seen before closing the batch.
    :param required_pairs: ``(s, a)`` pairs that must be seen (e.g. the optimal actions of Corollary 1).
    :return: a closed batch.
    """
    rng = np.random.default_rng(seed)
    seen = (rng.random((mdp.n_states, mdp.n_actions)) < pair_probability) & ~mdp.terminal[:, None]
    for s, a in required_pairs:
        seen[s, a] = True
    if not seen.any():
        seen[rng.choice(np.flatnonzero(~mdp.terminal)), rng.integers(mdp.n_actions)] = True
    while True:
        successors = (mdp.transitions[seen] > 0).any(axis=0)
        missing = np.flatnonzero(successors & ~seen.any(axis=1) & ~mdp.terminal)
        if len(missing) == 0:
            break
        seen[missing, rng.integers(mdp.n_actions, size=len(missing))] = True
    return Batch.from_pairs(mdp, zip(*np.nonzero(seen), strict=True))


def trajectory_batch(mdp: FiniteMDP, policy: np.ndarray, start: int) -> Batch:
    """The batch ``B = T`` of one trajectory of a deterministic MDP under a deterministic policy (Corollary 2).

    The trajectory ``s_0, pi(s_0), r_0, s_1, ...`` is followed until it reaches a terminal state or revisits a state;
    from there on it would only repeat tuples already listed, so the finite batch holds every tuple of the infinite
    trajectory and satisfies the closure assumption.

    :param mdp: a deterministic MDP.
    :param policy: deterministic policy, shape ``(n_states,)``.
    :param start: the first state ``s_0``.
    :return: the trajectory's tuples as a batch.
    """
    if not mdp.is_deterministic:
        raise ValueError("trajectory_batch needs a deterministic MDP (Corollary 2)")
    policy = check_policy(policy, mdp.n_states, mdp.n_actions)
    tuples: list[tuple[int, int, float, int]] = []
    visited: set[int] = set()
    s = int(start)
    while s not in visited and not mdp.terminal[s]:
        visited.add(s)
        a = int(policy[s])
        s_next = int(np.argmax(mdp.transitions[s, a]))
        tuples.append((s, a, mdp.rewards[s, a], s_next))
        s = s_next
    return Batch.from_tuples(tuples, mdp.n_states, mdp.n_actions, terminal=np.flatnonzero(mdp.terminal))
