"""SB3's own off-policy algorithms (DDPG, TD3, SAC) trained offline through the package's one training loop.

The paper's "DDPG" baseline (Section 5, Appendix D) is SB3's :class:`~stable_baselines3.DDPG` trained from a fixed
dataset: :class:`OfflineDDPG`. SB3's ``train()`` is used unchanged; only where its mini-batches come from changes
(the fast :class:`~sb3_bcq.common.buffers.TensorDataset` instead of the replay buffer). The same mixin turns any
SB3 off-policy algorithm whose ``train()`` draws with ``self.replay_buffer.sample(batch_size, env=...)`` into an
offline one::

    class OfflineTQC(OfflineOffPolicyAlgorithm, TQC):
        pass

    model = OfflineTQC("MlpPolicy", "Hopper-v5")  # then model.set_dataset(buffer); model.learn(...)
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import FloatSchedule, update_learning_rate
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.sac.policies import MlpPolicy as SACMlpPolicy
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import MlpPolicy as TD3MlpPolicy
from stable_baselines3.td3.policies import TD3Policy

from sb3_bcq.common.buffers import DatasetSource, TensorDataset
from sb3_bcq.common.noise import ActionNoise  # noqa: F401  (re-exported type for the signatures below)
from sb3_bcq.common.offline import OfflineAlgorithm, check_offline_spaces, reject_online_arguments

DEFAULT_NET_ARCH = [400, 300]  # Figure 6


class _DatasetSampler:
    """
    Stands in for ``replay_buffer`` while SB3's own ``train()`` runs, so that its ``replay_buffer.sample(...)``
    draws from the tensor dataset: one gather on the training device instead of SB3's numpy indexing and copies.

    :param dataset: the dataset as tensors
    """

    def __init__(self, dataset: TensorDataset) -> None:
        self.dataset = dataset

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if env is not None:
            # SB3 would normalise the sampled observations and rewards with the env's running statistics; a fixed
            # dataset is trained on as stored (Table 1: observations are not normalised), so refuse rather than
            # train a policy on statistics it will not see when acting.
            raise ValueError(
                "offline training samples the dataset as stored and cannot apply VecNormalize statistics: "
                "pass an env without VecNormalize"
            )
        return self.dataset.sample(batch_size)


def _made_env(env: GymEnv | str | None, verbose: int, algorithm: str) -> GymEnv | None:
    """Make the env if named by id, and check its spaces before SB3's constructor asserts on them."""
    if env is None:
        return None
    env = maybe_make_env(env, verbose)
    check_offline_spaces(env.observation_space, env.action_space, algorithm)
    return env


class OfflineOffPolicyAlgorithm(OfflineAlgorithm):
    """
    Offline training for an SB3 off-policy algorithm that samples ``self.replay_buffer`` in its ``train()``.

    Placed first in the bases (``class OfflineTD3(OfflineOffPolicyAlgorithm, TD3)``), it adds to
    :class:`~sb3_bcq.common.offline.OfflineAlgorithm` (fixed dataset, gradient-step ``learn()``):

    - ``train()`` runs SB3's own ``train()`` while ``replay_buffer`` is a sampler of the tensor dataset, and puts
      the real buffer back afterwards, even when training raises;
    - after each ``train()`` call, every value SB3 logged under ``train/`` and every parameter of the policy
      (targets included) must be finite, otherwise training stops with an error naming the loss or the
      parameters and the gradient step. SB3 has already applied that step: the model then holds non-finite values,
      so resume from the last checkpoint;
    - ``actor_learning_rate``, when set, is the actor's learning rate (SB3 gives every optimizer the one
      ``learning_rate``, the paper's DDPG trains its actor at 1e-4, Appendix D).
    """

    actor_learning_rate: float | Schedule | None = None
    actor: Any
    policy: Any

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        Run ``gradient_steps`` updates of the SB3 algorithm on mini-batches of the dataset.

        :param gradient_steps: number of updates
        :param batch_size: mini-batch size
        """
        self._ensure_logger()
        dataset = self._training_data(batch_size)
        buffer, self.replay_buffer = self.replay_buffer, _DatasetSampler(dataset)
        try:
            super().train(gradient_steps, batch_size)  # type: ignore[misc]
        finally:
            self.replay_buffer = buffer
        self._check_finite(gradient_steps)

    def _check_finite(self, gradient_steps: int) -> None:
        name = type(self).__name__
        first, last = self._n_updates - gradient_steps + 1, self._n_updates
        steps = f"gradient step {last}" if first == last else f"gradient steps {first}-{last}"
        advice = "training stopped. Lower the learning rate or check the dataset's scale."
        # SB3's train() has already moved each loss to the host (.item()): checking them costs nothing.
        for key, value in self.logger.name_to_value.items():  # type: ignore[attr-defined]
            if key.startswith("train/") and isinstance(value, float | int | np.number) and not np.isfinite(value):
                raise FloatingPointError(f"{name}: {key[len('train/') :]} became non-finite ({value}) in {steps}; {advice}")
        # One host transfer for all parameters; the names are looked up only on failure.
        parameters = list(self.policy.parameters())
        if parameters and not bool(th.stack([th.isfinite(p).all() for p in parameters]).all()):
            bad = [key for key, p in self.policy.named_parameters() if not bool(th.isfinite(p).all())]
            raise FloatingPointError(f"{name}: parameters {', '.join(bad)} became non-finite in {steps}; {advice}")

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        if self.actor_learning_rate is None:
            super()._update_learning_rate(optimizers)  # type: ignore[misc]
            return
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        actor_optimizer = self.actor.optimizer
        super()._update_learning_rate([opt for opt in optimizers if opt is not actor_optimizer])  # type: ignore[misc]
        learning_rate = FloatSchedule(self.actor_learning_rate)(self._current_progress_remaining)  # type: ignore[attr-defined]
        self.logger.record("train/actor_learning_rate", learning_rate)  # type: ignore[attr-defined]
        update_learning_rate(actor_optimizer, learning_rate)

    def learn(self, total_timesteps: int, *args: Any, tb_log_name: str | None = None, **kwargs: Any) -> Any:
        """
        Train for ``total_timesteps`` gradient steps on the dataset (see
        :meth:`~sb3_bcq.common.offline.OfflineAlgorithm.learn`); ``tb_log_name`` defaults to the class name.
        """
        return super().learn(total_timesteps, *args, tb_log_name=tb_log_name or type(self).__name__, **kwargs)
