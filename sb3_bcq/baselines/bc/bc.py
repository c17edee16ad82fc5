"""The paper's behavioral cloning baseline, BC (Section 5, Appendix D): a feed-forward actor regressed onto the
dataset's actions, trained offline.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule
from stable_baselines3.td3.policies import Actor

from sb3_bcq.baselines.bc.policies import BCPolicy, MlpPolicy
from sb3_bcq.common.buffers import DatasetSource
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env


class BC(OfflineAlgorithm, OffPolicyAlgorithm):
    """
    Behavioral cloning, the baseline of Appendix D of Fujimoto, Meger & Precup (ICML 2019): "a feed-forward network
    with the default architecture and hyper-parameters, trained with a mean-squared error reconstruction loss" — a
    deterministic 400-300 actor with a tanh output, fitted to the dataset's actions (scaled to [-1, 1]) by Adam on
    mini-batches of 100. Rewards, next states and terminals are not used. ``learn(n)`` runs n gradient steps.

    :param policy: the policy (``"MlpPolicy"`` or a :class:`~sb3_bcq.baselines.bc.policies.BCPolicy` subclass)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions scaled to [-1, 1]), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate (1e-3, Table 1); a schedule is accepted
    :param batch_size: mini-batch size (100, Table 1)
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy: ``net_arch`` (400-300), see
        :class:`~sb3_bcq.baselines.bc.policies.BCPolicy`
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy, the mini-batch sampler and the env's action space
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: BCPolicy
    actor: Actor

    def __init__(
        self,
        policy: str | type[BCPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 100,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            optional_env(env),
            learning_rate,
            batch_size=batch_size,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            **OFFLINE_BASE_ARGUMENTS,
        )
        self._init_offline(env, replay_buffer, _init_setup_model)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor

    def bc_loss(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        The BC objective: the mean squared error between π(s) and the dataset's action a, averaged over action
        dimensions and the mini-batch.

        :param obs: the mini-batch's observations
        :param actions: their actions, scaled to [-1, 1]
        :return: the loss
        """
        return F.mse_loss(self.actor(obs), actions)

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.actor.optimizer]

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """One regression step of the actor on a mini-batch (:meth:`bc_loss`)."""
        loss = self.bc_loss(data.observations, data.actions)
        self._optimize("actor_loss", self.actor.optimizer, loss)
        return {"actor_loss": loss}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer"], []
