"""The package's algorithms by name: the one table that every name is resolved through.

The zoo front end (``python -m sb3_bcq.train --algo NAME``, rl_zoo3's ``ALGOS``), the concurrent run's command line
(``python -m sb3_bcq.datasets concurrent --learners NAME,...``) and the experiment grids (``algorithms:`` of a grid
file) all read this table, so that a name means one thing everywhere: ``ddpg`` is the online behavioural DDPG,
``offline_ddpg`` the same DDPG trained from a fixed dataset.
"""

from __future__ import annotations

import difflib
from typing import TypeGuard

from stable_baselines3 import DDPG
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_bcq import baselines
from sb3_bcq.bcq import BCQ
from sb3_bcq.common.offline import OfflineAlgorithm
from sb3_bcq.discrete_bcq import DiscreteBCQ

# name -> class of sb3_bcq.baselines
BASELINES = {
    "offline_ddpg": "OfflineDDPG",
    "offline_td3": "OfflineTD3",
    "offline_sac": "OfflineSAC",
    "dqn_discretized": "DiscretizedDQN",
    "bc": "BC",
    "vae_bc": "VAEBC",
    "offline_dqn": "OfflineDQN",
    "discrete_bc": "DiscreteBC",
}


def algorithms() -> dict[str, type[BaseAlgorithm]]:
    """
    The package's algorithms by name: ``bcq``, ``discrete_bcq``, ``ddpg`` (the behavioural DDPG, online: SB3's own
    ``DDPG``, whose paper configuration is ``zoo_configs/ddpg.yml``) and the offline baselines of
    :mod:`sb3_bcq.baselines` (``offline_dqn`` and ``discrete_bc`` for Discrete action spaces).

    :return: a new dict, name -> algorithm class
    """
    table: dict[str, type[BaseAlgorithm]] = {"bcq": BCQ, "discrete_bcq": DiscreteBCQ, "ddpg": DDPG}
    return {**table, **{name: getattr(baselines, attribute) for name, attribute in BASELINES.items()}}


def is_offline(algo_class: type) -> TypeGuard[type[OfflineAlgorithm]]:
    """Whether the algorithm trains from a fixed dataset (and counts gradient steps as time steps)."""
    return isinstance(algo_class, type) and issubclass(algo_class, OfflineAlgorithm)


def offline_algorithms() -> dict[str, type[OfflineAlgorithm]]:
    """:return: the offline algorithms of :func:`algorithms`, by name"""
    return {name: cls for name, cls in algorithms().items() if is_offline(cls)}


def offline_algorithm(name: str) -> type[OfflineAlgorithm]:
    """
    :param name: an offline algorithm's name in :func:`algorithms`
    :return: its class
    :raises ValueError: for another name, with the closest offline name and the list of them
    """
    table = offline_algorithms()
    if name in table:
        return table[name]
    close = difflib.get_close_matches(name, table, n=1)
    what = "an online algorithm" if name in algorithms() else "unknown"
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"{name!r} is {what}, not an offline algorithm{hint} (offline: {', '.join(sorted(table))})")
