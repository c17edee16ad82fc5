"""
Port of SB3's tests/test_tensorboard.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), its
SAC and TD3 cases, parametrized over BCQ (both variants) and DiscreteBCQ. Only the models' construction differs
(tests/sb3/offline.py); SB3's assertions are kept as they are. The run folders are named after the class, as SB3
names them (``BCQ_1``, ``DiscreteBCQ_1``).
"""

from __future__ import annotations

import os

import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import HParam

from tests.sb3.offline import N_STEPS, OFFLINE_MODELS, make_model, select_env_id


class HParamCallback(BaseCallback):
    """
    Saves the hyperparameters and metrics at the start of the training, and logs them to TensorBoard.
    """

    def _on_training_start(self) -> None:
        hparam_dict: dict[str, str | float] = {
            "algorithm": self.model.__class__.__name__,
            "gamma": self.model.gamma,  # type: ignore[attr-defined]
        }
        if isinstance(self.model.learning_rate, float):  # Can also be Schedule, in that case, we don't report
            hparam_dict["learning rate"] = self.model.learning_rate
        # define the metrics that will appear in the `HPARAMS` Tensorboard tab by referencing their tag
        # Tensorbaord will find & display metrics from the `SCALARS` tab
        metric_dict: dict[str, float] = {
            "rollout/ep_len_mean": 0,
        }
        self.logger.record(
            "hparams",
            HParam(hparam_dict, metric_dict),
            exclude=("stdout", "log", "json", "csv"),
        )

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_tensorboard(tmp_path, model_class, extra):
    """SB3's test_tensorboard: one run folder per learn() unless reset_num_timesteps=False; custom names count up."""
    # Skip if no tensorboard installed
    pytest.importorskip("tensorboard")

    logname = model_class.__name__
    env_id = select_env_id(model_class)
    model = make_model(model_class, extra, "MlpPolicy", env_id, verbose=1, tensorboard_log=tmp_path)
    model.learn(N_STEPS, callback=HParamCallback())
    model.learn(N_STEPS, reset_num_timesteps=False)

    assert os.path.isdir(tmp_path / str(logname + "_1"))
    assert not os.path.isdir(tmp_path / str(logname + "_2"))

    logname = "tb_multiple_runs_" + model_class.__name__
    model.learn(N_STEPS, tb_log_name=logname)
    model.learn(N_STEPS, tb_log_name=logname)

    assert os.path.isdir(tmp_path / str(logname + "_1"))
    # Check that the log dir name increments correctly
    assert os.path.isdir(tmp_path / str(logname + "_2"))
