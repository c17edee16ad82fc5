"""Shared fixtures and helpers: tiny datasets filled the way SB3 fills its own buffers."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import KVWriter

SMALL_NET = {"net_arch": [32, 32]}


class DumpedRows(KVWriter):
    """An SB3 logger output that keeps each dump's ``train/`` values (floats) as one row."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []

    def write(self, key_values: dict, key_excluded: dict, step: int = 0) -> None:
        self.rows.append({k: float(v) for k, v in key_values.items() if k.startswith("train/")})


def fill_random_buffer(env_id: str, n_steps: int, seed: int = 0, n_envs: int = 1) -> ReplayBuffer:
    """A buffer of uniformly random actions, stored scaled to [-1, 1], time-limit ends marked as timeouts."""
    envs = [gym.make(env_id) for _ in range(n_envs)]
    buffer = ReplayBuffer(
        n_steps * n_envs, envs[0].observation_space, envs[0].action_space, device="cpu", n_envs=n_envs
    )
    rng = np.random.default_rng(seed)
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    low, high = envs[0].action_space.low, envs[0].action_space.high
    for _ in range(n_steps):
        scaled = rng.uniform(-1, 1, size=(n_envs, *envs[0].action_space.shape)).astype(np.float32)
        next_obs, rewards, dones, infos, restart = [], [], [], [], []
        for i, env in enumerate(envs):
            o, r, terminated, truncated, _ = env.step(low + (scaled[i] + 1.0) * 0.5 * (high - low))
            next_obs.append(o)
            rewards.append(r)
            dones.append(terminated or truncated)
            infos.append({"TimeLimit.truncated": truncated and not terminated})
            restart.append(terminated or truncated)
        buffer.add(obs, np.stack(next_obs), scaled, np.array(rewards), np.array(dones), infos)
        obs = np.stack(next_obs)
        for i, env in enumerate(envs):
            if restart[i]:
                obs[i] = env.reset()[0]
    return buffer


def synthetic_buffer(
    observation_space: gym.spaces.Space, action_space: gym.spaces.Space, size: int = 64, seed: int = 0
) -> ReplayBuffer:
    """``size`` transitions of normal observations (each its own next one), random actions, reward 1, no end."""
    buffer = ReplayBuffer(size, observation_space, action_space, device="cpu")
    rng = np.random.default_rng(seed)
    for _ in range(size):
        obs = rng.normal(size=(1, *observation_space.shape)).astype(np.float32)
        if isinstance(action_space, gym.spaces.Discrete):
            action = rng.integers(action_space.n, size=(1, 1))
        else:
            action = rng.uniform(-1, 1, size=(1, *action_space.shape))
        buffer.add(obs, obs, action, np.ones(1), np.zeros(1), [{}])
    return buffer


def copy_rows(source: ReplayBuffer, target: ReplayBuffer, rows: Iterable[int]) -> None:
    """Add rows of a one-env ``source`` to ``target`` with ``add()``, as a collector would, time-limit ends kept."""
    for i in rows:
        target.add(
            source.observations[i],
            source.next_observations[i],
            source.actions[i],
            source.rewards[i],
            source.dones[i],
            [{"TimeLimit.truncated": bool(source.timeouts[i, 0])}],
        )


def make_loss_diverge(model: object, method: str) -> None:
    """Replace ``model.<method>`` (a loss, or a tuple whose first item is the loss) by one whose loss is NaN."""
    original = getattr(model, method)

    def diverging(*args):
        out = original(*args)
        return (out[0] * np.nan, *out[1:]) if isinstance(out, tuple) else out * np.nan

    setattr(model, method, diverging)


def vae_terms_by_hand(
    vae: th.nn.Module, obs: th.Tensor, actions: th.Tensor, reconstruction: str = "mean", max_action: float = 1.0
) -> tuple[th.Tensor, th.Tensor]:
    """
    Eq. 13 and Eq. 14 written out, for checking BCQ's VAE objective: the squared reconstruction error at
    z = μ + σ·ε, over every element (``"mean"``, the author's ``F.mse_loss``) or summed over action dimensions then
    averaged over the batch (``"sum"``), and the batch mean of the KL to N(0, 1) from σ² (not log σ). Draws ε as
    the VAE does: seed torch identically before this and before the call it checks. ``max_action``: the error is
    measured in env units, as the author's code does (``max_action * tanh`` against the env's action), for
    symmetric bounds ±max_action.

    :return: the reconstruction term and the KL term
    """
    mean, log_std = vae.encode(obs, actions)
    z = mean + log_std.exp() * th.randn_like(mean)
    decoded = max_action * vae.decoder(th.cat([obs, z], dim=1))
    actions = max_action * actions
    if reconstruction == "mean":
        reconstruction = th.nn.functional.mse_loss(decoded, actions)
    else:
        reconstruction = ((decoded - actions) ** 2).sum(dim=1).mean()
    sigma2 = log_std.exp() ** 2
    kl = (-0.5 * (1 + th.log(sigma2) - mean**2 - sigma2).sum(dim=1)).mean()
    return reconstruction, kl


@pytest.fixture(scope="session")
def pendulum_buffer_master() -> ReplayBuffer:
    return fill_random_buffer("Pendulum-v1", 450)


@pytest.fixture
def pendulum_buffer(pendulum_buffer_master: ReplayBuffer) -> ReplayBuffer:
    """A fresh copy per test, so no test sees another's changes."""
    import copy

    return copy.deepcopy(pendulum_buffer_master)


@pytest.fixture
def pendulum_env() -> gym.Env:
    return gym.make("Pendulum-v1")


@pytest.fixture(scope="session", autouse=True)
def _sb3_log_folder(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    # SB3's learn() makes a logger folder under the system's temporary directory unless $SB3_LOGDIR names one:
    # keep the suite's inside pytest's own temporary tree, which pytest prunes.
    previous = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if previous is None:
        del os.environ["SB3_LOGDIR"]
    else:
        os.environ["SB3_LOGDIR"] = previous


@pytest.fixture(autouse=True)
def _few_threads() -> None:
    # Tiny networks run fastest on one thread, and the CI machine has two cores for everything.
    th.set_num_threads(1)
