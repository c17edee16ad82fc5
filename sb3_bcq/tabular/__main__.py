"""``python -m sb3_bcq.tabular``: Figure 1's toy MDP, KBRL against batch-constrained learning, next to the closed forms.

Each learner gets two rows per state: what this package computes, and the closed form (the values Section 3.1 states
for KBRL; Lemma 1 with Eq. 7 for the batch-constrained values; ``Q*`` of the toy MDP).
"""

import argparse
from collections.abc import Sequence

import numpy as np

from sb3_bcq.tabular.batch_constrained import batch_constrained_improvement, initial_batch_constrained_policy
from sb3_bcq.tabular.mdp import greedy_policy
from sb3_bcq.tabular.toy import (
    ACTION_NAMES,
    DEFAULT_GAMMA,
    STATE_NAMES,
    batch_constrained_closed_form,
    compare_on_toy,
    degenerate_values_closed_form,
    kbrl_closed_form,
    optimal_closed_form,
    toy_batch,
    toy_mdp,
)


def _gamma(text: str) -> float:
    """Parse ``--gamma``, which must lie in ``[0, 1)`` for the closed forms ``1 / (1 - gamma^2)`` to be finite.

    :param text: the command-line value.
    :return: the discount factor.
    """
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"gamma must be in [0, 1), got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """:return: the command-line parser."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_bcq.tabular",
        description=(
            "Figure 1's two-state toy MDP (Section 3.1 of the BCQ paper): KBRL (Eq. 4-6), trained on the optimal "
            "batch {(s0, a1, 1, s1), (s1, a0, 0, s0)}, extrapolates Q(., a1) and Q(., a0) to every state and picks a1 "
            "everywhere; batch-constrained policy iteration (Eq. 7, Theorem 2) on the same batch recovers the optimal "
            "policy. Prints both learners' Q-values and chosen actions per state next to the closed forms."
        ),
    )
    parser.add_argument(
        "--gamma",
        type=_gamma,
        default=DEFAULT_GAMMA,
        help=f"discount factor in [0, 1) (default: {DEFAULT_GAMMA})",
    )
    return parser


def _format_table(header: Sequence[str], rows: Sequence[Sequence[str]], right_aligned: set[int]) -> list[str]:
    """Lay out a plain-text table with one space-padded column per field.

    :param header: column titles.
    :param rows: cells, one sequence per row.
    :param right_aligned: indices of the columns to right-align (the numbers).
    :return: the lines of the table, rule under the header included.
    """
    widths = [max(len(line[i]) for line in [header, *rows]) for i in range(len(header))]

    def render(cells: Sequence[str]) -> str:
        return "  ".join(
            cell.rjust(width) if i in right_aligned else cell.ljust(width)
            for i, (cell, width) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    return [render(header), render(["-" * width for width in widths]), *(render(row) for row in rows)]


def render_report(gamma: float) -> str:
    """The report printed by the command.

    :param gamma: discount factor in ``[0, 1)``.
    :return: the whole text, newline-terminated.
    """
    result = compare_on_toy(gamma)
    mdp, batch = toy_mdp(gamma), toy_batch()
    kbrl_paper = kbrl_closed_form(gamma)
    bc_paper = batch_constrained_closed_form(gamma)
    optimal_paper = optimal_closed_form(gamma)
    optimal_values = optimal_paper.max(axis=1)
    # Lemma 2's batch-constrained argmax picks the closed-form row's action, as it does for the learner.
    bc_paper_policy = batch_constrained_improvement(bc_paper, batch, initial_batch_constrained_policy(batch))
    blocks = [
        ("KBRL", "computed (Eq. 4-6)", result.kbrl_q, result.kbrl_policy, result.kbrl_true_values),
        ("", "paper (Sec. 3.1)", kbrl_paper, greedy_policy(kbrl_paper), degenerate_values_closed_form()),
        ("batch-constrained", "computed (Eq. 7, Thm. 2)", result.bc_q, result.bc_policy, result.bc_true_values),
        ("", "closed form (Lemma 1)", bc_paper, bc_paper_policy, optimal_values),
        ("optimal", "value iteration", result.optimal_q, result.optimal_policy, result.optimal_q.max(axis=1)),
        ("", "closed form", optimal_paper, greedy_policy(optimal_paper), optimal_values),
    ]
    rows = []
    for learner, source, q, policy, true_values in blocks:
        for s, state in enumerate(STATE_NAMES):
            rows.append(
                [
                    learner if s == 0 else "",
                    source if s == 0 else "",
                    state,
                    *(f"{value:.6f}" for value in q[s]),
                    ACTION_NAMES[policy[s]],
                    f"{true_values[s]:.6f}",
                ]
            )
    header = ["learner", "values", "state", *(f"Q(s, {a})" for a in ACTION_NAMES), "action", "true V(s)"]
    transitions = ";  ".join(
        f"({STATE_NAMES[s]}, {ACTION_NAMES[a]}) -> {STATE_NAMES[int(np.argmax(mdp.transitions[s, a]))]}, "
        f"r = {mdp.rewards[s, a]:g}"
        for s in range(mdp.n_states)
        for a in range(mdp.n_actions)
    )
    tuples = ", ".join(
        f"({STATE_NAMES[s]}, {ACTION_NAMES[a]}, r = {r:g}, {STATE_NAMES[s_next]})"
        for s, a, r, s_next in zip(batch.states, batch.actions, batch.rewards, batch.next_states, strict=True)
    )

    def verdict(policy: np.ndarray, true_values: np.ndarray) -> str:
        choices = ", ".join(f"{ACTION_NAMES[policy[s]]} in {state}" for s, state in enumerate(STATE_NAMES))
        # Judged by value, not by action: with gamma = 0 several policies are optimal.
        optimal = np.allclose(true_values, result.optimal_q.max(axis=1), rtol=1e-9, atol=1e-12)
        return f"{choices} ({'optimal' if optimal else 'not optimal'})"

    lines = [
        f"Figure 1's toy MDP (Section 3.1), gamma = {gamma:g}",
        f"MDP:   {transitions}",
        f"batch: {tuples}",
        f"1/(1-gamma^2) = {1.0 / (1.0 - gamma**2):.6f}    gamma/(1-gamma^2) = {gamma / (1.0 - gamma**2):.6f}",
        "",
        *_format_table(header, rows, right_aligned={3, 4, 6}),
        "",
        "inf: Q_B of a pair outside the batch (Eq. 7).  true V(s): value of the row's chosen policy in the true MDP",
        "(on the paper's row, derived: a1 everywhere earns 1 from s0, then nothing in s1).",
        f"KBRL chooses {verdict(result.kbrl_policy, result.kbrl_true_values)}.",
        f"Batch-constrained policy iteration chooses {verdict(result.bc_policy, result.bc_true_values)}.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sb3_bcq.tabular``.

    :param argv: arguments without the program name; ``sys.argv[1:]`` when ``None``.
    :return: exit status.
    """
    args = build_parser().parse_args(argv)
    print(render_report(args.gamma), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
