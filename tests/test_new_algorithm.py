"""Adding an algorithm is a one-file job (issue 28, item 8): this file defines one, and nothing else is needed.

``MeanReward`` is a toy offline algorithm: a linear actor regressed onto the dataset's actions, weighted by how far
each transition's reward lies above the batch mean (an advantage-weighted regression without a critic). It
supplies only its policy, its loss and its one-step update; the package's shared loop (``OfflineAlgorithm.train``
and ``learn``) samples, checks losses, logs ``train/`` keys, counts gradient steps, saves and loads.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import PyTorchObs, ReplayBufferSamples
from torch import nn

from sb3_bcq.common import save_npz
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.policies import OfflinePolicy
from tests.conftest import fill_random_buffer


class MeanRewardPolicy(OfflinePolicy):
    """A linear actor with a tanh output, in SB3's scaled action range."""

    def __init__(self, observation_space: Any, action_space: Any, lr_schedule: Any, **kwargs: Any) -> None:
        super().__init__(observation_space, action_space, **kwargs)
        self.features_extractor = self.make_features_extractor()
        features, actions = self.features_extractor.features_dim, int(np.prod(action_space.shape))
        self.actor = nn.Sequential(nn.Linear(features, actions), nn.Tanh())
        self.optimizer = self._make_optimizer(self.actor, lr_schedule)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(self.extract_features(observation, self.features_extractor))

    def set_training_mode(self, mode: bool) -> None:
        self.actor.train(mode)
        self.training = mode


class MeanReward(OfflineAlgorithm, OffPolicyAlgorithm):
    """Reward-weighted regression of a linear actor (a toy)."""

    policy_aliases: ClassVar[dict[str, Any]] = {"MlpPolicy": MeanRewardPolicy}
    policy: MeanRewardPolicy

    def __init__(self, policy: Any, env: Any, replay_buffer: Any = None, learning_rate: float = 1e-2, **kwargs: Any):
        init_setup_model = kwargs.pop("_init_setup_model", True)
        super().__init__(policy, env, learning_rate, batch_size=32, **kwargs, **OFFLINE_BASE_ARGUMENTS)
        self._init_offline(env, replay_buffer, init_setup_model)

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.policy.optimizer]

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        weights = th.softmax(data.rewards - data.rewards.mean(), dim=0)  # (batch, 1)
        loss = (weights * (self.policy(data.observations) - data.actions).pow(2)).sum()
        self._optimize("regression_loss", self.policy.optimizer, loss)
        return {"regression_loss": loss, "weight_max": weights.max()}


@pytest.fixture(scope="module")
def dataset_folder(tmp_path_factory: pytest.TempPathFactory) -> str:
    folder = tmp_path_factory.mktemp("dataset")
    save_npz(fill_random_buffer("Pendulum-v1", 200), folder / "replay_buffer.npz")
    return str(folder)


def test_an_algorithm_of_one_step_trains_logs_saves_and_loads(dataset_folder: str, tmp_path: Any) -> None:
    model = MeanReward("MlpPolicy", "Pendulum-v1", replay_buffer=dataset_folder, seed=0)
    assert model.dataset_path == dataset_folder
    logger = Logger(folder=None, output_formats=[])
    model.set_logger(logger)
    before = [p.detach().clone() for p in model.policy.parameters()]
    dumped = {}
    original_dump = logger.dump

    def keep(step: int = 0) -> None:
        dumped.update(logger.name_to_value)
        original_dump(step)

    logger.dump = keep  # type: ignore[method-assign]
    checkpoints = CheckpointCallback(save_freq=20, save_path=str(tmp_path / "checkpoints"), name_prefix="toy")
    model.learn(40, callback=checkpoints, log_interval=40)

    assert model.num_timesteps == 40 and model._n_updates == 40
    assert {"train/regression_loss", "train/weight_max", "train/n_updates", "train/learning_rate"} <= set(dumped)
    assert dumped["train/n_updates"] == 40
    assert 1 / 32 <= dumped["train/weight_max"] <= 1
    assert all(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["toy_20_steps.zip", "toy_40_steps.zip"]

    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    model.save(tmp_path / "toy.zip")
    loaded = MeanReward.load(tmp_path / "toy.zip", replay_buffer=dataset_folder)
    np.testing.assert_array_equal(loaded.predict(obs)[0], model.predict(obs)[0])
    low, high = gym.make("Pendulum-v1").action_space.low, gym.make("Pendulum-v1").action_space.high
    assert np.all(model.predict(obs)[0] >= low) and np.all(model.predict(obs)[0] <= high)
    loaded.learn(5)  # its optimizer came back with it, and the dataset through load()
    assert loaded._n_updates == 45


def test_the_shared_loop_refuses_a_non_finite_loss_of_the_new_algorithm(dataset_folder: str) -> None:
    model = MeanReward("MlpPolicy", None, replay_buffer=dataset_folder, seed=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    step = model._train_step
    model._train_step = lambda data: step(data._replace(rewards=data.rewards * np.nan))  # type: ignore[method-assign]
    with pytest.raises(FloatingPointError, match=r"MeanReward: regression_loss became non-finite .* gradient step 1"):
        model.learn(3)
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


def test_online_arguments_are_refused_by_name_for_any_offline_algorithm(dataset_folder: str) -> None:
    with pytest.raises(ValueError, match=r"learning_starts, train_freq mean nothing offline .*MeanReward"):
        MeanReward("MlpPolicy", None, replay_buffer=dataset_folder, learning_starts=10, train_freq=4)


def test_the_shared_loop_trains_in_training_mode(dataset_folder: str) -> None:
    """Batch norm in a features extractor updates its running statistics in training mode only: the loop sets it."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    from sb3_bcq import BC

    class Normalised(BaseFeaturesExtractor):
        def __init__(self, observation_space: Any) -> None:
            super().__init__(observation_space, features_dim=3)
            self.norm = nn.BatchNorm1d(3)

        def forward(self, obs: th.Tensor) -> th.Tensor:
            return self.norm(obs)

    model = BC(
        "MlpPolicy",
        None,
        replay_buffer=dataset_folder,
        batch_size=32,
        seed=0,
        policy_kwargs={"net_arch": [8], "features_extractor_class": Normalised},
    )
    model.policy.set_training_mode(False)  # as predict() leaves it
    model.learn(3)
    norm = model.policy.features_extractor.norm
    assert int(norm.num_batches_tracked) == 3 and not th.equal(norm.running_mean, th.zeros(3))
