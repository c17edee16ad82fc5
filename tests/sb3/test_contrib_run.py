"""
Port of sb3-contrib's tests/test_run.py (Stable-Baselines-Team/stable-baselines3-contrib at
0ca7fdd8d1150bd3a48b86016a85db036efc3b6d), the one off-policy test that SB3's ports do not already cover:
test_tqc, whose learn() shows the progress bar. Only the models' construction differs (tests/sb3/offline.py).
"""

from __future__ import annotations

import pytest

from tests.sb3.offline import N_STEPS, OFFLINE_MODELS, make_model, select_env_id


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_tqc(model_class, extra):
    """sb3-contrib's test_tqc (its ent_coef values are TQC's, with no counterpart here): learn() with a progress bar."""
    model = make_model(
        model_class,
        extra,
        "MlpPolicy",
        select_env_id(model_class),
        policy_kwargs={"net_arch": [64, 64]},
        verbose=1,
    )
    model.learn(total_timesteps=N_STEPS, progress_bar=True)
