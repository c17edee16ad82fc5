"""Behavioural cloning for discrete actions: a classifier of the dataset's actions, trained offline; the BC baseline
of Discrete BCQ's comparison (Fujimoto, Conti, Ghavamzadeh & Pineau, 2019).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule

from sb3_bcq.baselines.discrete_bc.policies import CnnPolicy, DiscreteBCPolicy, MlpPolicy
from sb3_bcq.common.buffers import DatasetSource
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env


class DiscreteBC(OfflineAlgorithm, OffPolicyAlgorithm):
    r"""
    Behavioural cloning for a Discrete action space, a baseline of Fujimoto, Conti, Ghavamzadeh & Pineau (2019):
    Discrete BCQ's imitation network :math:`G_\omega(a \mid s)` trained alone by the cross-entropy of the dataset's
    actions (no logit penalty), acting with its most likely action: what Discrete BCQ becomes as its threshold
    approaches 1. Rewards, next states and terminals are not used. ``learn(n)`` runs n gradient steps.

    :param policy: the policy (``"MlpPolicy"``, ``"CnnPolicy"`` or a
        :class:`~sb3_bcq.baselines.discrete_bc.policies.DiscreteBCPolicy` subclass)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions as indices in [0, n)), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate (3e-4, as Discrete BCQ); a schedule is accepted
    :param batch_size: mini-batch size (64, as Discrete BCQ)
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy: ``net_arch`` (256-256), see
        :class:`~sb3_bcq.baselines.discrete_bc.policies.DiscreteBCPolicy`
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy, the mini-batch sampler and the env's action space
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    offline_action_space = spaces.Discrete
    policy: DiscreteBCPolicy

    def __init__(
        self,
        policy: str | type[DiscreteBCPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 64,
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

    def imitation_loss(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        The cross-entropy -log G_ω(a | s) of the dataset's actions, averaged over the mini-batch.

        :param obs: raw observations ``(batch, *obs_shape)``
        :param actions: the dataset's actions, (batch, 1) as stored
        """
        return F.cross_entropy(self.policy.logits(obs), actions.long().squeeze(1))

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.policy.optimizer]

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """One classification step on a mini-batch (:meth:`imitation_loss`)."""
        loss = self.imitation_loss(data.observations, data.actions)
        self._optimize("imitation_loss", self.policy.optimizer, loss)
        return {"imitation_loss": loss}

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
