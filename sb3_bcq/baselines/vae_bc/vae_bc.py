"""The paper's VAE behavioral cloning baseline, VAE-BC (Section 5, Appendix D): BCQ's generative model G_ω
trained alone, offline, exactly as inside BCQ.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import torch as th
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples, Schedule

from sb3_bcq.baselines.vae_bc.policies import MlpPolicy, VAEBCPolicy
from sb3_bcq.bcq.policies import VAE
from sb3_bcq.common.buffers import DatasetSource
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env
from sb3_bcq.common.vae import check_vae_weights, reconstruction_weights, vae_loss


class VAEBC(OfflineAlgorithm, OffPolicyAlgorithm):
    r"""
    VAE-BC, the baseline of Appendix D of Fujimoto, Meger & Precup (ICML 2019): "implemented and trained exactly as
    :math:`G_\omega` defined for BCQ" — BCQ's VAE, trained on the dataset's (s, a) pairs by the loss BCQ uses
    (Eq. 13-16, :func:`sb3_bcq.common.vae.vae_loss`) with the same defaults, acting with the decoder at a clipped
    prior latent (z = 0 when deterministic, see :class:`~sb3_bcq.baselines.vae_bc.policies.VAEBCPolicy`). Rewards,
    next states and terminals are not used. ``learn(n)`` runs n gradient steps.

    :param policy: the policy (``"MlpPolicy"`` or a :class:`~sb3_bcq.baselines.vae_bc.policies.VAEBCPolicy`
        subclass)
    :param env: the env (or its id) the policy acts in; used for its spaces and by evaluation callbacks, never
        stepped by training. May be None when ``replay_buffer`` is given: the spaces are then the buffer's.
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer`` (actions scaled to [-1, 1]), the path of one saved
        with ``save_replay_buffer``, a pickle-free ``.npz``, or a dataset folder. Never modified.
    :param learning_rate: Adam learning rate (1e-3, Table 1); a schedule is accepted
    :param batch_size: mini-batch size (100, Table 1)
    :param kl_weight: λ of Eq. 15, the weight of the KL term (None: 1/J with J the latent dimension, Appendix D)
    :param vae_reconstruction: the squared reconstruction error averaged (``"mean"``, the author's code) or summed
        (``"sum"``) over action dimensions, as BCQ's (:func:`sb3_bcq.common.vae.vae_loss`)
    :param vae_action_units: the units of the VAE's squared reconstruction error: ``"env"`` (the author's code,
        which reconstructs actions in the env's units: each dimension's error weighed by its squared half-range,
        4x on Pendulum's ±2, 1 on ±1 bounds) or ``"scaled"`` (in [-1, 1], this package's default before 0.2)
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the policy: ``net_arch`` (400-300), ``latent_dim`` (J = 2 × action
        dimension), ``latent_clip`` (0.5), ``vae_weight_decay`` (0), see
        :class:`~sb3_bcq.baselines.vae_bc.policies.VAEBCPolicy`
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy, the mini-batch sampler and the env's action space
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    # Appendix D's VAE-BC samples its latent when acting, as BCQ does (deterministic=True decodes z = 0).
    paper_deterministic: ClassVar[bool] = False
    action_space: spaces.Box
    policy: VAEBCPolicy
    vae: VAE

    def __init__(
        self,
        policy: str | type[VAEBCPolicy],
        env: GymEnv | str | None,
        replay_buffer: DatasetSource | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 100,
        kl_weight: float | None = None,
        vae_reconstruction: Literal["mean", "sum"] = "mean",
        vae_action_units: Literal["env", "scaled"] = "env",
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
        check_vae_weights(kl_weight, vae_reconstruction, vae_action_units)
        self.kl_weight = kl_weight
        self.vae_reconstruction = vae_reconstruction
        self.vae_action_units = vae_action_units
        self._init_offline(env, replay_buffer, _init_setup_model)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()
        if self.kl_weight is None:
            self.kl_weight = 1.0 / self.policy.latent_dim
        self._reconstruction_weights = reconstruction_weights(self.action_space, self.vae_action_units, self.device)

    def _create_aliases(self) -> None:
        self.vae = self.policy.vae

    def vae_loss(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        BCQ's VAE objective, Eq. 13-16 (:func:`sb3_bcq.common.vae.vae_loss`), on the flattened observations.

        :param obs: the mini-batch's observations
        :param actions: their actions, scaled to [-1, 1]
        :return: the loss, its reconstruction term and its KL term
        """
        assert self.kl_weight is not None
        return vae_loss(
            self.vae,
            self.policy.features(obs),
            actions,
            self.kl_weight,
            self.vae_reconstruction,
            self._reconstruction_weights,
        )

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.vae.optimizer]

    def _train_step(self, data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """One VAE update on a mini-batch (Algorithm 1's VAE step alone)."""
        loss, reconstruction_loss, kl = self.vae_loss(data.observations, data.actions)
        self._optimize("vae_loss", self.vae.optimizer, loss)
        return {"vae_loss": loss, "reconstruction_loss": reconstruction_loss, "kl_loss": kl}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_reconstruction_weights", "vae"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "vae.optimizer"], []
