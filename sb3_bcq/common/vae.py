"""The objective of BCQ's generative model G_ω (Appendix D, Eq. 13-16), shared by BCQ and VAE-BC.

VAE-BC is "implemented and trained exactly as G_ω defined for BCQ" (Appendix D): both call :func:`vae_loss`, so
the two cannot drift apart.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

RECONSTRUCTIONS = ("mean", "sum")
"""How the squared reconstruction error is reduced over action dimensions (see :func:`vae_loss`)."""
ACTION_UNITS = ("env", "scaled")
"""The units the squared reconstruction error is measured in (see :func:`reconstruction_weights`)."""


def check_vae_weights(kl_weight: float | None, reconstruction: str, action_units: str = "env") -> None:
    """
    Raise for a VAE objective that :func:`vae_loss` cannot mean.

    :param kl_weight: λ (None: 1/J, resolved once the latent dimension is known)
    :param reconstruction: ``"mean"`` or ``"sum"``
    :param action_units: ``"env"`` or ``"scaled"`` (:func:`reconstruction_weights`)
    """
    if action_units not in ACTION_UNITS:
        raise ValueError(f"the VAE's action units must be one of {ACTION_UNITS}, got {action_units!r}")
    if kl_weight is not None and kl_weight < 0:
        raise ValueError(f"kl_weight must be non-negative, got {kl_weight}")
    if reconstruction not in RECONSTRUCTIONS:
        raise ValueError(f"the VAE reconstruction must be one of {RECONSTRUCTIONS}, got {reconstruction!r}")


def reconstruction_weights(action_space: spaces.Box, units: str, device: th.device) -> th.Tensor | None:
    """
    The weight of each action dimension's squared reconstruction error. The datasets store actions scaled to
    [-1, 1]; the author's code (sfujim/BCQ at 115f77d) reconstructs them in the env's units (its decoder outputs
    ``max_action * tanh``), so its squared error is ours times the squared half-range ((high - low) / 2)², and its
    KL weighs that much less against it: 4x on Pendulum (bounds ±2), the same on Hopper (±1).

    :param action_space: the env's action space
    :param units: ``"env"`` (the author's: the squared half-range of each dimension) or ``"scaled"`` (in [-1, 1])
    :param device: where the weights live
    :return: (action_dim,) weights, or None where every weight is 1 (``"scaled"``, or bounds of ±1)
    """
    check_vae_weights(None, RECONSTRUCTIONS[0], units)
    half_range = (action_space.high.astype(np.float64) - action_space.low.astype(np.float64)) / 2.0
    if units == "scaled" or np.all(half_range == 1.0):
        return None
    return th.as_tensor(half_range**2, dtype=th.float32, device=device)


def vae_loss(
    vae: nn.Module,
    obs: th.Tensor,
    actions: th.Tensor,
    kl_weight: float,
    reconstruction: Literal["mean", "sum"] = "mean",
    weights: th.Tensor | None = None,
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The VAE objective, Eq. 13-16 (Eq. 8 with the KL weighted by λ):
    L = (D(s, z) - a)² + λ D_KL(N(μ, σ) ‖ N(0, 1)),  z = μ + σ·ε,
    D_KL = -½ Σ_j (1 + log σ_j² - μ_j² - σ_j²), averaged over the mini-batch.

    Appendix D calls the first term "the mean squared error of the reconstruction"; the author's code for this
    variant (sfujim/BCQ at 115f77d, ``F.mse_loss(recon, action)`` plus ``-0.5 * (...).mean()``) averages it over
    the A action dimensions and averages the KL over the J latent dimensions, which is Eq. 16's sum weighted by
    λ = 1/J. ``reconstruction`` says how the squared error is reduced over action dimensions:

    - ``"mean"`` (the author's, the default): L = (1/A) Σ_i (D_i - a_i)² + λ D_KL, so the summed KL weighs
      λ·A = A/J against the summed squared error (1/2 at the default J = 2A);
    - ``"sum"``: L = Σ_i (D_i - a_i)² + λ D_KL, a weight of λ = 1/J against it (1/(2A) at J = 2A: A times weaker
      than the author's; the two agree only for one action dimension).

    :param vae: a :class:`~sb3_bcq.bcq.policies.VAE` (called as ``vae(obs, actions)`` -> reconstruction, μ, log σ)
    :param obs: (flattened) observations (batch, features_dim)
    :param actions: the dataset's actions, scaled to [-1, 1] (batch, action_dim); with ``weights`` the error is
        measured in the env's units
    :param kl_weight: λ of Eq. 15 (1/J in the paper; checked by the algorithms at construction,
        :func:`check_vae_weights`)
    :param reconstruction: ``"mean"`` or ``"sum"`` over action dimensions, as above
    :param weights: each action dimension's weight of the squared error (:func:`reconstruction_weights`: the
        author's env units); None: 1
    :return: the loss, its reconstruction term and its KL term (Eq. 16's sum over latent dimensions)
    """
    decoded, mean, log_std = vae(obs, actions)
    squared_error = (decoded - actions).pow(2)
    if weights is not None:
        squared_error = squared_error * weights
    if reconstruction == "mean":
        per_sample = squared_error.mean(dim=1)
    elif reconstruction == "sum":
        per_sample = squared_error.sum(dim=1)
    else:
        check_vae_weights(kl_weight, reconstruction)  # raises, naming the accepted reductions
    reconstruction_loss = per_sample.mean()  # Eq. 13
    kl = -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp()).sum(dim=1).mean()  # Eq. 14, 16
    return reconstruction_loss + kl_weight * kl, reconstruction_loss, kl  # Eq. 15
