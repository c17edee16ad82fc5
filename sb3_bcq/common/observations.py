"""The observation spaces a dataset may have, as SB3's buffers and preprocessing take them.

SB3's buffers store an observation raw, as an array of its space's dtype and of ``get_obs_shape``'s shape (a
Discrete observation is one value, shape (1,)); SB3's policies turn the raw values into network inputs
(``preprocess_obs``: images divided by 255, Discrete and MultiDiscrete one-hot encoded, MultiBinary as floats). A
Dict space (SB3's ``DictReplayBuffer``, ``MultiInputPolicy``) holds one such observation per key. What is refused
here is what neither can hold: Tuple, Sequence, Graph, Text spaces, a Dict inside a Dict, Discrete values that do
not start at 0 (``preprocess_obs`` one-hot encodes a value v as index v), MultiDiscrete of more than one axis.

This module names each observation array of a buffer by its *field*: ``observations`` for a flat space,
``observations.<key>`` for a key of a Dict space (the names of the arrays in the ``.npz`` format too).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import get_obs_shape

# The flat kinds of observation space SB3's buffers and preprocessing hold (a Dict holds them by key).
FLAT_OBSERVATION_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)
SUPPORTED_OBSERVATIONS = (
    "Box (uint8 images included), Discrete, MultiDiscrete or MultiBinary observations, or a Dict of those"
)


def _flat_problem(space: spaces.Space) -> str | None:
    if isinstance(space, spaces.Dict):
        return "a Dict inside a Dict (SB3's DictReplayBuffer and MultiInputPolicy take one level of keys)"
    if not isinstance(space, FLAT_OBSERVATION_SPACES):
        return f"{type(space).__name__} spaces have no place in SB3's buffers"
    if isinstance(space, spaces.Discrete) and int(space.start) != 0:
        return f"its values start at {int(space.start)}, and SB3's preprocessing one-hot encodes a value v as index v"
    if isinstance(space, spaces.MultiDiscrete):
        if space.nvec.ndim != 1:
            return f"its nvec has shape {space.nvec.shape}; SB3's buffers and preprocessing take one axis"
        if np.any(space.start != 0):
            return "its values do not start at 0, and SB3's preprocessing one-hot encodes a value v as index v"
    if isinstance(space, spaces.Box) and not (
        np.issubdtype(space.dtype, np.number) or np.issubdtype(space.dtype, np.bool_)
    ):
        return f"its dtype {space.dtype} is not numeric"
    return None


def observation_space_problem(space: spaces.Space) -> str | None:
    """
    :param space: an observation space
    :return: why a dataset cannot hold observations of this space, or None when it can
    """
    if not isinstance(space, spaces.Dict):
        return _flat_problem(space)
    if not space.spaces:
        return "a Dict without keys"
    for key, subspace in space.spaces.items():
        if not isinstance(key, str) or not key:
            return f"its key {key!r} is not a non-empty string (each key names the arrays of a dataset)"
        problem = _flat_problem(subspace)
        if problem is not None:
            return f"its key {key!r} is {subspace}: {problem}"
    return None


def observation_fields(space: spaces.Space, prefix: str = "observations") -> dict[str, spaces.Space]:
    """
    :param space: a supported observation space
    :param prefix: ``observations`` or ``next_observations``
    :return: the space of each observation array, by field (``observations``, or ``observations.<key>`` per key)
    """
    if isinstance(space, spaces.Dict):
        return {f"{prefix}.{key}": subspace for key, subspace in space.spaces.items()}
    return {prefix: space}


def field_key(field: str) -> str | None:
    """:return: the Dict key a field names (``observations.<key>``), or None for a flat space's array"""
    return field.split(".", 1)[1] if "." in field else None


def buffer_array(buffer: Any, field: str) -> np.ndarray:
    """:return: a buffer's array of a field (``observations.<key>`` is ``buffer.observations[key]``)"""
    name, _, key = field.partition(".")
    values = getattr(buffer, name)
    return values[key] if key else values


def buffer_shape(space: spaces.Space) -> tuple[int, ...]:
    """:return: the shape SB3's buffers store one observation of a flat space in (``get_obs_shape``)"""
    shape = get_obs_shape(space)
    assert not isinstance(shape, dict), "a flat space, not a Dict"  # a Dict's is a shape per key
    return tuple(shape)


def empty_buffer(
    size: int, observation_space: spaces.Space, action_space: spaces.Space, n_envs: int = 1, **kwargs: Any
) -> ReplayBuffer:
    """
    An empty SB3 buffer on the CPU for these spaces: a ``DictReplayBuffer`` for a Dict observation space, a
    ``ReplayBuffer`` otherwise.

    :param size: the buffer's ``buffer_size`` (SB3's: transitions over all env columns)
    :param observation_space: the observation space
    :param action_space: the action space
    :param n_envs: env columns
    :param kwargs: SB3's other buffer arguments (``handle_timeout_termination``)
    :return: the buffer
    """
    if isinstance(observation_space, spaces.Dict):
        return DictReplayBuffer(size, observation_space, action_space, device="cpu", n_envs=n_envs, **kwargs)
    return ReplayBuffer(size, observation_space, action_space, device="cpu", n_envs=n_envs, **kwargs)


def observation_range_problem(field: str, values: np.ndarray, space: spaces.Space) -> str | None:
    """
    What is wrong with an observation array's values for its space: not whole numbers in range for Discrete and
    MultiDiscrete (SB3 one-hot encodes them), not 0/1 for MultiBinary; a Box takes any value (non-finite values
    are the finiteness checks' to find).

    :param field: the array's name (``observations``, ``next_observations.<key>``...), for the message
    :param values: (n, *buffer_shape) values
    :param space: the flat space of the array
    :return: ``"<field> hold <count> values outside <space> ..."``, or None when every value fits
    """
    if isinstance(space, spaces.Box) or values.size == 0:
        return None
    fractional = values != np.round(values) if np.issubdtype(values.dtype, np.floating) else False
    if isinstance(space, spaces.Discrete):
        bad = (values < 0) | (values >= int(space.n)) | fractional
        rule = f"whole numbers in [0, {int(space.n)})"
    elif isinstance(space, spaces.MultiDiscrete):
        nvec = np.asarray(space.nvec).reshape(-1)
        bad = (values < 0) | (values >= nvec) | fractional
        rule = f"whole numbers in [0, nvec) per column, nvec={nvec.tolist()}"
    else:
        bad = (values != 0) & (values != 1)
        rule = "0 or 1"
    count = int(np.count_nonzero(bad))
    if not count:
        return None
    return (
        f"{field} hold {count} values outside {space}, whose values are {rule} (SB3's preprocessing encodes them as "
        f"they are stored): they range over [{float(values.min()):g}, {float(values.max()):g}]"
    )


def space_record(space: spaces.Space) -> dict[str, Any]:
    """
    A JSON description of a supported observation space; a Box's bounds are left out (they are arrays, stored
    beside the record by the ``.npz`` format).

    :param space: the space
    :return: ``{"type": ..., ...}``; a Dict's is ``{"type": "Dict", "keys": {key: record}}``
    """
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "keys": {key: space_record(sub) for key, sub in space.spaces.items()}}
    record: dict[str, Any] = {"type": type(space).__name__, "dtype": np.dtype(space.dtype).str}
    if isinstance(space, spaces.Box):
        record["shape"] = list(space.shape)
    elif isinstance(space, spaces.Discrete):
        record.update(n=int(space.n), start=int(space.start))
    elif isinstance(space, spaces.MultiDiscrete):
        record.update(nvec=np.asarray(space.nvec).tolist(), start=np.asarray(space.start).tolist())
    elif isinstance(space, spaces.MultiBinary):
        record["n"] = np.asarray(space.n).tolist()
    return record


def space_from_record(record: Any, bounds: Any) -> spaces.Space:
    """
    The space :func:`space_record` described.

    :param record: the description
    :param bounds: ``bounds(key) -> (low, high)``, the bounds of the Box at a Dict key (None for a flat space)
    :return: the space
    :raises ValueError, KeyError, TypeError: a damaged description
    """
    return _space_from_record(record, bounds, None)


def _space_from_record(record: Any, bounds: Any, key: str | None) -> spaces.Space:
    if not isinstance(record, dict):
        raise TypeError(f"an observation space record must be a mapping, got {record!r}")
    kind = record["type"]
    if kind == "Dict" and key is None:
        keys = record["keys"]
        if not isinstance(keys, dict):
            raise TypeError(f"a Dict space record needs a mapping of keys, got {keys!r}")
        return spaces.Dict({name: _space_from_record(sub, bounds, name) for name, sub in keys.items()})
    dtype = np.dtype(record["dtype"])
    if kind == "Box":
        low, high = bounds(key)
        return spaces.Box(low, high, dtype=dtype)
    if kind == "Discrete":
        return spaces.Discrete(int(record["n"]), start=int(record["start"]), dtype=dtype)
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(np.asarray(record["nvec"]), dtype=dtype, start=np.asarray(record["start"]))
    if kind == "MultiBinary":
        return spaces.MultiBinary(record["n"])
    raise ValueError(f"unknown observation space type {kind!r}")
