"""Numerical checks of Sections 3.1 and 4.1 of the paper on the tabular module (Figure 1, Eq. 4-7, Lemmas 1-2,
Theorems 1-2, Corollaries 1-2)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sb3_bcq.tabular import (
    Batch,
    FiniteMDP,
    batch_bellman_operator,
    batch_constrained_closed_form,
    batch_constrained_improvement,
    batch_constrained_policies,
    batch_constrained_policy_iteration,
    batch_policy_evaluation,
    compare_on_toy,
    degenerate_values_closed_form,
    greedy_policy,
    initial_batch_constrained_policy,
    is_batch_constrained,
    kbrl,
    kbrl_closed_form,
    kbrl_weights,
    optimal_closed_form,
    policy_evaluation,
    random_batch,
    random_mdp,
    toy_batch,
    toy_mdp,
    trajectory_batch,
    value_iteration,
)
from sb3_bcq.tabular.__main__ import build_parser, main

REPO_ROOT = Path(__file__).resolve().parents[1]
GAMMAS = [0.0, 0.5, 0.9, 0.99]
SEEDS = [0, 1, 2, 3, 4]
#: Small enough to enumerate Pi_B by brute force (at most 3^6 = 729 policies), sparse enough for partial batches.
SMALL = {"n_states": 6, "n_actions": 3, "gamma": 0.9, "n_successors": 2}


def state_values(q: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """``Q(s, pi(s))`` for every state."""
    return q[np.arange(len(policy)), policy]


def random_batch_constrained_policy(batch: Batch, rng: np.random.Generator) -> np.ndarray:
    """A uniformly random member of Pi_B, with random (unconstrained) actions outside the batch."""
    seen = batch.pair_mask()
    policy = rng.integers(batch.n_actions, size=batch.n_states)
    for s in np.flatnonzero(seen.any(axis=1)):
        policy[s] = rng.choice(np.flatnonzero(seen[s]))
    return policy


def pairs_reaching(mdp: FiniteMDP, policy: np.ndarray, targets: set[int]) -> np.ndarray:
    """Mask of pairs (s, a) from which, taking a and then following pi, some state of ``targets`` has positive
    probability of being reached (terminal states end the walk). Independent of the module's own reachability."""
    reaching_states = set(targets)
    changed = True
    while changed:
        changed = False
        for s in range(mdp.n_states):
            if s in reaching_states or mdp.terminal[s]:
                continue
            if any(mdp.transitions[s, policy[s], t] > 0 for t in reaching_states):
                reaching_states.add(s)
                changed = True
    mask = np.zeros((mdp.n_states, mdp.n_actions), dtype=bool)
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            mask[s, a] = any(mdp.transitions[s, a, t] > 0 for t in reaching_states)
    return mask


# --- Finite MDPs and batches -----------------------------------------------------------------------------------------


def test_finite_mdp_rejects_invalid_inputs() -> None:
    p = np.full((2, 1, 2), 0.5)
    with pytest.raises(ValueError, match="gamma"):
        FiniteMDP(p, np.zeros((2, 1)), 1.0)
    with pytest.raises(ValueError, match="probability"):
        FiniteMDP(p * 2, np.zeros((2, 1)), 0.9)
    with pytest.raises(ValueError, match="terminal state 1"):
        FiniteMDP(p, np.zeros((2, 1)), 0.9, terminal=[False, True])


def test_policy_evaluation_and_value_iteration_solve_the_bellman_equations() -> None:
    mdp = random_mdp(**SMALL, seed=0, n_terminal=1)
    policy = np.random.default_rng(0).integers(mdp.n_actions, size=mdp.n_states)
    q_pi = policy_evaluation(mdp, policy)
    # Eq. 1's fixed point: Q^pi = R + gamma P Q^pi(., pi(.)).
    np.testing.assert_allclose(q_pi, mdp.rewards + mdp.gamma * mdp.transitions @ state_values(q_pi, policy), atol=1e-12)
    np.testing.assert_allclose(q_pi[mdp.terminal], 0.0, atol=1e-12)
    q_star = value_iteration(mdp)
    assert np.all(q_star >= q_pi - 1e-9)
    np.testing.assert_allclose(policy_evaluation(mdp, greedy_policy(q_star)), q_star, atol=1e-9)


def test_random_batch_satisfies_the_closure_assumption() -> None:
    for seed in SEEDS:
        mdp = random_mdp(**SMALL, seed=seed, n_terminal=1)
        batch = random_batch(mdp, seed=seed)
        assert batch.is_closed(mdp)
        assert not batch.state_mask()[mdp.terminal].any()
        # Dropping the tuples of a batch state that some seen pair can reach breaks the assumption.
        reached = (mdp.transitions[batch.pair_mask()] > 0).any(axis=0) & batch.state_mask()
        victim = np.flatnonzero(reached)[0]
        keep = batch.states != victim
        broken = Batch(
            batch.states[keep],
            batch.actions[keep],
            batch.rewards[keep],
            batch.next_states[keep],
            6,
            3,
            batch.dones[keep],
        )
        assert not broken.is_closed(mdp)


def test_empirical_mdp_matches_a_deterministic_mdp_on_batch_pairs() -> None:
    mdp = random_mdp(n_states=7, n_actions=3, gamma=0.9, seed=5, n_successors=1, n_terminal=1)
    batch = random_batch(mdp, seed=5)
    empirical = batch.empirical_mdp(mdp.gamma)
    seen = batch.pair_mask()
    np.testing.assert_array_equal(empirical.transitions[seen], mdp.transitions[seen])
    np.testing.assert_array_equal(empirical.rewards[seen], mdp.rewards[seen])
    reached_terminals = mdp.terminal & (mdp.transitions[seen] > 0).any(axis=0)
    np.testing.assert_array_equal(empirical.terminal, reached_terminals)


# --- Figure 1 and KBRL (Section 3.1, Eq. 4-6) ------------------------------------------------------------------------


def test_toy_mdp_and_batch_are_figure_1() -> None:
    mdp, batch = toy_mdp(0.9), toy_batch()
    assert mdp.is_deterministic and mdp.n_states == 2 and mdp.n_actions == 2
    np.testing.assert_array_equal(mdp.rewards, [[0.0, 1.0], [0.0, 0.0]])
    assert list(zip(batch.states, batch.actions, batch.rewards, batch.next_states, strict=True)) == [
        (0, 1, 1.0, 1),
        (1, 0, 0.0, 0),
    ]
    # The batch is the optimal behaviour and agrees with the MDP.
    for s, a, r, s_next in zip(batch.states, batch.actions, batch.rewards, batch.next_states, strict=True):
        assert mdp.transitions[s, a, s_next] == 1.0 and mdp.rewards[s, a] == r
    assert batch.is_closed(mdp)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_toy_optimal_values(gamma: float) -> None:
    q_star = value_iteration(toy_mdp(gamma))
    np.testing.assert_allclose(q_star, optimal_closed_form(gamma), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(greedy_policy(q_star), [1, 0])


@pytest.mark.parametrize("gamma", GAMMAS)
def test_kbrl_converges_to_the_values_of_section_3_1(gamma: float) -> None:
    q = kbrl(toy_batch(), gamma).q
    # Q(s0, a1) = 1 / (1 - gamma^2), Q(s1, a0) = gamma / (1 - gamma^2) ...
    assert q[0, 1] == pytest.approx(1.0 / (1.0 - gamma**2), rel=1e-10)
    assert q[1, 0] == pytest.approx(gamma / (1.0 - gamma**2), rel=1e-10, abs=1e-12)
    # ... extrapolated to every state: Q(., a1) = 1 / (1 - gamma^2), Q(., a0) = gamma / (1 - gamma^2).
    np.testing.assert_allclose(q, kbrl_closed_form(gamma), rtol=1e-10, atol=1e-12)
    # Eq. 6 holds at the fixed point.
    np.testing.assert_allclose(q[:, 1], 1.0 + gamma * q[1, 0], rtol=1e-10)
    np.testing.assert_allclose(q[:, 0], gamma * q[0, 1], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_kbrl_chooses_the_degenerate_policy(gamma: float) -> None:
    mdp = toy_mdp(gamma)
    policy = kbrl(toy_batch(), gamma).policy
    np.testing.assert_array_equal(policy, [1, 1])  # a1 in every state
    true_values = state_values(policy_evaluation(mdp, policy), policy)
    np.testing.assert_allclose(true_values, degenerate_values_closed_form(), atol=1e-12)
    assert np.all(true_values < optimal_closed_form(gamma).max(axis=1) - 0.1)


def test_kbrl_on_the_toy_does_not_depend_on_the_kernel() -> None:
    batch, gamma = toy_batch(), 0.9
    reference = kbrl(batch, gamma).q
    variants = [
        {"features": np.array([[0.0], [1.0]])},
        {"features": np.random.default_rng(0).normal(size=(2, 3)), "tau": 0.1},
        {"tau": 10.0, "phi": lambda x: np.exp(-x)},
        {"phi": lambda x: 1.0 / (1.0 + x**2)},
    ]
    for kwargs in variants:
        np.testing.assert_allclose(kbrl(batch, gamma, **kwargs).q, reference, rtol=1e-10)


def test_kbrl_weights_follow_eq_5() -> None:
    # Three examples of a0 at states 0, 1, 2 and one of a1 at state 2, on a line.
    batch = Batch.from_tuples([(0, 0, 0.0, 1), (1, 0, 0.0, 2), (2, 0, 0.0, 0), (2, 1, 1.0, 0)], 3, 2)
    weights = kbrl_weights(batch, features=np.arange(3.0)[:, None], tau=2.0)
    kernel = np.exp(-0.5 * (np.array([0.0, 1.0, 2.0]) / 2.0) ** 2)  # phi(|0 - s_i| / tau) for s_i = 0, 1, 2
    np.testing.assert_allclose(weights[0, 0, :3], kernel / kernel.sum())
    np.testing.assert_allclose(weights[0, 1], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(weights.sum(axis=2), 1.0)


def test_kbrl_maximising_over_all_actions_does_not_give_eq_6() -> None:
    # The other reading of Section 3.1's V(s'); it settles at 1 / (1 - gamma), not at the values the paper reports.
    gamma = 0.9
    q = kbrl(toy_batch(), gamma, bootstrap="all").q
    np.testing.assert_allclose(q[:, 1], 1.0 / (1.0 - gamma), rtol=1e-10)
    assert not np.allclose(q, kbrl_closed_form(gamma))


# --- Batch-constrained RL on Figure 1 (Section 4.1) ------------------------------------------------------------------


@pytest.mark.parametrize("gamma", GAMMAS)
def test_batch_constrained_recovers_the_optimal_policy_on_figure_1(gamma: float) -> None:
    mdp, batch = toy_mdp(gamma), toy_batch()
    # Figure 1's batch admits exactly one batch-constrained policy, and a1-everywhere is not it.
    assert [list(p) for p in batch_constrained_policies(batch)] == [[1, 0]]
    assert not is_batch_constrained(np.array([1, 1]), batch)
    optimal_policy = greedy_policy(value_iteration(mdp))
    for dynamics in (mdp, batch.empirical_mdp(gamma)):
        result = batch_constrained_policy_iteration(dynamics, batch)
        assert result.converged
        np.testing.assert_array_equal(result.policy, optimal_policy)
        np.testing.assert_allclose(result.q, batch_constrained_closed_form(gamma), rtol=1e-12, atol=1e-12)
        assert np.isposinf(result.q[0, 0]) and np.isposinf(result.q[1, 1])
    comparison = compare_on_toy(gamma)
    np.testing.assert_allclose(comparison.bc_true_values, optimal_closed_form(gamma).max(axis=1), rtol=1e-12)
    if gamma > 0:
        # With gamma = 0 only the immediate reward counts and a1 everywhere is optimal too.
        assert not np.array_equal(comparison.kbrl_policy, comparison.optimal_policy)


# --- Lemma 1 and Theorem 1 -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_lemma_1_iterating_eq_7_converges_to_q_pi_on_batch_pairs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mdp = random_mdp(**SMALL, seed=seed, n_terminal=1)
    batch = random_batch(mdp, seed=seed)
    policy = random_batch_constrained_policy(batch, rng)
    q = rng.normal(scale=10.0, size=(mdp.n_states, mdp.n_actions))  # arbitrary real Q_0
    for _ in range(400):  # 0.9^400 ~ 5e-19
        q = batch_bellman_operator(q, policy, mdp, batch)
    seen = batch.pair_mask()
    np.testing.assert_allclose(q[seen], policy_evaluation(mdp, policy)[seen], atol=1e-8)
    assert np.all(np.isposinf(q[~seen]))
    np.testing.assert_allclose(q[seen], batch_policy_evaluation(mdp, batch, policy)[seen], atol=1e-8)


@pytest.mark.parametrize("seed", SEEDS)
def test_theorem_1_sufficiency_batch_constrained_policies_are_evaluated_exactly(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    mdp = random_mdp(**SMALL, seed=seed, n_terminal=seed % 2)
    batch = random_batch(mdp, seed=seed)
    seen = batch.pair_mask()
    assert not seen.all()  # a partial batch, otherwise the theorem is trivial
    for _ in range(5):
        policy = random_batch_constrained_policy(batch, rng)
        assert is_batch_constrained(policy, batch)
        q_b = batch_policy_evaluation(mdp, batch, policy)
        np.testing.assert_allclose(q_b[seen], policy_evaluation(mdp, policy)[seen], atol=1e-8, rtol=0)
        assert np.all(np.isposinf(q_b[~seen]))  # Eq. 7 at unseen pairs


@pytest.mark.parametrize("seed", SEEDS)
def test_theorem_1_necessity_other_policies_are_not(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    mdp = random_mdp(**SMALL, seed=seed)
    batch = random_batch(mdp, seed=seed, pair_probability=0.2)
    seen, in_batch = batch.pair_mask(), batch.state_mask()
    # Leave the batch at a batch state that some seen pair leads to, and that has an unseen action.
    reached = (mdp.transitions[seen] > 0).any(axis=0)
    candidates = np.flatnonzero(in_batch & reached & ~seen.all(axis=1))
    assert len(candidates) > 0
    offending = int(rng.choice(candidates))
    policy = random_batch_constrained_policy(batch, rng)
    policy[offending] = rng.choice(np.flatnonzero(~seen[offending]))
    assert not is_batch_constrained(policy, batch)

    q_b = batch_policy_evaluation(mdp, batch, policy)
    q_pi = policy_evaluation(mdp, policy)
    # Appendix A's argument: Q_B^pi(s, pi(s)) = inf at the offending state, where Q^pi is finite ...
    assert np.isposinf(q_b[offending, policy[offending]]) and np.isfinite(q_pi[offending, policy[offending]])
    # ... and the error reaches exactly the batch pairs that can get there under pi.
    wrong = pairs_reaching(mdp, policy, {offending}) & seen
    assert wrong.any()
    assert np.all(np.isposinf(q_b[wrong]))
    np.testing.assert_allclose(q_b[seen & ~wrong], q_pi[seen & ~wrong], atol=1e-8)
    # Iterating Eq. 7 agrees with the exact fixed point, infinities included.
    q = np.zeros_like(q_b)
    for _ in range(400):
        q = batch_bellman_operator(q, policy, mdp, batch)
    np.testing.assert_array_equal(np.isposinf(q), np.isposinf(q_b))
    np.testing.assert_allclose(q[np.isfinite(q)], q_b[np.isfinite(q_b)], atol=1e-8)


def test_theorem_1_fails_on_pairs_at_pi_when_the_offending_state_is_never_reached() -> None:
    # s0 -> s1 under both actions, s1 loops. B = {(s0, a0), (s1, a0)}; pi(s0) = a1 is unseen but nothing leads to s0.
    transitions = np.zeros((2, 2, 2))
    transitions[:, :, 1] = 1.0
    mdp = FiniteMDP(transitions, np.array([[1.0, 2.0], [0.5, 0.0]]), 0.9)
    batch = Batch.from_pairs(mdp, [(0, 0), (1, 0)])
    policy = np.array([1, 0])
    assert batch.is_closed(mdp) and not is_batch_constrained(policy, batch)
    q_b, q_pi = batch_policy_evaluation(mdp, batch, policy), policy_evaluation(mdp, policy)
    seen = batch.pair_mask()
    # On batch pairs the values agree, so Theorem 1's "only if" holds on the pairs (s, pi(s)), s in B, as its proof
    # argues, not on batch pairs alone.
    np.testing.assert_allclose(q_b[seen], q_pi[seen], atol=1e-12)
    assert np.isposinf(q_b[0, policy[0]]) and q_pi[0, policy[0]] == pytest.approx(2.0 + 0.9 * 0.5 / 0.1)


# --- Lemma 2 and Theorem 2 -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_lemma_2_batch_constrained_improvement(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    mdp = random_mdp(**SMALL, seed=seed)
    batch = random_batch(mdp, seed=seed, pair_probability=0.5)
    in_batch = batch.state_mask()
    n_changed = 0
    for _ in range(10):
        policy = random_batch_constrained_policy(batch, rng)
        improved = batch_constrained_improvement(batch_policy_evaluation(mdp, batch, policy), batch, policy)
        assert is_batch_constrained(improved, batch)
        np.testing.assert_array_equal(improved[~in_batch], policy[~in_batch])
        before = state_values(policy_evaluation(mdp, policy), policy)
        after = state_values(policy_evaluation(mdp, improved), improved)
        assert np.all(after[in_batch] >= before[in_batch] - 1e-10)
        n_changed += not np.array_equal(improved, policy)
    assert n_changed > 0


@pytest.mark.parametrize("seed", SEEDS)
def test_theorem_2_policy_iteration_improves_monotonically_to_the_best_batch_constrained_policy(seed: int) -> None:
    mdp = random_mdp(**SMALL, seed=seed, n_terminal=seed % 2)
    batch = random_batch(mdp, seed=seed, pair_probability=0.5)
    in_batch, seen = batch.state_mask(), batch.pair_mask()
    brute_force = {
        tuple(p): state_values(policy_evaluation(mdp, p), p)
        for p in batch_constrained_policies(batch, default_action=0)
    }
    assert len(brute_force) > 1
    # Start from the worst batch-constrained policy so that there is something to improve.
    worst = min(brute_force, key=lambda p: brute_force[p][in_batch].sum())
    result = batch_constrained_policy_iteration(mdp, batch, initial_policy=np.array(worst))
    assert result.converged and result.n_iterations >= 1
    for i, (policy, q) in enumerate(zip(result.policies, result.q_values, strict=True)):
        assert is_batch_constrained(policy, batch)
        np.testing.assert_allclose(q[seen], policy_evaluation(mdp, policy)[seen], atol=1e-8)
        if i > 0:
            previous, current = state_values(result.q_values[i - 1], result.policies[i - 1]), state_values(q, policy)
            assert np.all(current[in_batch] >= previous[in_batch] - 1e-10)  # monotone ...
            assert np.any(current[in_batch] > previous[in_batch] + 1e-12)  # ... and strict until it stops
            assert np.all(q[seen] >= result.q_values[i - 1][seen] - 1e-10)  # Q^{pi_{i+1}} >= Q^{pi_i} (Appendix A)
    best = np.max(np.stack(list(brute_force.values())), axis=0)
    final = state_values(result.q, result.policy)
    np.testing.assert_allclose(final[in_batch], best[in_batch], atol=1e-8)
    # The best batch-constrained policy cannot beat the optimum of the full MDP.
    assert np.all(final[in_batch] <= value_iteration(mdp).max(axis=1)[in_batch] + 1e-8)


def test_theorem_2_can_stop_short_of_the_optimum_when_the_batch_misses_optimal_actions() -> None:
    gaps = []
    for seed in SEEDS:
        mdp = random_mdp(**SMALL, seed=seed)
        batch = random_batch(mdp, seed=seed, pair_probability=0.2)
        result = batch_constrained_policy_iteration(mdp, batch)
        in_batch = batch.state_mask()
        gaps.append(
            np.max(value_iteration(mdp).max(axis=1)[in_batch] - state_values(result.q, result.policy)[in_batch])
        )
    assert max(gaps) > 1e-3


def test_theorem_2_runs_on_the_batch_alone_for_a_deterministic_mdp() -> None:
    mdp = random_mdp(n_states=8, n_actions=3, gamma=0.95, seed=7, n_successors=1, n_terminal=1)
    batch = random_batch(mdp, seed=7, pair_probability=0.5)
    from_truth = batch_constrained_policy_iteration(mdp, batch)
    from_data = batch_constrained_policy_iteration(batch.empirical_mdp(mdp.gamma), batch)
    in_batch, seen = batch.state_mask(), batch.pair_mask()
    np.testing.assert_array_equal(from_data.policy[in_batch], from_truth.policy[in_batch])
    np.testing.assert_allclose(from_data.q[seen], from_truth.q[seen], atol=1e-10)


# --- Corollaries 1 and 2 ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_corollary_1_a_batch_with_every_optimal_action_gives_the_optimal_policy(seed: int) -> None:
    mdp = random_mdp(**SMALL, seed=seed)
    q_star = value_iteration(mdp)
    optimal = greedy_policy(q_star)
    batch = random_batch(mdp, seed=seed, pair_probability=0.4, required_pairs=enumerate(optimal))
    seen = batch.pair_mask()
    # Start as far from pi* as the batch allows.
    start = initial_batch_constrained_policy(batch)
    for s in range(mdp.n_states):
        others = np.flatnonzero(seen[s] & (np.arange(mdp.n_actions) != optimal[s]))
        if len(others):
            start[s] = others[0]
    assert not np.array_equal(start, optimal)
    result = batch_constrained_policy_iteration(mdp, batch, initial_policy=start)
    np.testing.assert_array_equal(result.policy, optimal)
    np.testing.assert_allclose(result.q[seen], q_star[seen], atol=1e-8)


@pytest.mark.parametrize("seed", SEEDS)
def test_corollary_2_an_optimal_trajectory_is_imitated(seed: int) -> None:
    mdp = random_mdp(n_states=10, n_actions=3, gamma=0.9, seed=seed, n_successors=1, n_terminal=seed % 2)
    q_star = value_iteration(mdp)
    optimal = greedy_policy(q_star)
    batch = trajectory_batch(mdp, optimal, start=0)
    trajectory_states = batch.states
    assert batch.is_closed(mdp)
    result = batch_constrained_policy_iteration(batch.empirical_mdp(mdp.gamma), batch)
    np.testing.assert_array_equal(result.policy[trajectory_states], optimal[trajectory_states])
    np.testing.assert_allclose(
        result.q[trajectory_states, optimal[trajectory_states]],
        q_star[trajectory_states, optimal[trajectory_states]],
        atol=1e-8,
    )


def test_corollary_2_holds_on_trajectories_that_miss_states() -> None:
    # Otherwise Corollary 1 would already cover it.
    covered = [
        len(trajectory_batch(mdp, greedy_policy(value_iteration(mdp)), start=0))
        for mdp in (
            random_mdp(n_states=10, n_actions=3, gamma=0.9, seed=seed, n_successors=1, n_terminal=seed % 2)
            for seed in SEEDS
        )
    ]
    assert min(covered) < 10


# --- python -m sb3_bcq.tabular ---------------------------------------------------------------------------------------


def test_cli_prints_the_toy_table_for_gamma_0_9() -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    completed = subprocess.run(
        [sys.executable, "-m", "sb3_bcq.tabular", "--gamma", "0.9"],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        env=env,
        timeout=60,
        check=False,
    )
    assert completed.returncode == 0, completed.stderr
    out = completed.stdout
    assert "gamma = 0.9" in out
    assert "1/(1-gamma^2) = 5.263158" in out and "gamma/(1-gamma^2) = 4.736842" in out
    # KBRL: Q(., a0) = 4.736842, Q(., a1) = 5.263158 in both states, a1 chosen in both, true values 1 and 0.
    kbrl_rows = (
        r"KBRL\s+computed \(Eq\. 4-6\)\s+s0\s+4\.736842\s+5\.263158\s+a1\s+1\.000000\n"
        r"\s+s1\s+4\.736842\s+5\.263158\s+a1\s+0\.000000"
    )
    assert re.search(kbrl_rows, out)
    # Batch-constrained: inf at unseen pairs, a1 at s0 and a0 at s1, optimal true values.
    bc_rows = (
        r"batch-constrained\s+computed \(Eq\. 7, Thm\. 2\)\s+s0\s+inf\s+5\.263158\s+a1\s+5\.263158\n"
        r"\s+s1\s+4\.736842\s+inf\s+a0\s+4\.736842"
    )
    assert re.search(bc_rows, out)
    assert "KBRL chooses a1 in s0, a1 in s1 (not optimal)." in out
    assert "Batch-constrained policy iteration chooses a1 in s0, a0 in s1 (optimal)." in out


def test_cli_defaults_to_gamma_0_99(capsys: pytest.CaptureFixture[str]) -> None:
    assert build_parser().parse_args([]).gamma == 0.99
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "gamma = 0.99" in out and "50.251256" in out and "49.748744" in out


def test_cli_help_and_gamma_validation(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    assert "--gamma" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["--gamma", "1.0"])
    assert exit_info.value.code == 2
    assert "gamma must be in [0, 1)" in capsys.readouterr().err
