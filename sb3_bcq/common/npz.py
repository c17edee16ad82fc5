"""The pickle-free ``.npz`` format of a replay buffer: arrays plus a JSON header, read with ``allow_pickle=False``.

A file holds the header (``format``, ``version``, sizes, ``pos``/``full``, timeout handling, the dtypes, the kind
of action space and a record of the observation space), the buffer's filled rows of ``actions``, ``rewards``,
``dones`` and ``timeouts``, and its observations: ``observations`` and ``next_observations`` for a flat space (Box,
Discrete, MultiDiscrete, MultiBinary), one array per key (``observations.<key>``, ``next_observations.<key>``) for
a Dict space, which is read back into SB3's ``DictReplayBuffer``. A Box's bounds are arrays too
(``observation_low``/``observation_high``, ``observation_low.<key>`` inside a Dict); the other spaces are in the
header's ``observation_space`` record. Files written before non-Box observations were supported have no such
record and hold a Box: they read as before, and a Box buffer is still written as they were (the record added), so
the format's version is unchanged; an older sb3_bcq refuses the new kinds as lacking arrays.
"""

from __future__ import annotations

import json
import os
import pathlib
import zipfile
import zlib
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.errors import DatasetError
from sb3_bcq.common.files import savez
from sb3_bcq.common.observations import (
    SUPPORTED_OBSERVATIONS,
    buffer_array,
    empty_buffer,
    observation_fields,
    observation_space_problem,
    space_from_record,
    space_record,
)

NPZ_FORMAT = "sb3_bcq.replay_buffer"
NPZ_FORMAT_VERSION = 1
_TRANSITION_FIELDS = ("actions", "rewards", "dones", "timeouts")


def _space_arrays(prefix: str, space: spaces.Space) -> dict[str, np.ndarray]:
    """The arrays that describe a space: an action space's bounds or size, a Box observation's bounds (per key)."""
    if isinstance(space, spaces.Dict):
        arrays = {}
        for key, subspace in space.spaces.items():
            arrays.update({f"{name}.{key}": value for name, value in _space_arrays(prefix, subspace).items()})
        return arrays
    if isinstance(space, spaces.Box):
        return {f"{prefix}_low": np.asarray(space.low), f"{prefix}_high": np.asarray(space.high)}
    if prefix == "action" and isinstance(space, spaces.Discrete):
        return {f"{prefix}_n": np.asarray(space.n), f"{prefix}_start": np.asarray(space.start)}
    return {}  # Discrete, MultiDiscrete, MultiBinary observations: the header's record describes them


def _fields(observation_space: spaces.Space) -> tuple[str, ...]:
    """The per-transition arrays of a file, observations first."""
    return (
        *observation_fields(observation_space, "observations"),
        *observation_fields(observation_space, "next_observations"),
        *_TRANSITION_FIELDS,
    )


def save_npz(buffer: ReplayBuffer, path: str | os.PathLike, extras: dict[str, np.ndarray] | None = None) -> None:
    """
    Write a buffer as a pickle-free ``.npz`` (arrays plus a JSON header), atomically: a temporary file is written
    and renamed, so an interrupted save never leaves a file that looks complete.

    :param buffer: the buffer (a ``ReplayBuffer`` of Box, Discrete, MultiDiscrete or MultiBinary observations, or a
        ``DictReplayBuffer`` of a Dict of them; a Box or Discrete action space)
    :param path: the ``.npz`` path
    :param extras: further per-transition arrays to store beside the buffer's, keyed by name
    """
    problem = observation_space_problem(buffer.observation_space)
    if problem is not None or not isinstance(buffer.action_space, spaces.Box | spaces.Discrete):
        reason = f" (the observation space {buffer.observation_space}: {problem})" if problem else ""
        raise DatasetError(
            f"the .npz format holds buffers of {SUPPORTED_OBSERVATIONS} and a Box or Discrete action space, this one "
            f"has {buffer.observation_space} and {buffer.action_space}{reason}"
        )
    if buffer.optimize_memory_usage:
        raise DatasetError("buffers made with optimize_memory_usage=True cannot be saved as datasets")
    rows = buffer.buffer_size if buffer.full else buffer.pos
    header = {
        "format": NPZ_FORMAT,
        "version": NPZ_FORMAT_VERSION,
        "buffer_size": int(buffer.buffer_size),
        "n_envs": int(buffer.n_envs),
        "pos": int(buffer.pos),
        "full": bool(buffer.full),
        "handle_timeout_termination": bool(buffer.handle_timeout_termination),
        "action_dtype": np.dtype(buffer.action_space.dtype).str,
        "action_space": type(buffer.action_space).__name__,
        "observation_space": space_record(buffer.observation_space),
        "extras": sorted(extras or {}),
    }
    if not isinstance(buffer.observation_space, spaces.Dict):
        header["observation_dtype"] = np.dtype(buffer.observation_space.dtype).str
    arrays: dict[str, Any] = {"header": np.array(json.dumps(header))}
    arrays.update({name: buffer_array(buffer, name)[:rows] for name in _fields(buffer.observation_space)})
    arrays.update(_space_arrays("observation", buffer.observation_space))
    arrays.update(_space_arrays("action", buffer.action_space))
    for name, value in (extras or {}).items():
        arrays[f"extra_{name}"] = np.asarray(value)
    savez(path, **arrays)


def load_npz(path: str | os.PathLike, with_extras: bool = False) -> Any:
    """
    Read a buffer written by :func:`save_npz`, without unpickling anything.

    :param path: the ``.npz`` path
    :param with_extras: also return the extra per-transition arrays
    :return: the buffer (a ``DictReplayBuffer`` for a Dict observation space), or ``(buffer, extras)`` when
        ``with_extras``
    :raises DatasetError: not a ``.npz`` of this format, damaged (truncated, a member that fails its CRC), missing
        arrays, arrays of the wrong shape, an observation space that cannot be rebuilt, or another format version
    """
    path = pathlib.Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        # np.load names neither the file nor the kind: a truncated archive is "File is not a zip file".
        raise DatasetError(
            f"{str(path)!r} is not a readable .npz archive (truncated, or another kind of file: {error})"
        ) from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise DatasetError(f"{str(path)!r} holds a single .npy array, not an sb3_bcq replay buffer (.npz archive)")
    with data:
        try:
            return _read_npz(path, data, with_extras)
        except DatasetError:
            raise
        except (KeyError, ValueError, TypeError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as error:
            raise DatasetError(f"{str(path)!r} is damaged: {type(error).__name__}: {error}") from None


def _npz_header(path: pathlib.Path, data: np.lib.npyio.NpzFile) -> dict[str, Any]:
    if "header" not in data.files:
        raise DatasetError(f"{str(path)!r} is not an sb3_bcq replay buffer file: it has no header array")
    try:
        header = json.loads(str(data["header"]))
    except json.JSONDecodeError as error:
        raise DatasetError(f"{str(path)!r} is damaged: its header is not JSON ({error})") from None
    if not isinstance(header, dict) or header.get("format") != NPZ_FORMAT:
        raise DatasetError(f"{str(path)!r} is not an sb3_bcq replay buffer file")
    if header.get("version") != NPZ_FORMAT_VERSION:
        raise DatasetError(
            f"{str(path)!r} is of format version {header.get('version')!r}; this sb3_bcq reads version "
            f"{NPZ_FORMAT_VERSION} (a file of another sb3_bcq release)"
        )
    keys = ["buffer_size", "n_envs", "pos", "full", "handle_timeout_termination", "action_dtype", "extras"]
    if "observation_space" not in header:  # a file written before non-Box observations: a Box of this dtype
        keys.insert(5, "observation_dtype")
    missing = [key for key in keys if key not in header]
    if missing:
        raise DatasetError(f"{str(path)!r} is damaged: its header lacks {', '.join(missing)}")
    return header


class _MissingArrays(Exception):
    """A Box's bounds are not in the file (the arrays are named by the reader)."""


def _observation_space(path: pathlib.Path, header: dict[str, Any], data: np.lib.npyio.NpzFile) -> spaces.Space:
    """The observation space the file records (a Box of ``observation_dtype`` in a file without a record)."""
    record = header.get("observation_space", {"type": "Box", "dtype": header.get("observation_dtype")})
    missing: list[str] = []

    def bounds(key: str | None) -> tuple[np.ndarray, np.ndarray]:
        names = [f"observation_{end}" + ("" if key is None else f".{key}") for end in ("low", "high")]
        missing.extend(name for name in names if name not in data.files)
        if missing:
            raise _MissingArrays
        return data[names[0]], data[names[1]]

    try:
        space = space_from_record(record, bounds)
    except _MissingArrays:
        raise DatasetError(f"{str(path)!r} is damaged: it lacks the arrays {', '.join(missing)}") from None
    except (KeyError, ValueError, TypeError, AssertionError) as error:
        raise DatasetError(
            f"{str(path)!r} is damaged: its observation space record {record!r} cannot be rebuilt "
            f"({type(error).__name__}: {error})"
        ) from None
    problem = observation_space_problem(space)
    if problem is not None:
        raise DatasetError(f"{str(path)!r} records the observation space {space}, which no dataset holds: {problem}")
    return space


def _check_dtype(path: pathlib.Path, name: str, values: np.ndarray, target: np.ndarray) -> None:
    """Refuse observations that the buffer's dtype would change in kind (fractions cut to Discrete indices...)."""
    if not np.can_cast(values.dtype, target.dtype, "same_kind"):
        raise DatasetError(
            f"{str(path)!r} is damaged: its {name} are of dtype {values.dtype}, its observation space's is "
            f"{target.dtype}"
        )


def _read_npz(path: pathlib.Path, data: np.lib.npyio.NpzFile, with_extras: bool) -> Any:
    header = _npz_header(path, data)
    discrete = header.get("action_space", "Box") == "Discrete"  # files written before Discrete support hold Box
    space_arrays = ("action_n", "action_start") if discrete else ("action_low", "action_high")
    extra_arrays = [f"extra_{name}" for name in header["extras"]]
    obs_space = _observation_space(path, header, data)
    fields = _fields(obs_space)
    missing = [name for name in (*fields, *space_arrays, *extra_arrays) if name not in data.files]
    if missing:
        raise DatasetError(f"{str(path)!r} is damaged: it lacks the arrays {', '.join(missing)}")
    act_space: spaces.Space
    if discrete:
        act_space = spaces.Discrete(
            int(data["action_n"]), start=int(data["action_start"]), dtype=np.dtype(header["action_dtype"])
        )
    else:
        act_space = spaces.Box(data["action_low"], data["action_high"], dtype=np.dtype(header["action_dtype"]))
    buffer = empty_buffer(
        header["buffer_size"] * header["n_envs"],
        obs_space,
        act_space,
        n_envs=header["n_envs"],
        handle_timeout_termination=header["handle_timeout_termination"],
    )
    rows = data["rewards"].shape[0]
    expected_rows = buffer.buffer_size if header["full"] else header["pos"]
    if rows != expected_rows:
        raise DatasetError(f"{str(path)!r} is damaged: it holds {rows} rows, its header says {expected_rows}")
    for name in fields:
        values, target = data[name], buffer_array(buffer, name)
        if values.shape != (rows, *target.shape[1:]):
            raise DatasetError(
                f"{str(path)!r} is damaged: its {name} have shape {values.shape}, expected {(rows, *target.shape[1:])}"
            )
        if name not in _TRANSITION_FIELDS:
            _check_dtype(path, name, values, target)
        target[:rows] = values
    buffer.pos, buffer.full = header["pos"], header["full"]
    extras = {name: data[f"extra_{name}"] for name in header["extras"]}
    return (buffer, extras) if with_extras else buffer
