"""What an offline algorithm tells SB3's constructor, what it refuses of it, and the spaces it trains on."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, cast

from gymnasium import spaces
from stable_baselines3.common.type_aliases import GymEnv

from sb3_bcq.common.errors import SpaceError
from sb3_bcq.common.observations import SUPPORTED_OBSERVATIONS, observation_space_problem

# What an algorithm that never collects data tells an SB3 off-policy constructor (OffPolicyAlgorithm, DDPG, TD3,
# SAC all take these): no buffer of its own (the dataset is attached instead), no warm-up, one gradient step per
# time step.
NO_COLLECTION_ARGUMENTS: dict[str, Any] = {"buffer_size": 1, "learning_starts": 0, "train_freq": 1, "gradient_steps": 1}

# What our own algorithms add when they call OffPolicyAlgorithm directly: no state-dependent exploration, any
# action space accepted there (checked by _init_offline with a clearer error), and a VecEnv of any size (training
# never steps it; evaluation callbacks use every env of it, as SB3's off-policy algorithms accept). Passed as
# ``super().__init__(..., **OFFLINE_BASE_ARGUMENTS)``.
OFFLINE_BASE_ARGUMENTS: dict[str, Any] = {
    **NO_COLLECTION_ARGUMENTS,
    "sde_support": False,
    "supported_action_spaces": None,
    "support_multi_env": True,
}


def optional_env(env: GymEnv | str | None) -> GymEnv | str:
    """
    The env as SB3's off-policy constructors are annotated to take it, ``GymEnv | str``. They take None as well
    (``BaseAlgorithm`` does, and SB3's own ``load()`` passes it), which is how an offline model is built from a
    dataset alone; the annotation leaves that out.

    :param env: the env given to an offline algorithm's constructor, or None
    :return: the same object
    """
    return cast("GymEnv | str", env)


# SB3's constructor arguments that only mean something when the algorithm collects its own data, and why. No
# offline algorithm takes them: passing one is refused by name (OfflineAlgorithm.__new__), and the zoo refuses
# them as config keys.
ONLINE_ONLY_ARGUMENTS: dict[str, str] = {
    "buffer_size": "the dataset is the buffer",
    "learning_starts": "only an online algorithm waits before learning",
    "train_freq": "every time step is a gradient step",
    "gradient_steps": "every time step is one gradient step",
    "action_noise": "offline training never explores",
    "replay_buffer_class": "the dataset is the buffer: pass it as replay_buffer=",
    "replay_buffer_kwargs": "the dataset is the buffer: pass it as replay_buffer=",
    "optimize_memory_usage": "the dataset is the buffer, stored as it was given",
    "n_steps": "n-step returns are not computed from a dataset",
    "use_sde": "offline training never explores",
    "sde_sample_freq": "offline training never explores",
    "use_sde_at_warmup": "offline training never explores",
    "exploration_fraction": "offline training never explores",
    "exploration_initial_eps": "offline training never explores",
    "exploration_final_eps": "offline training never explores",
}


def reject_online_arguments(algorithm: str, names: Iterable[str]) -> None:
    """
    Raise for arguments that only mean something when the algorithm collects its own data.

    :param algorithm: the algorithm's name, for the error
    :param names: the arguments given; those of :data:`ONLINE_ONLY_ARGUMENTS` are an error
    """
    given = sorted(set(names) & ONLINE_ONLY_ARGUMENTS.keys())
    if given:
        reasons = "; ".join(f"{name}: {ONLINE_ONLY_ARGUMENTS[name]}" for name in given)
        raise ValueError(
            f"{', '.join(given)} mean nothing offline ({reasons}): {algorithm} trains from a fixed dataset and never "
            "steps the env (one time step is one gradient step); remove them"
        )


# What each kind of action space is called in errors.
_ACTION_SPACE_NAMES = {spaces.Box: "continuous (Box)", spaces.Discrete: "discrete (Discrete)"}


def check_offline_spaces(
    observation_space: spaces.Space,
    action_space: spaces.Space,
    algorithm: str,
    action_space_class: type[spaces.Space] = spaces.Box,
) -> None:
    """
    Raise unless the spaces are the ones the offline algorithm trains on: its kind of action space (a continuous
    Box, whose actions the datasets store scaled to [-1, 1], or a Discrete one, whose actions they store as
    indices) and an observation space that SB3's buffers store and its preprocessing encodes (Box, images
    included; Discrete, MultiDiscrete, MultiBinary; a Dict of those, for ``MultiInputPolicy``).

    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :param algorithm: the algorithm's name, for the error
    :param action_space_class: the kind of action space the algorithm needs (``spaces.Box`` or ``spaces.Discrete``)
    :raises SpaceError: a ValueError (and an AssertionError, as SB3's own space checks) naming the space
    """
    if not isinstance(action_space, action_space_class):
        kind = _ACTION_SPACE_NAMES.get(action_space_class, action_space_class.__name__)
        raise SpaceError(f"{algorithm} needs a {kind} action space, got {action_space}")
    problem = observation_space_problem(observation_space)
    if problem is not None:
        raise SpaceError(
            f"{algorithm} trains on {SUPPORTED_OBSERVATIONS} (a Dict through MultiInputPolicy); the observation "
            f"space {observation_space} is not one: {problem}"
        )
