"""The env side of the package: the evaluation env, and SB3's action scaling between [-1, 1] and the env's units."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv


class MuJoCoWarning(UserWarning):
    """A warning of the MuJoCo simulator (an unstable simulation, a deprecated model attribute)."""


def _forward_mujoco_warnings() -> None:
    # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory unless a handler is set: the package
    # says each one once, as a Python warning, and leaves a handler that someone else set alone.
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(lambda message: warnings.warn(message.strip(), MuJoCoWarning, stacklevel=2))


_forward_mujoco_warnings()


def make_eval_env(env_id: str) -> DummyVecEnv:
    """
    The env every evaluation runs in (SB3's ``evaluate_policy`` and ``EvalCallback`` read episode returns from a
    ``Monitor``): one Monitor-wrapped ``gym.make(env_id)`` in a ``DummyVecEnv``.

    :param env_id: gymnasium id
    :return: the evaluation env, not yet seeded
    """
    return DummyVecEnv([lambda: Monitor(gym.make(env_id))])


def box_action_space(env: gym.Env) -> spaces.Box:
    """
    :param env: an env whose actions are scaled to and from [-1, 1] (:func:`scale_action`, :func:`unscale_action`)
    :return: its action space
    :raises TypeError: when that is not a Box, which has no bounds to scale with
    """
    space = env.action_space
    if not isinstance(space, spaces.Box):
        raise TypeError(f"actions are scaled to [-1, 1] from a Box action space's bounds, got {space}")
    return space


def unscale_action(space: spaces.Box, scaled: np.ndarray) -> np.ndarray:
    """
    [-1, 1] -> [low, high], SB3's ``policy.unscale_action`` with the same arithmetic: how a buffer's stored
    action becomes the action the env was given.

    :param space: the env's Box action space
    :param scaled: actions in SB3's scaled range, any leading shape
    :return: the actions in the env's units, of the space's dtype
    """
    scaled = np.asarray(scaled)
    return (space.low + 0.5 * (scaled + 1.0) * (space.high - space.low)).astype(space.dtype)


def scale_action(space: spaces.Box, action: np.ndarray) -> np.ndarray:
    """
    [low, high] -> [-1, 1], SB3's ``policy.scale_action``: how an action in the env's units is stored in a buffer.

    :param space: the env's Box action space
    :param action: actions in the env's units, any leading shape
    :return: the scaled actions, float32 (the dtype of SB3's buffers and policies)
    """
    action = np.asarray(action)
    return (2.0 * ((action - space.low) / (space.high - space.low)) - 1.0).astype(np.float32)
