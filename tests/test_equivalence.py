"""Every algorithm gives the numbers it gave at commit e78584a, before the redesign (issue 28, item 2).

``tests/data/equivalence_e78584a.npz`` was written by ``python -m tests.equivalence_cases`` run with e78584a's
package: for each case of :mod:`tests.equivalence_cases`, every ``train/`` value the logger dumped at each of 200
gradient steps and every floating-point tensor of the trained policy. A rerun must reproduce them: the redesign
moved code, not arithmetic. ``tests/data/*_e78584a.zip`` are models saved by that commit; they must load and act as
they did then.

The recorded values are reproduced bit for bit on the AMD EPYC (AVX2) machines that ran this suite until
2026-12-22. Another CPU runs other BLAS kernels (an Intel Xeon with AVX-512 takes oneDNN's AVX-512 paths), which
round differently: there, after 200 steps, most values differ in their last bits, the largest difference being
0.047 of the tolerance below (measured on 2026-12-22: StackedBCQ's value network). So values are compared to
``RTOL``/``ATOL``, twenty times what another CPU gave; a changed loss, target or update (a wrong sign, tau for
1 - tau, a missing step, a swapped argument) moves them by orders of magnitude more. Discrete actions are compared
exactly.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from tests.equivalence_cases import CASES, run_case

DATA = pathlib.Path(__file__).parent / "data"
RECORDED = DATA / "equivalence_e78584a.npz"
RTOL, ATOL = 1e-4, 1e-6


def recorded(case: str) -> dict[str, np.ndarray]:
    with np.load(RECORDED) as arrays:
        return {key.split("|", 1)[1]: arrays[key] for key in arrays.files if key.startswith(f"{case}|")}


@pytest.mark.parametrize("case", sorted(CASES))
def test_numbers_are_those_of_e78584a(case: str) -> None:
    expected = recorded(case)
    assert expected, f"no recorded values for {case}"
    got = run_case(case)
    assert sorted(got) == sorted(expected), "the logged keys or the policy's tensors differ"
    for key, value in expected.items():
        np.testing.assert_allclose(got[key], value, rtol=RTOL, atol=ATOL, err_msg=f"{case}: {key}")


@pytest.mark.parametrize(
    ("name", "cls"),
    [("bcq", "BCQ"), ("bcq_clipped_double_q", "BCQ"), ("discrete_bcq", "DiscreteBCQ"), ("bc", "BC")],
)
def test_models_saved_by_e78584a_load_and_act_the_same(name: str, cls: str) -> None:
    import sb3_bcq

    model = getattr(sb3_bcq, cls).load(DATA / f"{name}_e78584a.zip", device="cpu")
    with np.load(DATA / "models_e78584a.npz") as saved:
        obs, actions = saved[f"{name}/obs"], saved[f"{name}/actions"]
    acted = model.predict(obs, deterministic=True)[0]
    assert acted.dtype == actions.dtype
    if np.issubdtype(actions.dtype, np.integer):
        np.testing.assert_array_equal(acted, actions)
    else:
        np.testing.assert_allclose(acted, actions, rtol=RTOL, atol=ATOL)
