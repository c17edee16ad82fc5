"""A model's value estimate Q(s, a), whatever its algorithm: at given pairs, or averaged over a buffer's mini-batch."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.buffers import n_transitions

PAPER_VALUE_BATCH = 100  # Appendix C: "Value estimates are averaged over mini-batches of 100"
# Second word of the sampling generators' seeds, so that they never share a stream with an env seeded alike.
VALUE_STREAM = 0x7A1


def q_function(model: BaseAlgorithm) -> Callable[[th.Tensor, th.Tensor], th.Tensor] | None:
    """
    The value estimate Q(s, a) of an algorithm, or None when it has none.

    BCQ and the discretized DQN expose ``policy.q_value`` (for the DQN: the mean over dimensions of the sub-action
    values of the nearest bins); SB3's DDPG, TD3 and SAC (offline or not) the first critic, ``critic.q1_forward``.
    BC and VAE-BC have no value function.

    :param model: the algorithm
    :return: a function of (observations, scaled actions) tensors returning (batch, 1)
    """
    policy = getattr(model, "policy", None)
    if policy is not None and callable(getattr(policy, "q_value", None)):
        return policy.q_value
    critic = getattr(model, "critic", None) or getattr(policy, "critic", None)
    if critic is not None and callable(getattr(critic, "q1_forward", None)):
        return critic.q1_forward
    return None


def q_estimate(model: BaseAlgorithm, obs: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
    """
    Q(s, a) of any algorithm of the package, one value per pair.

    :param model: BCQ, an offline (or online) DDPG/TD3/SAC, or the discretized DQN
    :param obs: observations ``(batch, *obs_shape)``, raw as the buffer stores them
    :param actions: actions scaled to [-1, 1] (batch, action_dim), as the buffer stores them
    :return: (batch,) float64, or None for an algorithm without a value function (BC, VAE-BC)
    """
    function = q_function(model)
    if function is None:
        return None
    device = model.device
    with th.no_grad():
        values = function(
            th.as_tensor(np.asarray(obs, dtype=np.float32), device=device),
            th.as_tensor(np.asarray(actions, dtype=np.float32), device=device),
        )
    return values.detach().cpu().numpy().astype(np.float64).reshape(-1)


def buffer_pairs(buffer: ReplayBuffer, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Transitions of a buffer by their index in its flattened order (row-major, then env column), the order of the
    datasets' simulator states.

    :return: observations, scaled actions and rewards of those transitions
    """
    rows, columns = np.divmod(np.asarray(indices, dtype=np.int64), buffer.n_envs)
    return buffer.observations[rows, columns], buffer.actions[rows, columns], buffer.rewards[rows, columns]


def sample_indices(rng: np.random.Generator, available: int, n: int) -> np.ndarray:
    """``n`` transition indices drawn uniformly (with replacement, as SB3 samples) from the first ``available``."""
    if available <= 0:
        raise ValueError("the buffer holds no transitions to estimate values on")
    return rng.integers(0, available, size=n)


def value_estimate(
    model: BaseAlgorithm,
    buffer: ReplayBuffer,
    rng: np.random.Generator,
    batch_size: int = PAPER_VALUE_BATCH,
    available: int | None = None,
) -> tuple[float, float] | None:
    """
    Appendix C's value estimate: the mean of Q over a mini-batch of buffer pairs.

    :param model: the algorithm
    :param buffer: the buffer it trains on
    :param rng: draws the mini-batch
    :param batch_size: pairs (100)
    :param available: transitions to draw from (None: all the buffer holds)
    :return: (mean, std) of Q over the mini-batch, or None when the algorithm has no value function
    """
    available = n_transitions(buffer) if available is None else available
    obs, actions, _ = buffer_pairs(buffer, sample_indices(rng, available, batch_size))
    values = q_estimate(model, obs, actions)
    return None if values is None else (float(values.mean()), float(values.std()))


__all__ = [
    "PAPER_VALUE_BATCH",
    "VALUE_STREAM",
    "buffer_pairs",
    "q_estimate",
    "q_function",
    "sample_indices",
    "value_estimate",
]
