"""Dataset folders: SB3's replay-buffer pickle, its pickle-free twin, and the provenance, written atomically.

A dataset folder holds

- ``replay_buffer.pkl``: SB3's ``save_replay_buffer`` format (the name rl_zoo3 uses), so that
  ``model.load_replay_buffer(path)`` and ``BCQ(..., replay_buffer=path)`` read it. **Loading a pickle executes
  code**: only load ``.pkl`` files you made or trust.
- ``replay_buffer.npz``: the same buffer without any pickle (arrays plus a JSON header, read with
  ``allow_pickle=False``; :mod:`sb3_bcq.common.npz`), with the per-transition simulator states as extra arrays.
  Observations of every space SB3's buffers hold go in it (Box, images included, Discrete, MultiDiscrete,
  MultiBinary; a Dict of those as one array per key, read back into a ``DictReplayBuffer``). Use it for data from
  elsewhere; ``BCQ(..., replay_buffer=folder)`` reads this one when both are present.
- ``provenance.json``: where the data came from (env, kind, size, noise, seeds, behavioural model, package
  versions) and the statistics of the complete episodes it contains.
- ``behavioral_model.zip`` (``fixed`` datasets): the DDPG that collected the data.

The folder is built under a temporary sibling name and renamed into place at the end: a killed run leaves no
folder that looks complete. ``provenance.json`` records the SHA-256 of every file, and :func:`load_dataset` checks
them before it reads anything (:func:`verify_dataset`; ``python -m sb3_bcq.datasets verify DIR``).
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import os
import pathlib
import platform
import shutil
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import save_to_pkl

from sb3_bcq.common.buffers import (
    NPZ_NAME,
    PICKLE_NAME,
    PROVENANCE_NAME,
    DatasetError,
    chronological_rows,
    load_npz,
    load_pickle,
    n_transitions,
    read_provenance,
    save_npz,
)
from sb3_bcq.common.files import atomic_path, building, check_output, write_json
from sb3_bcq.datasets.simstate import SimStates

MODEL_NAME = "behavioral_model.zip"
DATASET_FORMAT = "sb3_bcq.dataset"
DATASET_FORMAT_VERSION = 1
SIM_STATE_FIELDS = ("qpos", "qvel", "elapsed_steps")


def package_versions() -> dict[str, str | None]:
    """:return: the versions of the packages that shape the data (None for one that is not installed)"""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("sb3_bcq", "stable_baselines3", "torch", "gymnasium", "mujoco", "numpy"):
        try:
            versions[name] = importlib.metadata.version(name.replace("_", "-"))
        except importlib.metadata.PackageNotFoundError:
            try:
                versions[name] = importlib.metadata.version(name)
            except importlib.metadata.PackageNotFoundError:
                versions[name] = None
    return versions


def file_sha256(path: str | os.PathLike) -> str:
    """:return: the SHA-256 of a file, hex"""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def utc_now() -> str:
    """:return: the current UTC time, ISO 8601"""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def save_pickle(buffer: ReplayBuffer, path: str | os.PathLike) -> None:
    """Write SB3's replay-buffer pickle (what ``save_replay_buffer`` writes) atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        save_to_pkl(handle, buffer)


def episode_statistics(rewards: np.ndarray, dones: np.ndarray, first_episode_complete: bool = True) -> dict[str, Any]:
    """
    Returns and lengths of the complete episodes in chronological transitions (one env column).

    An episode ends at a transition whose ``done`` is set (termination or time limit). Transitions after the last
    end belong to an episode the data cut off: they are left out of the statistics and counted.

    :param rewards: rewards in chronological order, shape (n,)
    :param dones: done flags in the same order
    :param first_episode_complete: whether the data starts at an episode start (False for a buffer that wrapped
        around: its oldest episode lost its beginning and is left out too)
    :return: ``count``, ``mean_return``, ``std_return`` (population std), ``min_return``, ``max_return``,
        ``mean_length``, ``returns``, ``lengths``, ``excluded_transitions``
    """
    rewards = np.asarray(rewards, dtype=np.float64).ravel()
    ends = np.flatnonzero(np.asarray(dones).ravel() > 0.5)
    starts = np.concatenate([[0], ends[:-1] + 1]) if ends.size else np.zeros(0, dtype=np.int64)
    cumulative = np.concatenate([[0.0], np.cumsum(rewards)])
    returns = cumulative[ends + 1] - cumulative[starts]
    lengths = ends + 1 - starts
    if not first_episode_complete and returns.size:
        returns, lengths = returns[1:], lengths[1:]
    excluded = int(rewards.size - lengths.sum())
    count = int(returns.size)
    return {
        "count": count,
        "mean_return": float(returns.mean()) if count else None,
        "std_return": float(returns.std()) if count else None,
        "min_return": float(returns.min()) if count else None,
        "max_return": float(returns.max()) if count else None,
        "mean_length": float(lengths.mean()) if count else None,
        "returns": returns.tolist(),
        "lengths": lengths.tolist(),
        "excluded_transitions": excluded,
    }


def buffer_episode_statistics(buffer: ReplayBuffer, first_episode_complete: bool | None = None) -> dict[str, Any]:
    """
    :func:`episode_statistics` of a replay buffer, over all its env columns: each column is read in chronological
    order (from ``pos`` around to ``pos - 1`` when the buffer is full) and the episodes of all columns pooled.

    :param buffer: the dataset
    :param first_episode_complete: whether the data starts at an episode start in every column (None: unless the
        buffer wrapped around)
    :return: the statistics, plus ``complete_only: True``
    """
    order = chronological_rows(buffer)
    if first_episode_complete is None:
        first_episode_complete = not (buffer.full and buffer.pos != 0)
    returns: list[float] = []
    lengths: list[int] = []
    excluded = 0
    for column in range(buffer.n_envs):
        stats = episode_statistics(buffer.rewards[order, column], buffer.dones[order, column], first_episode_complete)
        returns += stats["returns"]
        lengths += stats["lengths"]
        excluded += stats["excluded_transitions"]
    pooled = np.asarray(returns)
    count = int(pooled.size)
    return {
        "complete_only": True,
        "count": count,
        "mean_return": float(pooled.mean()) if count else None,
        "std_return": float(pooled.std()) if count else None,
        "min_return": float(pooled.min()) if count else None,
        "max_return": float(pooled.max()) if count else None,
        "mean_length": float(np.mean(lengths)) if count else None,
        "excluded_transitions": excluded,
        "returns": returns,
        "lengths": lengths,
    }


def _check_extras(buffer: ReplayBuffer, extras: dict[str, np.ndarray]) -> None:
    size = n_transitions(buffer)
    for name, values in extras.items():
        if np.shape(values)[0] != size:
            raise DatasetError(f"extra array {name!r} has {np.shape(values)[0]} rows for {size} transitions")


def write_dataset(
    folder: str | os.PathLike,
    buffer: ReplayBuffer,
    provenance: dict[str, Any],
    extras: dict[str, np.ndarray] | None = None,
    overwrite: bool = False,
    model_file: str | os.PathLike | None = None,
    first_episode_complete: bool | None = None,
) -> pathlib.Path:
    """
    Write a dataset folder atomically: ``replay_buffer.pkl``, ``replay_buffer.npz`` (with ``extras``),
    ``provenance.json`` and, if given, the behavioural model as ``behavioral_model.zip``.

    The provenance is completed with the format, the size, the statistics of the complete episodes, the package
    versions (unless given), the creation time and the SHA-256 of each file.

    :param folder: the dataset folder
    :param buffer: the transitions (actions scaled to [-1, 1])
    :param provenance: what produced the data (env id, kind, noise, seeds, behavioural model...)
    :param extras: per-transition arrays in the buffer's flattened order (simulator states...)
    :param overwrite: replace an existing folder
    :param model_file: an SB3 ``.zip`` to copy in as the behavioural model
    :param first_episode_complete: whether the transitions start at an episode start, for the statistics (None:
        unless the buffer wrapped around; False for data cut out of a longer run)
    :return: the folder
    """
    extras = dict(extras or {})
    _check_extras(buffer, extras)
    record = {
        "format": DATASET_FORMAT,
        "format_version": DATASET_FORMAT_VERSION,
        **provenance,
        "size": n_transitions(buffer),
        "episodes": buffer_episode_statistics(buffer, first_episode_complete),
    }
    record.setdefault("versions", package_versions())
    record.setdefault("created", utc_now())
    with building(folder, overwrite) as tmp:
        save_pickle(buffer, tmp / PICKLE_NAME)
        save_npz(buffer, tmp / NPZ_NAME, extras=extras)
        files = [PICKLE_NAME, NPZ_NAME]
        if model_file is not None:
            shutil.copyfile(model_file, tmp / MODEL_NAME)
            files.append(MODEL_NAME)
        record["files"] = {name: {"sha256": file_sha256(tmp / name)} for name in files}
        write_json(tmp / PROVENANCE_NAME, record)
    return pathlib.Path(folder)


def load_provenance(folder: str | os.PathLike) -> dict[str, Any]:
    """:return: the provenance of a dataset folder"""
    record = read_provenance(folder)
    if record is None:
        raise FileNotFoundError(f"{str(folder)!r} has no {PROVENANCE_NAME}: not a dataset folder written by sb3_bcq")
    return record


def verify_dataset(folder: str | os.PathLike) -> dict[str, str]:
    """
    Check every file that a dataset folder's ``provenance.json`` records against its SHA-256.

    :param folder: the dataset folder
    :return: per recorded file, ``"ok"``, ``"missing"`` or ``"differs"`` (its SHA-256 is not the recorded one)
    :raises DatasetError: the provenance records no files
    """
    folder = pathlib.Path(folder)
    files = load_provenance(folder).get("files")
    if not isinstance(files, dict) or not files:
        raise DatasetError(f"{str(folder / PROVENANCE_NAME)!r} records no files to verify")
    results = {}
    for name, entry in files.items():
        path = folder / name
        if pathlib.PurePath(name).name != name:
            raise DatasetError(f"{str(folder / PROVENANCE_NAME)!r} records {name!r}, which is not a file of the folder")
        if not path.is_file():
            results[name] = "missing"
        else:
            recorded = entry.get("sha256") if isinstance(entry, dict) else None
            results[name] = "ok" if file_sha256(path) == recorded else "differs"
    return results


def _check_files(folder: pathlib.Path) -> None:
    """Raise unless every file the folder's provenance records is there with its recorded SHA-256."""
    problems = [f"{name} {state}" for name, state in verify_dataset(folder).items() if state != "ok"]
    if problems:
        raise DatasetError(
            f"{str(folder)!r} fails verification against its {PROVENANCE_NAME}: {', '.join(problems)} (a file "
            "changed or damaged since it was written); pass verify=False to load it anyway"
        )


@dataclass
class DatasetResult:
    """
    A dataset folder just written.

    :param path: the dataset folder
    :param provenance: its provenance
    :param model: the behavioural model that collected it (a trained DDPG or the expert; None for ``random``)
    """

    path: pathlib.Path
    provenance: dict[str, Any]
    model: BaseAlgorithm | None = None


@dataclass
class Dataset:
    """
    A dataset folder read back: the buffer, the per-transition extras and the provenance.

    :param buffer: the transitions
    :param provenance: the contents of ``provenance.json`` (empty if the folder has none)
    :param extras: per-transition arrays in the buffer's flattened order
    :param path: the folder
    """

    buffer: ReplayBuffer
    provenance: dict[str, Any]
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    path: pathlib.Path | None = None

    @property
    def sim_states(self) -> SimStates | None:
        """The simulator states before each transition, or None when the env could not be restored."""
        if not all(name in self.extras for name in SIM_STATE_FIELDS):
            return None
        kind = (self.provenance.get("sim_state") or {}).get("kind") or "mujoco"
        return SimStates(kind, self.extras["qpos"], self.extras["qvel"], self.extras["elapsed_steps"])


def load_dataset(folder: str | os.PathLike, allow_pickle: bool = False, verify: bool = True) -> Dataset:
    """
    Read a dataset folder from its pickle-free ``replay_buffer.npz``, after checking every file its provenance
    records against its SHA-256 (:func:`verify_dataset`).

    :param folder: the dataset folder
    :param allow_pickle: fall back to ``replay_buffer.pkl`` when the folder has no ``.npz`` (executes code: only
        for files you trust; with ``verify`` it is unpickled only if it is the file that was written)
    :param verify: check the files first, and refuse the folder if one differs or is missing (False: skip it, e.g.
        for very large files)
    :return: the dataset
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{str(folder)!r} is not a dataset folder")
    provenance = load_provenance(folder) if (folder / PROVENANCE_NAME).is_file() else {}
    if verify and provenance.get("files"):
        _check_files(folder)
    if (folder / NPZ_NAME).is_file():
        buffer, extras = load_npz(folder / NPZ_NAME, with_extras=True)
        return Dataset(buffer, provenance, extras, folder)
    if allow_pickle and (folder / PICKLE_NAME).is_file():
        return Dataset(load_pickle(folder / PICKLE_NAME), provenance, {}, folder)
    hint = (
        f" (it has {PICKLE_NAME}: pass allow_pickle=True if you trust it)" if (folder / PICKLE_NAME).is_file() else ""
    )
    raise FileNotFoundError(f"{str(folder)!r} has no {NPZ_NAME}{hint}")


def load_sim_states(folder: str | os.PathLike) -> SimStates | None:
    """
    :param folder: a dataset folder
    :return: the simulator state before each transition (buffer order), or None when the env is not restorable
    """
    return load_dataset(folder).sim_states


def convert(
    source: str | os.PathLike, destination: str | os.PathLike | None = None, overwrite: bool = False
) -> pathlib.Path:
    """
    Convert between SB3's replay-buffer pickle and the pickle-free ``.npz``, losslessly for the buffer (every
    array, ``pos``, ``full``, sizes, spaces, timeout handling). A ``.npz``'s extra arrays have no place in the
    pickle and are dropped (a dataset folder keeps them in its ``.npz``).

    Reading a ``.pkl`` executes code: convert only pickles you trust; the ``.npz`` side reads nothing but arrays.

    :param source: a ``.pkl`` or ``.npz`` file, or a dataset folder holding one of the two
    :param destination: the file to write (``.npz`` or ``.pkl``, the other format); None: beside the source with
        the other suffix (for a folder: the twin it lacks)
    :param overwrite: replace an existing destination
    :return: the written file
    """
    source = pathlib.Path(source)
    if source.is_dir():
        if destination is not None:
            raise ValueError("convert a dataset folder in place (destination=None): it gains the format it lacks")
        has_npz, has_pkl = (source / NPZ_NAME).is_file(), (source / PICKLE_NAME).is_file()
        if has_npz == has_pkl:
            raise ValueError(
                f"{str(source)!r} holds {'both' if has_npz else 'neither'} of {NPZ_NAME} and {PICKLE_NAME}: "
                "nothing to convert"
            )
        return convert(source / (NPZ_NAME if has_npz else PICKLE_NAME), None, overwrite)
    if not source.is_file():
        raise FileNotFoundError(f"no file at {str(source)!r}")
    if source.suffix not in (".pkl", ".npz"):
        raise ValueError(f"{str(source)!r}: expected a .pkl or .npz file")
    target = (
        pathlib.Path(destination)
        if destination is not None
        else source.with_suffix(".npz" if source.suffix == ".pkl" else ".pkl")
    )
    if target.suffix not in (".pkl", ".npz") or target.suffix == source.suffix:
        raise ValueError(
            f"convert {source.suffix} to the other format: the destination {str(target)!r} must end in "
            f"{'.npz' if source.suffix == '.pkl' else '.pkl'}"
        )
    check_output(target, overwrite, folder=False)
    target.parent.mkdir(parents=True, exist_ok=True)
    if source.suffix == ".pkl":
        save_npz(load_pickle(source), target)
    else:
        save_pickle(load_npz(source), target)
    return target


# The public names a caller needs to read, write and convert dataset folders.
__all__ = [
    "MODEL_NAME",
    "NPZ_NAME",
    "PICKLE_NAME",
    "PROVENANCE_NAME",
    "Dataset",
    "DatasetResult",
    "buffer_episode_statistics",
    "check_output",
    "convert",
    "episode_statistics",
    "file_sha256",
    "load_dataset",
    "load_provenance",
    "load_sim_states",
    "package_versions",
    "verify_dataset",
    "write_dataset",
    "write_json",
]
