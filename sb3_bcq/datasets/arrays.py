"""Logged (s, a, r, s') arrays as a dataset, with no env needed: :func:`from_arrays` and ``import-npz``.

``python -m sb3_bcq.datasets import-npz FILE.npz --out DIR`` reads a ``.npz`` of named arrays (never unpickling:
``allow_pickle=False``) and writes a dataset folder; ``BCQ("MlpPolicy", None, replay_buffer=DIR)`` then trains
from it with the spaces the folder records.

The file holds one row per transition of ``observations``, ``actions`` (in the env's units), ``rewards``,
``next_observations`` (the real last observation at an episode's end) and ``terminals``, and optionally
``timeouts`` (time-limit ends, which are not terminal), the bounds of the spaces (``action_low``, ``action_high``,
``observation_low``, ``observation_high``; without the action bounds, those of ``--env``'s env, else the data's own
with a warning) and further per-transition
arrays kept as the dataset's extras (``qpos`` and ``qvel``, the simulator state before each action, make true
values possible).
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_bcq.common.buffers import DatasetError
from sb3_bcq.common.files import check_output
from sb3_bcq.common.transitions import TRANSITION_FIELDS, transitions_buffer
from sb3_bcq.datasets.imported import given_reference_scores, imported_dataset
from sb3_bcq.datasets.io import Dataset, write_dataset

REQUIRED_ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminals")
SPACE_ARRAYS = ("action_low", "action_high", "observation_low", "observation_high")


def from_arrays(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray | None = None,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    env_id: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    extras: dict[str, np.ndarray] | None = None,
    source: str = "from_arrays",
) -> Dataset:
    """
    A dataset from plain numpy arrays, one row per transition, with no env needed. Write it as a folder with
    :func:`~sb3_bcq.datasets.write_dataset` (``write_dataset(out, data.buffer, data.provenance, data.extras)``).

    :param observations: ``(n, *obs_shape)`` s
    :param actions: ``(n, *action_shape)`` a, in the env's units (stored scaled to [-1, 1] from the action space)
    :param rewards: (n,) r
    :param next_observations: ``(n, *obs_shape)`` s' (at an episode's end: its real last observation)
    :param terminals: (n,) 0/1: the episode ended in a terminal state
    :param timeouts: (n,) 0/1: the episode was cut by a time limit, not terminal (None: none was)
    :param observation_space: a Box (None: the data's per-dimension bounds)
    :param action_space: a Box, the bounds the actions are scaled to [-1, 1] from (None: the action space of
        ``env_id``'s env when it names a registered env, else the data's per-dimension bounds, with a warning that
        prints them: a model of an env whose bounds differ refuses the dataset)
    :param env_id: the gymnasium id the data was recorded in, if any (recorded in the provenance and checked
        against the env of every model that trains on it)
    :param ref_min_score: a random policy's average return, for normalised scores (with ``ref_max_score``)
    :param ref_max_score: an expert's average return
    :param extras: further per-transition arrays (``qpos``, ``qvel``: the simulator state before each action)
    :param source: names the data in errors and in the provenance
    :return: the dataset (provenance ``kind: arrays``)
    """
    if action_space is None:
        action_space = _env_action_space(env_id, source)
    buffer = transitions_buffer(
        observations,
        actions,
        rewards,
        next_observations,
        terminals,
        timeouts,
        observation_space,
        action_space,
        source=source,
    )
    extras = {name: np.asarray(values) for name, values in (extras or {}).items()}
    for name, values in extras.items():
        if values.ndim == 0 or len(values) != len(buffer.rewards):
            raise DatasetError(
                f"{source}: extra array {name!r} has {len(values) if values.ndim else 'no'} rows for "
                f"{len(buffer.rewards)} transitions"
            )
    scores = given_reference_scores(ref_min_score, ref_max_score, "given by the user")
    return imported_dataset(buffer, "arrays", source, env_id, extras, scores)


def _env_action_space(env_id: str | None, source: str) -> spaces.Box | None:
    """The action space of ``env_id``'s env, or None when no id is given or it names no registered env."""
    if env_id is None or env_id not in gym.registry:
        return None
    space = gym.make(env_id).action_space
    if not isinstance(space, spaces.Box):
        raise DatasetError(f"{source}: {env_id}'s action space {space} is not a Box")
    return space


def _box(data: Any, prefix: str, where: str) -> spaces.Box | None:
    low, high = f"{prefix}_low", f"{prefix}_high"
    if (low in data.files) != (high in data.files):
        raise DatasetError(f"{where}: give both {low} and {high} or neither")
    if low not in data.files:
        return None
    return spaces.Box(np.asarray(data[low], np.float32), np.asarray(data[high], np.float32), dtype=np.float32)


def read_npz_arrays(path: str | os.PathLike) -> dict[str, Any]:
    """
    The arguments of :func:`from_arrays` from a ``.npz`` of named arrays (see the module's docstring).

    :param path: the file
    :return: ``observations``, ..., ``timeouts``, ``observation_space``, ``action_space``, ``extras``
    :raises DatasetError: not a readable ``.npz``, or a required array missing
    """
    path = pathlib.Path(path)
    where = repr(str(path))
    if not path.is_file():
        raise FileNotFoundError(f"no file at {where}")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise DatasetError(f"{where} is not a readable .npz archive of arrays ({error})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise DatasetError(f"{where} holds a single array, not a .npz archive of named arrays")
    with data:
        missing = [name for name in REQUIRED_ARRAYS if name not in data.files]
        if missing:
            raise DatasetError(
                f"{where} lacks the arrays {', '.join(missing)} (it holds {', '.join(sorted(data.files)) or 'none'}; "
                f"required: {', '.join(REQUIRED_ARRAYS)}, optional: timeouts, {', '.join(SPACE_ARRAYS)})"
            )
        try:
            arrays = {name: data[name] for name in TRANSITION_FIELDS if name in data.files}
            known = {*TRANSITION_FIELDS, *SPACE_ARRAYS}
            extras = {name: data[name] for name in data.files if name not in known}
            action_space, observation_space = _box(data, "action", where), _box(data, "observation", where)
        except (ValueError, zipfile.BadZipFile, OSError, EOFError) as error:
            raise DatasetError(f"{where} is damaged ({type(error).__name__}: {error})") from None
    if observation_space is not None:
        observation_space = spaces.Box(
            observation_space.low, observation_space.high, dtype=arrays["observations"].dtype
        )
    return {**arrays, "observation_space": observation_space, "action_space": action_space, "extras": extras}


def import_npz(
    path: str | os.PathLike,
    out: str | os.PathLike,
    env_id: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    overwrite: bool = False,
) -> pathlib.Path:
    """
    ``python -m sb3_bcq.datasets import-npz``: a ``.npz`` of named arrays written as a dataset folder.

    :param path: the ``.npz``
    :param out: the dataset folder to write (built under a temporary name, renamed into place when complete)
    :param env_id: the env the data was recorded in, if known
    :param ref_min_score: a random policy's average return (normalised scores)
    :param ref_max_score: an expert's average return
    :param overwrite: replace an existing folder
    :return: the folder
    """
    check_output(out, overwrite, folder=True)  # before reading: a refused output costs nothing
    arrays = read_npz_arrays(path)
    data = from_arrays(
        **arrays,
        env_id=env_id,
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        source=str(pathlib.Path(path).resolve()),
    )
    return write_dataset(out, data.buffer, data.provenance, data.extras, overwrite=overwrite)
