"""SB3's own off-policy algorithms (DDPG, TD3, SAC, DQN) trained offline through the package's one training loop.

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
from gymnasium import spaces
from stable_baselines3 import DDPG, DQN, SAC, TD3
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.dqn.policies import CnnPolicy as DQNCnnPolicy
from stable_baselines3.dqn.policies import DQNPolicy
from stable_baselines3.dqn.policies import MlpPolicy as DQNMlpPolicy
from stable_baselines3.sac.policies import MlpPolicy as SACMlpPolicy
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import MlpPolicy as TD3MlpPolicy
from stable_baselines3.td3.policies import TD3Policy

from sb3_bcq.baselines.paper_ddpg import PaperDDPGPolicy
from sb3_bcq.common.buffers import DatasetSource, TensorDataset
from sb3_bcq.common.offline import (
    NO_COLLECTION_ARGUMENTS,
    OfflineAlgorithm,
    check_offline_spaces,
)
from sb3_bcq.common.offline_arguments import optional_env

DEFAULT_NET_ARCH = [400, 300]  # Figure 6
DISCRETE_NET_ARCH = [256, 256]  # Discrete BCQ's (Fujimoto et al., 2019) non-Atari networks


class _DatasetSampler:
    """
    Stands in for ``replay_buffer`` while SB3's own ``train()`` runs, so that its ``replay_buffer.sample(...)``
    draws from the tensor dataset: one gather on the training device instead of SB3's numpy indexing and copies.

    :param dataset: the dataset as tensors
    """

    def __init__(self, dataset: TensorDataset) -> None:
        self.dataset = dataset

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples | DictReplayBufferSamples:
        del env  # a VecNormalize env was refused by _training_data before SB3's train() ran
        return self.dataset.sample(batch_size)


def _made_env(env: GymEnv | str | None, verbose: int, algorithm: type[OfflineAlgorithm]) -> GymEnv | None:
    """Make the env if named by id, and check its spaces before SB3's constructor asserts on them."""
    if env is None:
        return None
    env = maybe_make_env(env, verbose)
    check_offline_spaces(env.observation_space, env.action_space, algorithm.__name__, algorithm.offline_action_space)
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
            # SB3's own train(), past OfflineAlgorithm's loop in the bases: these algorithms keep their update.
            super(OfflineAlgorithm, self).train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = buffer
        self._check_finite(gradient_steps)

    def _check_finite(self, gradient_steps: int) -> None:
        name = type(self).__name__
        first, last = self._n_updates - gradient_steps + 1, self._n_updates
        steps = f"gradient step {last}" if first == last else f"gradient steps {first}-{last}"
        advice = "training stopped. Lower the learning rate or check the dataset's scale."
        # SB3's train() has already moved each loss to the host (.item()): checking them costs nothing.
        bad_values = [
            f"{key[len('train/') :]} ({value})"
            for key, value in self.logger.name_to_value.items()
            if key.startswith("train/") and isinstance(value, float | int | np.number) and not np.isfinite(value)
        ]
        if bad_values:
            raise FloatingPointError(f"{name}: {', '.join(bad_values)} became non-finite in {steps}; {advice}")
        # One host transfer for all parameters; the names are looked up only on failure.
        parameters = list(self.policy.parameters())
        if parameters and not bool(th.stack([th.isfinite(p).all() for p in parameters]).all()):
            bad = [key for key, p in self.policy.named_parameters() if not bool(th.isfinite(p).all())]
            raise FloatingPointError(f"{name}: parameters {', '.join(bad)} became non-finite in {steps}; {advice}")

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        if self.actor_learning_rate is None:
            super()._update_learning_rate(optimizers)
            return
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        actor_optimizer = self.actor.optimizer
        super()._update_learning_rate([opt for opt in optimizers if opt is not actor_optimizer])
        learning_rate = FloatSchedule(self.actor_learning_rate)(self._current_progress_remaining)
        self.logger.record("train/actor_learning_rate", learning_rate)
        update_learning_rate(actor_optimizer, learning_rate)


_COMMON_PARAMS = """
    :param policy: the policy (``"MlpPolicy"`` or a policy class of the SB3 algorithm)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions scaled to [-1, 1]), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate of every network (1e-3, Table 1); a schedule is accepted
    :param actor_learning_rate: the actor's own learning rate (None: ``learning_rate``); a schedule is accepted
    :param batch_size: mini-batch size (100, Table 1)
    :param tau: target networks update rate τ (0.005, Table 1)
    :param gamma: discount factor γ (0.99, Table 1)"""

_TAIL_PARAMS = """
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy (``net_arch``: 400-300, Figure 6)
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy, the mini-batch sampler and the env's action space
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """


class OfflineDDPG(OfflineOffPolicyAlgorithm, DDPG):
    __doc__ = (
        """
    The DDPG baseline of Fujimoto, Meger & Precup (ICML 2019, Section 5): SB3's :class:`~stable_baselines3.DDPG`
    trained from a fixed dataset with SB3's own update (Eq. 12's target; a time-limit end is not terminal).
    ``learn(n)`` runs n gradient steps and never steps the env. ``"MlpPolicy"`` is the paper's DDPG (Appendix D,
    Figure 7; :class:`~sb3_bcq.baselines.paper_ddpg.PaperDDPGPolicy`: the action enters the critic at its second
    layer, critic L2 1e-2, actor learning rate 1e-4), ``"SB3MlpPolicy"`` SB3's stock network.
"""
        + _COMMON_PARAMS
        + _TAIL_PARAMS
    )

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": PaperDDPGPolicy, "SB3MlpPolicy": TD3MlpPolicy}

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        actor_learning_rate: float | Schedule | None = None,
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
        env = _made_env(env, verbose, type(self))
        policy_kwargs = dict(policy_kwargs or {})  # DDPG adds n_critics=1 to it: leave the caller's dict alone
        policy_class = self.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
        if (
            actor_learning_rate is not None
            and isinstance(policy_class, type)
            and issubclass(policy_class, PaperDDPGPolicy)
        ):
            # The paper policy pins its actor's rate on every step; the algorithm's rate (or schedule) must win.
            if policy_kwargs.get("actor_learning_rate") is not None:
                raise ValueError(
                    "the actor's learning rate is given twice: actor_learning_rate= and "
                    "policy_kwargs['actor_learning_rate']; give one"
                )
            policy_kwargs["actor_learning_rate"] = None
        super().__init__(
            policy=policy,
            env=optional_env(env),
            learning_rate=learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            **NO_COLLECTION_ARGUMENTS,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self._stats_window_size = stats_window_size  # SB3's DDPG does not forward it
        self.actor_learning_rate = actor_learning_rate
        self._init_offline(env, replay_buffer, _init_setup_model)


class OfflineTD3(OfflineOffPolicyAlgorithm, TD3):
    __doc__ = (
        """
    SB3's :class:`~stable_baselines3.TD3` (Fujimoto, van Hoof & Meger, ICML 2018) trained from a fixed dataset with
    SB3's own update (see :class:`OfflineDDPG` for the offline semantics). Defaults are Table 1's of the BCQ paper,
    which are also TD3's paper values.
"""
        + _COMMON_PARAMS
        + """
    :param policy_delay: critic updates per actor and target update (2, TD3)
    :param target_policy_noise: standard deviation of the target policy smoothing noise (0.2, TD3)
    :param target_noise_clip: clip of that noise (0.5, TD3)"""
        + _TAIL_PARAMS
    )

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": TD3MlpPolicy}

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        actor_learning_rate: float | Schedule | None = None,
        batch_size: int = 100,
        tau: float = 0.005,
        gamma: float = 0.99,
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        env = _made_env(env, verbose, type(self))
        super().__init__(
            policy=policy,
            env=optional_env(env),
            learning_rate=learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            **NO_COLLECTION_ARGUMENTS,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.actor_learning_rate = actor_learning_rate
        self._init_offline(env, replay_buffer, _init_setup_model)


class OfflineSAC(OfflineOffPolicyAlgorithm, SAC):
    __doc__ = (
        """
    SB3's :class:`~stable_baselines3.SAC` (Haarnoja et al., ICML 2018) trained from a fixed dataset with SB3's own
    update (see :class:`OfflineDDPG` for the offline semantics). For a fair comparison with the paper's baselines the
    defaults are Table 1's and Figure 6's (SB3's SAC defaults to learning rate 3e-4, batch 256, 256-256).
    As in SB3 with ``gradient_steps=1``, ``target_update_interval`` counts gradient steps inside one ``train()``
    call, so ``learn()`` updates the target after every gradient step.
"""
        + _COMMON_PARAMS
        + """
    :param ent_coef: entropy coefficient, or ``"auto"``/``"auto_<init>"`` to learn it (SAC)
    :param target_update_interval: gradient steps between target updates within one ``train()`` call
    :param target_entropy: target entropy when learning the coefficient (``"auto"``: minus the action dimension)"""
        + _TAIL_PARAMS
    )

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": SACMlpPolicy}

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        actor_learning_rate: float | Schedule | None = None,
        batch_size: int = 100,
        tau: float = 0.005,
        gamma: float = 0.99,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        env = _made_env(env, verbose, type(self))
        super().__init__(
            policy=policy,
            env=optional_env(env),
            learning_rate=learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            **NO_COLLECTION_ARGUMENTS,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs={"net_arch": list(DEFAULT_NET_ARCH), **(policy_kwargs or {})},
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.actor_learning_rate = actor_learning_rate
        self._init_offline(env, replay_buffer, _init_setup_model)

    def _setup_model(self) -> None:
        # SB3 reads "auto" from self.env, which an offline model built from a dataset alone does not have.
        if self.target_entropy == "auto":
            self.target_entropy = -float(get_action_dim(self.action_space))
        super()._setup_model()


class OfflineDQN(OfflineOffPolicyAlgorithm, DQN):
    __doc__ = (
        """
    SB3's :class:`~stable_baselines3.DQN` trained from a fixed dataset with SB3's own update (Huber loss, the greedy
    target max_a Q_θ'(s', a), gradients clipped to norm ``max_grad_norm``): the "DQN" of Fujimoto, Conti,
    Ghavamzadeh & Pineau (2019) that Discrete BCQ is compared with, Discrete BCQ without its imitation constraint
    and its double-Q argmax. Needs a Discrete action space. For a like-for-like comparison the defaults are Discrete
    BCQ's non-Atari settings (SB3's DQN defaults to learning rate 1e-4, batch 32, a hard copy every 10k steps, 64-64),
    and the target follows θ' ← τ θ + (1 - τ) θ' every ``target_update_interval`` gradient steps (SB3 counts env
    steps there, which an offline run has none of). Offline, nothing explores: ε is 0, so ``predict`` is greedy.
"""
        + """
    :param policy: the policy (``"MlpPolicy"``, ``"CnnPolicy"`` or a policy class of SB3's DQN)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions as indices in [0, n)), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate (3e-4); a schedule is accepted
    :param batch_size: mini-batch size (64)
    :param tau: target network update rate τ (0.005)
    :param gamma: discount factor γ (0.99)
    :param target_update_interval: gradient steps between target updates (1; a hard copy: tau=1 and e.g. 8000)
    :param max_grad_norm: the gradient norm SB3's DQN clips to (10, SB3's default)"""
        + _TAIL_PARAMS.replace("(``net_arch``: 400-300, Figure 6)", "(``net_arch``: 256-256)")
    )

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": DQNMlpPolicy, "CnnPolicy": DQNCnnPolicy}
    offline_action_space = spaces.Discrete

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 64,
        tau: float = 0.005,
        gamma: float = 0.99,
        target_update_interval: int = 1,
        max_grad_norm: float = 10.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval must be positive, got {target_update_interval}")
        env = _made_env(env, verbose, type(self))
        super().__init__(
            policy=policy,
            env=optional_env(env),
            learning_rate=learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            **NO_COLLECTION_ARGUMENTS,
            target_update_interval=target_update_interval,
            exploration_initial_eps=0.0,
            exploration_final_eps=0.0,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs={"net_arch": list(DISCRETE_NET_ARCH), **(policy_kwargs or {})},
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self._init_offline(env, replay_buffer, _init_setup_model)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """
        Run ``gradient_steps`` updates of SB3's DQN on mini-batches of the dataset, each followed by the target
        update when ``target_update_interval`` gradient steps have passed (SB3 does it in ``_on_step``, after env
        steps, which offline training has none of).

        :param gradient_steps: number of updates
        :param batch_size: mini-batch size
        """
        for _ in range(gradient_steps):
            super().train(1, batch_size)
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
