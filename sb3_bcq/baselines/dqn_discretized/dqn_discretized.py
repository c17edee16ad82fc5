"""The paper's DQN baseline (Section 5, Appendix D, Eq. 17-18): DQN (Mnih et al., 2015) over an independently
discretized action space, 10 bins per dimension, trained offline from a fixed dataset.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_bcq.baselines.dqn_discretized.policies import DiscretizedDQNPolicy, MlpPolicy, QNetwork
from sb3_bcq.common.buffers import DatasetSource
from sb3_bcq.common.guarded_updates import running_statistics
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env


class DiscretizedDQN(OfflineAlgorithm, OffPolicyAlgorithm):
    """
    DQN over an independently discretized action space, the baseline of Appendix D (Eq. 17-18) of Fujimoto, Meger &
    Precup (ICML 2019): each of the J action dimensions takes one of ``n_bins`` values, and each state-sub-action
    pair is regressed toward one target, the average over dimensions of the greedy target values. The dataset's
    actions map to their nearest bins; the policy acts by argmax per dimension. ``learn(n)`` runs n gradient steps
    and never steps the env. How we read Eq. 17's undefined n: the documentation's Baselines page.

    :param policy: the policy (``"MlpPolicy"`` or a :class:`DiscretizedDQNPolicy` subclass)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions scaled to [-1, 1]), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate (1e-3, Table 1); a schedule is accepted
    :param batch_size: mini-batch size (100, Table 1)
    :param tau: target network update rate τ (0.005, Table 1)
    :param gamma: discount factor γ (0.99, Table 1)
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy: ``net_arch`` (400-300), ``n_bins`` (10), see
        :class:`~sb3_bcq.baselines.dqn_discretized.policies.DiscretizedDQNPolicy`
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy, the mini-batch sampler and the env's action space
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: DiscretizedDQNPolicy
    q_net: QNetwork
    q_net_target: QNetwork

    def __init__(
        self,
        policy: str | type[DiscretizedDQNPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 100,
        tau: float = 0.005,
        gamma: float = 0.99,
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
        self._init_offline(env, replay_buffer, _init_setup_model)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()

    def _create_aliases(self) -> None:
        self.q_net = self.policy.q_net
        self.q_net_target = self.policy.q_net_target

    def target(self, data: ReplayBufferSamples) -> th.Tensor:
        r"""
        Eq. 17: :math:`y = r + \gamma \frac{1}{J} \sum_j \max_b Q_{\theta'}(s', b)_j`, and y = r at terminal s'
        (Eq. 12).

        :param data: the mini-batch
        :return: y, shape (batch, 1)
        """
        with th.no_grad():
            next_values = self.q_net_target(self.policy.features(data.next_observations))  # (batch, J, n_bins)
            greedy = next_values.max(dim=-1).values.mean(dim=1, keepdim=True)  # (batch, J) -> (batch, 1)
            return data.rewards + (1.0 - data.dones) * self.gamma * greedy

    def dqn_loss(self, data: ReplayBufferSamples) -> tuple[th.Tensor, th.Tensor]:
        r"""
        Eq. 18: :math:`\sum_i (y - Q_\theta(s, a_i))^2` over the J sub-actions of each transition, :math:`a_i` the
        nearest bin of the dataset's action in dimension i; averaged over the mini-batch.

        :param data: the mini-batch
        :return: the loss and the sub-action values :math:`Q_\theta(s, a_i)`, shape (batch, J)
        """
        target = self.target(data)
        values = self.q_net(self.policy.features(data.observations))  # (batch, J, n_bins)
        index = self.policy.bin_index(data.actions).unsqueeze(-1)  # (batch, J, 1)
        taken = values.gather(-1, index).squeeze(-1)  # (batch, J)
        return (target - taken).pow(2).sum(dim=1).mean(), taken

    def update_target(self) -> None:
        r""":math:`\theta' \leftarrow \tau \theta + (1 - \tau) \theta'` (Table 1's target update rate);
        batch-normalisation statistics copied, as SB3's DQN."""
        polyak_update(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
        polyak_update(running_statistics(self.q_net), running_statistics(self.q_net_target), 1.0)

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.policy.optimizer]

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """One DQN update on a mini-batch: Eq. 17-18, then the target network."""
        loss, taken = self.dqn_loss(data)
        self._optimize("critic_loss", self.policy.optimizer, loss)
        self.update_target()
        # The value estimate of the dataset's actions, (1/J) Σ_j Q_θ(s, a_j), as q_value() computes it.
        return {"critic_loss": loss, "q_mean": taken.mean()}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "q_net", "q_net_target"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
