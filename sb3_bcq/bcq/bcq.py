"""Batch-Constrained deep Q-learning (BCQ), Algorithm 1 of Fujimoto, Meger & Precup, "Off-Policy Deep
Reinforcement Learning without Exploration" (ICML 2019; first circulated as "Where off-policy deep reinforcement
learning fails"). Original implementation: https://github.com/sfujim/BCQ (its later, value-network-free variant).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, ClassVar, Literal

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule

from sb3_bcq.bcq.compiled import CompiledStep, check_compilable
from sb3_bcq.bcq.policies import (
    VAE,
    BCQPolicy,
    CnnPolicy,
    MlpPolicy,
    MultiInputPolicy,
    Perturbation,
    ValueNetwork,
    observation_batch,
    repeat_states,
)
from sb3_bcq.common.buffers import DatasetSource, TensorDataset
from sb3_bcq.common.graphs import CapturedStep
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env
from sb3_bcq.common.utils import frozen
from sb3_bcq.common.vae import check_vae_weights, reconstruction_weights, vae_loss


class BCQ(OfflineAlgorithm, OffPolicyAlgorithm):
    r"""
    Batch-Constrained deep Q-learning, Algorithm 1 of Fujimoto, Meger & Precup, "Off-Policy Deep Reinforcement
    Learning without Exploration" (ICML 2019): a VAE generator :math:`G_\omega` of the dataset's actions, a
    perturbation model :math:`\xi_\phi`, a critic :math:`Q_\theta` and a value network :math:`V_\psi` with a
    soft-updated target, trained from a fixed dataset. ``learn(n)`` runs n gradient steps and never steps the env.

    ``variant="clipped_double_q"`` is the later BCQ of the author's public code (https://github.com/sfujim/BCQ) and
    the D4RL tables: two critics with target copies, a target perturbation model, no value network. Its target, the
    equations of each update and the deviations from the paper (Eq. 11 against Algorithm 1's line for
    :math:`V_\psi`, ``value_states``) are on the documentation's BCQ page.

    :param policy: the policy (``"MlpPolicy"`` or a :class:`~sb3_bcq.bcq.policies.BCQPolicy` subclass)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions scaled to [-1, 1]), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate of every network (1e-3, Table 1); a schedule is accepted
    :param batch_size: mini-batch size N (100, Table 1)
    :param tau: target value network update rate :math:`\tau` (0.005, Table 1)
    :param gamma: discount factor :math:`\gamma` (0.99, Table 1)
    :param n_value_samples: n, VAE samples per state in the value target of Eq. 11 (10, Appendix D)
    :param kl_weight: :math:`\lambda` of Eq. 15, the weight of the KL term (None: 1/J with J the latent dimension,
        Appendix D)
    :param vae_reconstruction: the VAE's squared reconstruction error averaged (``"mean"``, the author's code) or
        summed (``"sum"``) over action dimensions; with A action dimensions the summed KL then weighs A/J or 1/J
        against the summed squared error (:func:`sb3_bcq.common.vae.vae_loss`)
    :param vae_action_units: the units of the VAE's squared reconstruction error: ``"env"`` (the author's code,
        which reconstructs actions in the env's units: each dimension's error weighed by its squared half-range,
        4x on Pendulum's ±2, 1 on ±1 bounds) or ``"scaled"`` (in [-1, 1], this package's default before 0.2)
    :param value_states: where Eq. 11 is applied: ``"current"`` (states s, the equation; Algorithm 1's line scores
        candidates for s' at s) or ``"next"`` (states s')
    :param variant: ``"value"`` (Algorithm 1: critic, value network and its target; the default) or
        ``"clipped_double_q"`` (the later variant described above)
    :param min_q_weight: :math:`\lambda` of the later variant's target, the weight of the minimum over the two
        critics (0.75)
    :param cuda_graph: on a CUDA device, capture one iteration as a CUDA graph and replay it (fused Adam and a
        constant learning rate needed; see :mod:`sb3_bcq.common.graphs`). Off by default. On CUDA, losses are
        checked for finiteness on the device either way, and read when the logger dumps.
    :param compile_step: run each iteration as one graph compiled by ``torch.compile`` (forward and backward passes
        and the Adam steps of all four networks; :mod:`sb3_bcq.bcq.compiled`): the same updates with fewer kernels
        and no Python per operator (in the runs of docs/benchmarks.md on 2-core CPUs: 1.07x to 1.20x the eager step
        on an AMD EPYC; 1.39x at 1 thread and 1.61x at 2 on an Intel Xeon with AVX-512, 1.82x and 2.35x the
        author's code), after a compilation of 7 s to a minute at the first ``train()``. The ``"value"`` variant
        with flat Box observations only; needs a C++ compiler for Inductor. Off by default.
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy: ``net_arch`` (400-300), ``phi`` (:math:`\Phi` = 0.05), ``latent_dim``
        (J = 2 × action dimension), ``latent_clip`` (0.5), ``n_action_samples`` (100), ``vae_weight_decay`` (0),
        see :class:`~sb3_bcq.bcq.policies.BCQPolicy`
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
    # The paper acts with fresh latents at every step (Eq. 9); deterministic=True uses the fixed ones.
    paper_deterministic: ClassVar[bool] = False
    action_space: spaces.Box
    policy: BCQPolicy
    vae: VAE
    actor: Perturbation
    critic: Any
    critic_target: Any
    actor_target: Perturbation | None
    value: ValueNetwork | None
    value_target: ValueNetwork | None

    def __init__(
        self,
        policy: str | type[BCQPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 100,
        tau: float = 0.005,
        gamma: float = 0.99,
        n_value_samples: int = 10,
        kl_weight: float | None = None,
        vae_reconstruction: Literal["mean", "sum"] = "mean",
        vae_action_units: Literal["env", "scaled"] = "env",
        value_states: Literal["current", "next"] = "current",
        variant: Literal["value", "clipped_double_q"] = "value",
        min_q_weight: float = 0.75,
        cuda_graph: bool = False,
        compile_step: bool = False,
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
        if n_value_samples < 1:
            raise ValueError(f"n_value_samples must be positive, got {n_value_samples}")
        check_vae_weights(kl_weight, vae_reconstruction, vae_action_units)
        if value_states not in ("current", "next"):
            raise ValueError(f"value_states must be 'current' or 'next', got {value_states!r}")
        if not 0.0 <= min_q_weight <= 1.0:
            raise ValueError(f"min_q_weight must lie in [0, 1], got {min_q_weight}")
        if self.policy_kwargs.get("variant", variant) != variant:
            raise ValueError(f"policy_kwargs variant={self.policy_kwargs['variant']!r} contradicts variant={variant!r}")
        self.variant = variant
        self.min_q_weight = min_q_weight
        self.n_value_samples = n_value_samples
        self.kl_weight = kl_weight
        self.vae_reconstruction = vae_reconstruction
        self.vae_action_units = vae_action_units
        self.value_states = value_states
        if cuda_graph and self.device.type != "cuda":
            raise ValueError(f"cuda_graph=True needs a CUDA device, got {self.device}")
        self.cuda_graph = cuda_graph
        self._captured: CapturedStep | None = None
        if compile_step and cuda_graph:
            raise ValueError("compile_step=True and cuda_graph=True are two ways to capture the step: choose one")
        self.compile_step = compile_step
        self._compiled: CompiledStep | None = None
        self._init_offline(env, replay_buffer, _init_setup_model)

    @property
    def _threads_may_change(self) -> bool:
        # torch.compile guards the compiled step on the thread count: each new count would compile it again.
        return not self.compile_step

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()
        if self.kl_weight is None:
            self.kl_weight = 1.0 / self.policy.latent_dim
        self._reconstruction_weights = reconstruction_weights(self.action_space, self.vae_action_units, self.device)
        self._captured = None
        self._compiled = None
        if self.compile_step:
            check_compilable(self)
        fused = all(opt.defaults.get("fused") for opt in self._optimizers)
        if self.cuda_graph and self.device.type != "cuda":
            warnings.warn(f"BCQ was saved with cuda_graph=True; on {self.device} it trains without it", stacklevel=2)
            self.cuda_graph = False
        if self.cuda_graph:
            if not fused:
                raise ValueError("cuda_graph=True needs fused Adam (the default optimizer_kwargs)")
            if len({self.lr_schedule(progress) for progress in (1.0, 0.5, 0.0)}) > 1:
                raise ValueError("cuda_graph=True needs a constant learning rate: a captured step cannot change it")
        # On a GPU every host read of a loss waits for the device; the check moves to the device when it can.
        self._use_deferred_checks(self._optimizers if self.device.type == "cuda" and fused else None)

    def _policy_arguments(self) -> dict[str, Any]:
        return {"variant": self.variant}

    def _create_aliases(self) -> None:
        self.vae = self.policy.vae
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self.actor_target = self.policy.actor_target
        self.value = self.policy.value
        self.value_target = self.policy.value_target

    @property
    def _optimizer_names(self) -> list[str]:
        return ["vae", "critic", "actor"] + (["value"] if self.value is not None else [])

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [getattr(self, name).optimizer for name in self._optimizer_names]

    def vae_loss(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        The VAE objective of Eq. 13-16 (see :func:`sb3_bcq.common.vae.vae_loss`, which VAE-BC shares).

        :param obs: the mini-batch's observations
        :param actions: their actions, scaled to [-1, 1]
        :return: the loss, its reconstruction term and its KL term
        """
        assert self.kl_weight is not None  # set by _setup_model
        features = self.policy.network_features(obs, self.vae)
        return vae_loss(
            self.vae, features, actions, self.kl_weight, self.vae_reconstruction, self._reconstruction_weights
        )

    def next_state_value(self, next_obs: th.Tensor) -> th.Tensor:
        r"""
        The bootstrap value of s' in the critic's target: :math:`V_{\psi'}(s')` (Section 4.2), or for the later
        variant :math:`\max_i [\lambda \min_j Q_{\theta'_j}(s', a_i) + (1 - \lambda) \max_j Q_{\theta'_j}(s', a_i)]`,
        :math:`a_i = \xi_{\phi'}(s', \tilde a_i)`, :math:`\tilde a_i \sim G_\omega(s')`, i = 1..n.

        :param next_obs: ``(N, *obs_shape)``
        :return: (N, 1), without gradient
        """
        with th.no_grad():
            if self.variant == "value":
                assert self.value_target is not None  # the Algorithm 1 variant builds V_ψ'
                return self.value_target(self.policy.network_features(next_obs, self.value_target))
            assert self.actor_target is not None and self.critic_target is not None  # the later variant's targets
            batch, n = observation_batch(next_obs), self.n_value_samples
            # (N, *obs_shape) -> (N * n, *obs_shape), the n copies of a state adjacent
            states = repeat_states(next_obs, n)
            sampled = self.vae.decode(self.policy.network_features(states, self.vae))
            candidates = self.actor_target(self.policy.network_features(states, self.actor_target), sampled)
            q = th.cat(self.critic_target(states, candidates), dim=1)  # (N * n, 2)
            soft_min = self.min_q_weight * q.min(dim=1).values + (1 - self.min_q_weight) * q.max(dim=1).values
            return soft_min.view(batch, n).max(dim=1, keepdim=True).values

    def critic_loss(self, data: ReplayBufferSamples) -> tuple[th.Tensor, th.Tensor]:
        r"""
        The critic update of Algorithm 1: minimise :math:`(y - Q_\theta(s, a))^2` with
        :math:`y = r + \gamma V_{\psi'}(s')`, and y = r at terminal s' (Eq. 12; a time-limit end is not terminal,
        Appendix D). The later variant regresses both of its critics toward its own y (:meth:`next_state_value`).

        :param data: the mini-batch
        :return: the loss and :math:`Q_\theta(s, a)` of the first critic
        """
        target = data.rewards + (1.0 - data.dones) * self.gamma * self.next_state_value(data.next_observations)
        q_values = self.critic(data.observations, data.actions)
        losses = [F.mse_loss(q, target) for q in q_values]
        return sum(losses[1:], losses[0]), q_values[0]

    def perturbation_loss(self, obs: th.Tensor) -> th.Tensor:
        r"""
        Eq. 10: :math:`\phi = \operatorname{argmax}_\phi \sum Q_\theta(s, a + \xi_\phi(s, a, \Phi))`,
        :math:`a \sim G_\omega(s)`, by the deterministic policy gradient; the loss is its negative mean. Only
        :math:`\phi` is stepped with it.

        :param obs: the mini-batch's observations
        :return: the loss
        """
        with th.no_grad():
            # a ~ G_ω(s), prior latent clipped (Appendix D)
            sampled = self.vae.decode(self.policy.network_features(obs, self.vae))
        actions = self.actor(self.policy.network_features(obs, self.actor), sampled)
        with frozen(self.critic):  # the gradient reaches φ through Q_θ, whose own weight gradients are not needed
            return -self.policy.q_value(obs, actions).mean()

    def value_loss(self, obs: th.Tensor) -> th.Tensor:
        r"""
        Eq. 11: regress :math:`V_\psi(s)` toward :math:`\max_i Q_\theta(s, a_i + \xi_\phi(s, a_i, \Phi))`,
        :math:`a_i \sim G_\omega(s)`, i = 1..n. The n candidates of all states go through the networks in one
        batch of N·n rows (Appendix D).

        :param obs: the states s (or s' with ``value_states="next"``)
        :return: the loss
        """
        assert self.value is not None  # the Algorithm 1 variant builds V_ψ
        batch, n = observation_batch(obs), self.n_value_samples
        with th.no_grad():
            # (N, *obs_shape) -> (N * n, *obs_shape), the n copies of a state adjacent
            states = repeat_states(obs, n)
            sampled = self.vae.decode(self.policy.network_features(states, self.vae))
            candidates = self.actor(self.policy.network_features(states, self.actor), sampled)
            target = self.policy.q_value(states, candidates).view(batch, n).max(dim=1, keepdim=True).values
        return F.mse_loss(self.value(self.policy.network_features(obs, self.value)), target)

    def update_target(self) -> None:
        r"""Algorithm 1's last line: :math:`\psi' \leftarrow \tau \psi + (1 - \tau) \psi'` (the later variant:
        :math:`\theta'_j` and :math:`\phi'` likewise)."""
        if self.variant == "value":
            assert self.value is not None and self.value_target is not None
            self._polyak(self.value, self.value_target, self.tau)
        else:
            assert self.critic_target is not None and self.actor_target is not None
            self._polyak(self.critic, self.critic_target, self.tau)
            self._polyak(self.actor, self.actor_target, self.tau)

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """
        One iteration of Algorithm 1 on a mini-batch, in the algorithm's order: VAE, critic, perturbation model,
        value network, target value network (the later variant: no value network; its targets are the critics'
        and the perturbation model's).

        :param data: the mini-batch
        :return: the iteration's losses by logger name
        """
        vae_loss, reconstruction_loss, kl = self.vae_loss(data.observations, data.actions)
        if self.variant == "value":
            # G_ω and Q_θ share no parameter and Q_θ's target reads V_ψ' alone, not G_ω: the two updates are
            # computed, then applied with one backward pass and one optimizer call (the same updates, less overhead).
            critic_loss, q = self.critic_loss(data)
            self._optimize_jointly(
                [("vae_loss", self.vae.optimizer, vae_loss), ("critic_loss", self.critic.optimizer, critic_loss)]
            )
        else:
            # The later variant's target decodes its candidates with the G_ω just updated: G_ω steps first.
            self._optimize("vae_loss", self.vae.optimizer, vae_loss)
            critic_loss, q = self.critic_loss(data)
            self._optimize("critic_loss", self.critic.optimizer, critic_loss)

        actor_loss = self.perturbation_loss(data.observations)
        self._optimize("actor_loss", self.actor.optimizer, actor_loss)

        losses = {
            "vae_loss": vae_loss,
            "reconstruction_loss": reconstruction_loss,
            "kl_loss": kl,
            "critic_loss": critic_loss,
            "q_mean": q.mean(),
            "actor_loss": actor_loss,
        }
        if self.variant == "value":
            value_states = data.observations if self.value_states == "current" else data.next_observations
            losses["value_loss"] = self.value_loss(value_states)
            assert self.value is not None
            self._optimize("value_loss", self.value.optimizer, losses["value_loss"])

        self.update_target()
        return losses

    def _step_runner(self, dataset: TensorDataset, batch_size: int) -> Callable[[], th.Tensor]:
        """What runs one iteration: the compiled step with ``compile_step``, the captured CUDA graph with
        ``cuda_graph``, else the eager step."""
        if self.compile_step:
            if self._compiled is None:
                self._compiled = CompiledStep(self)
            return self._compiled.runner(dataset, batch_size)
        if self.cuda_graph:
            if self._captured is not None and not self._captured.matches(dataset, batch_size):
                warnings.warn(
                    "BCQ cuda_graph: the dataset's storage or the batch size changed after capture (a growing "
                    "buffer?); training continues without the graph",
                    stacklevel=3,
                )
                self.cuda_graph = False
            elif self._captured is None:
                self._captured = CapturedStep(self._stacked_step, dataset, batch_size, self._optimizers)
            if self.cuda_graph:
                return self._captured
        return super()._step_runner(dataset, batch_size)

    def _excluded_save_params(self) -> list[str]:
        networks = ["vae", "actor", "critic", "value", "value_target", "actor_target", "critic_target", "_captured"]
        networks.append("_compiled")  # compiled again at the first train() after load
        networks.append("_reconstruction_weights")  # rebuilt from the action space at load
        return [*super()._excluded_save_params(), *networks]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", *(f"{name}.optimizer" for name in self._optimizer_names)], []
