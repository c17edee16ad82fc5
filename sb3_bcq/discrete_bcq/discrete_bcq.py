"""Discrete Batch-Constrained deep Q-learning: BCQ for discrete actions, Section 4 (and its Algorithm 1) of Fujimoto,
Conti, Ghavamzadeh & Pineau, "Benchmarking Batch Deep Reinforcement Learning Algorithms" (2019). Original
implementation: ``discrete_BCQ/`` of https://github.com/sfujim/BCQ.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule

from sb3_bcq.common.buffers import DatasetSource
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env
from sb3_bcq.discrete_bcq.policies import (
    CnnPolicy,
    DiscreteBCQNetwork,
    DiscreteBCQPolicy,
    MlpPolicy,
    MultiInputPolicy,
    constrained_argmax,
)


class DiscreteBCQ(OfflineAlgorithm, OffPolicyAlgorithm):
    r"""
    Discrete BCQ, Section 4 and Algorithm 1 of Fujimoto, Conti, Ghavamzadeh & Pineau, "Benchmarking Batch Deep
    Reinforcement Learning Algorithms" (2019): a Q-network :math:`Q_\theta` with a target copy and an imitation head
    :math:`G_\omega(a \mid s)`, trained from a fixed dataset, Q-learning and acting restricted to the actions with
    :math:`G_\omega(a \mid s) / \max_{\hat a} G_\omega(\hat a \mid s) > \tau`. ``learn(n)`` runs n gradient
    steps and never steps the env. The objectives and the deviations from the authors' code
    (https://github.com/sfujim/BCQ, ``discrete_BCQ/``) are on the documentation's Discrete BCQ page.

    :param policy: the policy (``"MlpPolicy"``, ``"CnnPolicy"`` or a
        :class:`~sb3_bcq.discrete_bcq.policies.DiscreteBCQPolicy` subclass)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` with a Discrete action space (actions stored as
        indices in [0, n), as SB3's DQN stores them), the path of one saved with ``save_replay_buffer``, a
        pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate (3e-4, the authors' non-Atari setting; Atari: 6.25e-5 with Adam
        ``eps=1.5e-4`` through ``policy_kwargs["optimizer_kwargs"]``); a schedule is accepted
    :param batch_size: mini-batch size (64; Atari: 32)
    :param tau: target update rate :math:`\tau` (0.005; Atari: 1, a hard copy)
    :param gamma: discount factor :math:`\gamma` (0.99)
    :param threshold: :math:`\tau` of the action set,
        :math:`G(a \mid s) / \max_{\hat a} G(\hat a \mid s) >` ``threshold`` (0.3); 0 gives (double) DQN's argmax
        over every action, values near 1 behavioural cloning's most likely action
    :param target_update_interval: gradient steps between target updates (1; Atari: 8000)
    :param logit_weight: weight of the mean squared imitation logits in the loss (1e-2, the authors' code)
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy: ``net_arch`` (256-256 per head; ``CnnPolicy``: 512 per head
        after the shared convolutional trunk), ``optimizer_kwargs``, see
        :class:`~sb3_bcq.discrete_bcq.policies.DiscreteBCQPolicy`
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy, the mini-batch sampler and the env's action space
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    offline_action_space = spaces.Discrete
    policy: DiscreteBCQPolicy
    q_net: DiscreteBCQNetwork
    q_net_target: DiscreteBCQNetwork

    def __init__(
        self,
        policy: str | type[DiscreteBCQPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 64,
        tau: float = 0.005,
        gamma: float = 0.99,
        threshold: float = 0.3,
        target_update_interval: int = 1,
        logit_weight: float = 1e-2,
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
            tau=tau,
            gamma=gamma,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            **OFFLINE_BASE_ARGUMENTS,
        )
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval must be positive, got {target_update_interval}")
        if logit_weight < 0:
            raise ValueError(f"logit_weight must be non-negative, got {logit_weight}")
        if self.policy_kwargs.get("threshold", threshold) != threshold:
            raise ValueError(
                f"policy_kwargs threshold={self.policy_kwargs['threshold']!r} contradicts threshold={threshold!r}"
            )
        self.threshold = threshold
        self.target_update_interval = target_update_interval
        self.logit_weight = logit_weight
        self._init_offline(env, replay_buffer, _init_setup_model)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()
        fused = bool(self.policy.optimizer.defaults.get("fused"))
        # On a GPU every host read of a loss waits for the device; the check moves to the device when it can.
        self._use_deferred_checks([self.policy.optimizer] if self.device.type == "cuda" and fused else None)

    def _policy_arguments(self) -> dict[str, Any]:
        return {"threshold": self.threshold}

    def _create_aliases(self) -> None:
        self.q_net = self.policy.q_net
        self.q_net_target = self.policy.q_net_target

    def target(self, data: ReplayBufferSamples) -> th.Tensor:
        r"""
        The batch-constrained double-Q target of Algorithm 1:
        :math:`a' = \operatorname{argmax}_{a : G(a \mid s') / \max_{\hat a} G(\hat a \mid s') > \tau} Q_\theta(s', a)`
        with the online network, then :math:`y = r + \gamma (1 - d) Q_{\theta'}(s', a')`; d excludes time-limit ends.

        :param data: the mini-batch
        :return: y, shape (batch, 1), without gradient
        """
        with th.no_grad():
            q_next, logits_next = self.policy.heads(data.next_observations)
            next_actions = constrained_argmax(q_next, logits_next, self.threshold)  # (batch, 1)
            q_target, _ = self.policy.heads(data.next_observations, target=True)
            return data.rewards + (1.0 - data.dones) * self.gamma * q_target.gather(1, next_actions)

    def q_loss(self, q_values: th.Tensor, actions: th.Tensor, target: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        r"""
        The Q objective of Section 4: the Huber loss :math:`l_\kappa` (κ = 1) of :math:`Q_\theta(s, a) - y`, averaged
        over the mini-batch.

        :param q_values: :math:`Q_\theta(s, \cdot)`, (batch, n_actions)
        :param actions: the dataset's actions, (batch, 1) int64
        :param target: y, (batch, 1)
        :return: the loss and Q_θ(s, a), (batch, 1)
        """
        taken = q_values.gather(1, actions)
        return F.smooth_l1_loss(taken, target), taken

    def imitation_loss(self, logits: th.Tensor, actions: th.Tensor) -> th.Tensor:
        r"""
        :math:`G_\omega`'s objective: :math:`-\log G_\omega(a \mid s)` of the dataset's action (a cross-entropy)
        averaged over the mini-batch, plus ``logit_weight`` × the mean squared logit (the authors' code), which keeps
        the logits from growing without bound on actions the dataset always takes.

        :param logits: imitation logits at s, (batch, n_actions)
        :param actions: the dataset's actions, (batch, 1) int64
        :return: the loss
        """
        return F.cross_entropy(logits, actions.squeeze(1)) + self.logit_weight * logits.pow(2).mean()

    def update_target(self) -> None:
        r""":math:`\theta' \leftarrow \tau \theta + (1 - \tau) \theta'` every ``target_update_interval`` gradient
        steps (τ = 1: a hard copy)."""
        # The step in progress is gradient step _n_updates + 1: the loop counts it once the step returns.
        if (self._n_updates + 1) % self.target_update_interval == 0:
            self._polyak(self.q_net, self.q_net_target, self.tau)

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.policy.optimizer]

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """
        One iteration of Algorithm 1 on a mini-batch: the target, the Q and imitation objectives in one optimizer
        step, then the target network.
        """
        actions = data.actions.long()  # the dataset holds indices; the tensor dataset packs them as floats
        target = self.target(data)
        q_values, logits = self.policy.heads(data.observations)  # one pass: the heads may share a trunk
        q_loss, taken = self.q_loss(q_values, actions, target)
        imitation_loss = self.imitation_loss(logits, actions)
        self._optimize("q_loss + imitation_loss", self.policy.optimizer, q_loss + imitation_loss)
        self.update_target()
        return {"q_loss": q_loss, "imitation_loss": imitation_loss, "q_mean": taken.mean()}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "q_net", "q_net_target"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
