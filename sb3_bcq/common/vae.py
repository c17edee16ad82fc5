"""The objective of BCQ's generative model G_ω (Appendix D, Eq. 13-16), shared by BCQ and VAE-BC.

VAE-BC is "implemented and trained exactly as G_ω defined for BCQ" (Appendix D): both call :func:`vae_loss`, so
the two cannot drift apart.
"""

from __future__ import annotations

import torch as th
from torch import nn


def vae_loss(
    vae: nn.Module, obs: th.Tensor, actions: th.Tensor, kl_weight: float
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The VAE objective, Eq. 13-16 (Eq. 8 with the KL weighted by λ):
    L = Σ (D(s, z) - a)² + λ D_KL(N(μ, σ) ‖ N(0, 1)),  z = μ + σ·ε,
    D_KL = -½ Σ_j (1 + log σ_j² - μ_j² - σ_j²).
    Squared errors and KL are summed over dimensions and averaged over the mini-batch (Adam is insensitive to
    that constant); the author's code averages over dimensions too and weighs the KL by 0.5 instead of 1/J.

    :param vae: a :class:`~sb3_bcq.bcq.policies.VAE` (called as ``vae(obs, actions)`` -> reconstruction, μ, log σ)
    :param obs: (flattened) observations (batch, features_dim)
    :param actions: the dataset's actions, scaled to [-1, 1] (batch, action_dim)
    :param kl_weight: λ of Eq. 15 (1/J in the paper)
    :return: the loss, its reconstruction term and its KL term
    """
    reconstruction, mean, log_std = vae(obs, actions)
    reconstruction_loss = (reconstruction - actions).pow(2).sum(dim=1).mean()  # Eq. 13
    kl = -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp()).sum(dim=1).mean()  # Eq. 14, 16
    return reconstruction_loss + kl_weight * kl, reconstruction_loss, kl  # Eq. 15
