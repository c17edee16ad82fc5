"""Loading a saved model whatever algorithm saved it: the package's (the one table, :mod:`sb3_bcq.algorithms`) or
SB3's own.

The offline algorithms of the package record their class in the file (``algorithm_class``); SB3's own algorithms
record only their policy class. A file that names no algorithm is matched by its policy class to the algorithms
whose policies include it; when several do (SB3's TD3 policy serves DDPG, TD3 and their offline versions) the name
must be given.
"""

from __future__ import annotations

import difflib
import os
import pathlib
from typing import Any

import torch as th
from stable_baselines3 import A2C, PPO, SAC, TD3
from stable_baselines3 import DQN as SB3DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_bcq.algorithms import algorithms, is_offline
from sb3_bcq.common.model_files import ALGORITHM_KEY, ModelFileError, qualified_name, read_model_data, saved_policy

# SB3's algorithms under rl_zoo3's names, for models SB3 saved (``ddpg`` is already in the package's table).
SB3_ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"td3": TD3, "sac": SAC, "dqn": SB3DQN, "ppo": PPO, "a2c": A2C}


def model_algorithms() -> dict[str, type[BaseAlgorithm]]:
    """:return: every algorithm a model file may come from, by name: the package's table, then SB3's"""
    return {**algorithms(), **SB3_ALGORITHMS}


def algorithm_by_name(name: str) -> type[BaseAlgorithm]:
    """
    :param name: a name of :func:`model_algorithms` (``bcq``, ``offline_ddpg``, ``td3``...)
    :return: its class
    :raises ValueError: for an unknown name, with the closest one and the list
    """
    table = model_algorithms()
    if name in table:
        return table[name]
    close = difflib.get_close_matches(name, table, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown algorithm {name!r}{hint} (known: {', '.join(table)})")


def algorithm_of(path: str | os.PathLike) -> type[BaseAlgorithm]:
    """
    The algorithm that saved a model file, read from the file without unpickling anything.

    :param path: an SB3 ``.zip``
    :return: the algorithm class
    :raises ModelFileError: the file is not an intact SB3 model, or does not tell its algorithm unambiguously
    """
    data = read_model_data(path)
    table = model_algorithms()
    recorded = data.get(ALGORITHM_KEY)
    if isinstance(recorded, str):
        for cls in table.values():
            if qualified_name(cls) == recorded:
                return cls
        raise ModelFileError(f"{str(path)!r} was saved by {recorded}, which is none of {', '.join(table)}")
    policy = saved_policy(data)
    matches = [
        name
        for name, cls in table.items()
        if any(qualified_name(alias) == policy for alias in cls.policy_aliases.values() if isinstance(alias, type))
    ]
    if len(matches) == 1:
        return table[matches[0]]
    known = f"candidates: {', '.join(matches)}" if matches else f"known: {', '.join(table)}"
    raise ModelFileError(
        f"{str(path)!r} does not record its algorithm and its policy ({policy or 'not recorded'}) does not name one: "
        f"give the algorithm's name (--algo; {known})"
    )


def load_model(path: str | os.PathLike, algo: str | None = None, device: th.device | str = "auto") -> BaseAlgorithm:
    """
    Load a model for acting: no env, no dataset, and no replay buffer allocated (an online off-policy algorithm
    would otherwise allocate its ``buffer_size`` rows).

    :param path: an SB3 ``.zip`` saved by any algorithm of :func:`model_algorithms`
    :param algo: the algorithm's name (None: read from the file, :func:`algorithm_of`)
    :param device: torch device
    :return: the model
    """
    cls = algorithm_by_name(algo) if algo is not None else algorithm_of(path)
    extra: dict[str, Any] = {}
    if issubclass(cls, OffPolicyAlgorithm) and not is_offline(cls):
        extra["buffer_size"] = 1
    return cls.load(pathlib.Path(path), device=device, **extra)
