"""Loading, checking and sampling the fixed datasets that offline algorithms train from.

A dataset is an SB3 :class:`~stable_baselines3.common.buffers.ReplayBuffer`: observations stored raw (Box, images
included, Discrete, MultiDiscrete or MultiBinary; a ``DictReplayBuffer`` for a Dict of those,
:mod:`sb3_bcq.common.observations`), actions scaled to [-1, 1] (SB3's ``policy.scale_action``) for a Box action
space and stored as indices in [0, n) for a Discrete one, ``timeouts`` marking time-limit ends that are not
terminal. It can live in memory, in SB3's pickle (``save_replay_buffer``), in a pickle-free ``.npz`` file
(:mod:`sb3_bcq.common.npz`), or in a dataset folder holding ``replay_buffer.pkl`` and/or ``replay_buffer.npz``.

Loading a pickle runs whatever code the pickle names: only load ``.pkl`` files you trust. The ``.npz`` format is
read with ``allow_pickle=False`` and is the one to use for data from elsewhere; a folder is read from its ``.npz``
when it has one. Files are opened by what they are: only a ``.pkl`` (or a folder's ``replay_buffer.pkl``) is ever
unpickled, any other name is refused, and a damaged file (truncated, wrong content, missing arrays, another format
version) raises a :class:`DatasetError` naming the file and the problem.
"""

from __future__ import annotations

import json
import os
import pathlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

from sb3_bcq.common.errors import DatasetError
from sb3_bcq.common.minari_source import MINARI_PREFIX, minari_buffer, read_minari

# The .npz format lives in common/npz.py; its names stay importable from here, where the readers always were.
from sb3_bcq.common.npz import NPZ_FORMAT as NPZ_FORMAT
from sb3_bcq.common.npz import NPZ_FORMAT_VERSION as NPZ_FORMAT_VERSION
from sb3_bcq.common.npz import load_npz
from sb3_bcq.common.npz import save_npz as save_npz
from sb3_bcq.common.observations import (
    buffer_array,
    buffer_shape,
    field_key,
    observation_fields,
    observation_range_problem,
)

PICKLE_NAME = "replay_buffer.pkl"
NPZ_NAME = "replay_buffer.npz"
PROVENANCE_NAME = "provenance.json"  # a dataset folder's record of where its data came from (sb3_bcq.datasets.io)
# What a dataset path may name, for errors.
ACCEPTED_DATASETS = (
    "a .npz file (pickle-free, written by sb3_bcq), a .pkl file (SB3's save_replay_buffer pickle) or a dataset folder "
    f"holding {NPZ_NAME} or {PICKLE_NAME}"
)
_PICKLE_START = b"\x80"  # the PROTO opcode that every pickle of protocol 2 or later (SB3 writes 4 or 5) begins with

DatasetSource = ReplayBuffer | str | os.PathLike


def resolve_dataset_path(path: str | os.PathLike) -> pathlib.Path:
    """The file a dataset path names: the file itself, or a dataset folder's ``.npz`` (preferred) or ``.pkl``."""
    path = pathlib.Path(path)
    if path.is_dir():
        for name in (NPZ_NAME, PICKLE_NAME):
            if (path / name).is_file():
                return path / name
        raise FileNotFoundError(f"dataset folder {str(path)!r} holds neither {NPZ_NAME} nor {PICKLE_NAME}")
    if not path.is_file():
        # SB3's save_replay_buffer appends ".pkl" when the name has no suffix; accept the name the user gave it.
        if path.with_suffix(".pkl").is_file() and path.suffix == "":
            return path.with_suffix(".pkl")
        raise FileNotFoundError(f"no dataset at {str(path)!r} (expected {ACCEPTED_DATASETS})")
    if path.suffix not in (".npz", ".pkl"):
        raise DatasetError(f"{str(path)!r} is not a dataset file: expected {ACCEPTED_DATASETS}")
    return path


def read_provenance(folder: str | os.PathLike) -> dict[str, Any] | None:
    """
    :param folder: a dataset folder
    :return: the mapping its ``provenance.json`` holds, or None when it has none
    :raises DatasetError: the file is not a JSON mapping (a damaged record is an error, not a missing one: the env
        check it feeds would otherwise pass silently)
    """
    path = pathlib.Path(folder) / PROVENANCE_NAME
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise DatasetError(f"{str(path)!r} is damaged: not JSON ({error})") from None
    if not isinstance(record, dict):
        raise DatasetError(f"{str(path)!r} is damaged: not a JSON mapping")
    return record


def recorded_env_id(source: str | os.PathLike) -> str | None:
    """
    :param source: a dataset path (a folder, or a file in one)
    :return: the env id its folder's ``provenance.json`` records, or None (no record)
    """
    path = pathlib.Path(source)
    record = read_provenance(path if path.is_dir() else path.parent) or {}
    env_id = record.get("env_id")
    if env_id is not None and not isinstance(env_id, str):
        raise DatasetError(f"{str(path)!r}: its {PROVENANCE_NAME} is damaged: env_id {env_id!r} is not a string")
    return env_id


def load_buffer(source: DatasetSource) -> ReplayBuffer:
    """
    Return the replay buffer a dataset source names.

    :param source: a ``ReplayBuffer`` (returned as is), the path of a ``.pkl`` written by SB3's
        ``save_replay_buffer`` (a pickle: loading it executes code), the path of a pickle-free ``.npz`` written by
        :func:`save_npz`, a dataset folder (its ``replay_buffer.npz`` is preferred over ``replay_buffer.pkl``), or
        ``"minari:<id>"``, a Minari dataset of the local cache (:mod:`sb3_bcq.common.minari_source`)
    :return: the buffer
    """
    if isinstance(source, ReplayBuffer):
        return source
    if not isinstance(source, str | os.PathLike):
        raise DatasetError(f"a dataset must be an SB3 ReplayBuffer or the path of one, got {type(source).__name__}")
    if isinstance(source, str) and source.startswith(MINARI_PREFIX):
        return minari_buffer(source)
    path = resolve_dataset_path(source)
    return load_npz(path) if path.suffix == ".npz" else load_pickle(path)


def load_pickle(path: str | os.PathLike) -> ReplayBuffer:
    """
    Read SB3's replay-buffer pickle (``save_replay_buffer``). **This executes whatever code the pickle names**: only
    for files you trust. A file that does not start like a pickle is refused before anything is unpickled.

    :param path: a ``.pkl`` file
    :return: the buffer
    :raises DatasetError: not a ``.pkl``, not a pickle, damaged (truncated...), or not holding a ``ReplayBuffer``
    """
    path = pathlib.Path(path)
    if path.suffix != ".pkl":
        raise DatasetError(f"{str(path)!r} is not a .pkl file: only .pkl files are unpickled")
    with open(path, "rb") as handle:
        start = handle.read(len(_PICKLE_START))
    if start != _PICKLE_START:
        raise DatasetError(
            f"{str(path)!r} is not a pickle (it starts with {start!r}, an SB3 pickle with b'\\x80'): not unpickled"
        )
    try:
        buffer = load_from_pkl(path)
    except Exception as error:  # unpickling runs arbitrary reconstruction code: any failure means a bad file
        raise DatasetError(
            f"{str(path)!r} is damaged or not an SB3 replay-buffer pickle ({type(error).__name__}: {error})"
        ) from error
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"{str(path)!r} holds a {type(buffer).__name__}, not an SB3 ReplayBuffer")
    return buffer


def dataset_path(source: DatasetSource) -> str | None:
    """The path a dataset was loaded from (recorded in saved models), or None for an in-memory buffer."""
    return None if isinstance(source, ReplayBuffer) else str(pathlib.Path(source))


@dataclass(frozen=True)
class LoadedDataset:
    """
    A dataset source read once: what an offline algorithm attaches (``OfflineAlgorithm.set_dataset``).

    :param buffer: the transitions
    :param path: the path they were read from (None: a buffer given in memory)
    :param env_id: the env the source records them in (a folder's ``provenance.json``, Minari's env spec), or None
    """

    buffer: ReplayBuffer
    path: str | None = None
    env_id: str | None = None

    def without_env_id(self) -> LoadedDataset:
        """
        The same data with no env on record: how to train on data that really does transfer to another env of the
        same spaces and bounds (``replay_buffer=read_dataset(path).without_env_id()``), which is refused otherwise.
        """
        return LoadedDataset(self.buffer, self.path, None)


def read_dataset(source: DatasetSource | LoadedDataset) -> LoadedDataset:
    """
    Read a dataset source once, with where it came from and the env it was recorded in.

    :param source: what :func:`load_buffer` takes, or a :class:`LoadedDataset` (returned as is)
    :return: the dataset
    """
    if isinstance(source, LoadedDataset):
        return source
    if isinstance(source, ReplayBuffer):
        return LoadedDataset(source)
    if isinstance(source, str) and source.startswith(MINARI_PREFIX):
        transitions = read_minari(source)  # the buffer and the env it records, from one read
        return LoadedDataset(transitions.buffer, source, transitions.env_id)
    return LoadedDataset(load_buffer(source), dataset_path(source), recorded_env_id(source))


def n_transitions(buffer: ReplayBuffer) -> int:
    """Number of stored transitions, all env columns counted."""
    rows = buffer.buffer_size if buffer.full else buffer.pos
    return rows * buffer.n_envs


def chronological_rows(buffer: ReplayBuffer) -> np.ndarray:
    """The indices of a buffer's filled rows, oldest first: a full buffer's oldest row is at ``pos``."""
    rows = buffer.buffer_size if buffer.full else buffer.pos
    return np.roll(np.arange(rows), -buffer.pos) if buffer.full else np.arange(rows)


def _fields(buffer: ReplayBuffer, start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
    """
    Buffer rows ``[start, stop)`` (default: every filled row), flattened over env columns:
    (rows, n_envs, ...) -> (rows * n_envs, ...); a Dict space's observations by field, ``observations.<key>``.
    """
    stop = (buffer.buffer_size if buffer.full else buffer.pos) if stop is None else stop
    space = buffer.observation_space
    names = (
        *observation_fields(space, "observations"),
        "actions",
        *observation_fields(space, "next_observations"),
        "rewards",
        "dones",
        "timeouts",
    )
    out = {name: buffer_array(buffer, name)[start:stop] for name in names}
    return {key: value.reshape((stop - start) * buffer.n_envs, *value.shape[2:]) for key, value in out.items()}


def check_buffer_spaces(
    buffer: ReplayBuffer,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    recorded_env: str | None = None,
) -> None:
    """
    Check that a buffer can feed a model with these spaces: an SB3 ``ReplayBuffer`` (a ``DictReplayBuffer`` for a
    Dict observation space) with the model's kinds of space, shapes and sizes.

    :param buffer: the dataset
    :param observation_space: the model's (env's) observation space
    :param action_space: the model's (env's) action space
    :param recorded_env: the env the dataset's provenance says it was recorded in, named in a mismatch's error
    """
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"a dataset must be an SB3 ReplayBuffer (or DictReplayBuffer), got {type(buffer).__name__}")
    if buffer.optimize_memory_usage:
        raise DatasetError(
            "buffers made with optimize_memory_usage=True cannot be datasets: their newest transition has no next "
            "observation and SB3 rewrites their last done flag; re-create the buffer with optimize_memory_usage=False"
        )
    problem = _space_mismatch(buffer, observation_space, action_space)
    if problem is not None:
        recorded = f" (the dataset was recorded in {recorded_env}, its {PROVENANCE_NAME} says)" if recorded_env else ""
        raise DatasetError(problem + recorded)


def _space_mismatch(buffer: ReplayBuffer, observation_space: spaces.Space, action_space: spaces.Space) -> str | None:
    """:return: how a buffer's spaces differ from a model's, or None when they fit"""
    act_shape, env_shape = (buffer.action_dim,), tuple(action_space.shape or ())
    ours = buffer.action_space
    if isinstance(action_space, spaces.Discrete) != isinstance(ours, spaces.Discrete) or (
        isinstance(action_space, spaces.Discrete) and isinstance(ours, spaces.Discrete) and action_space.n != ours.n
    ):
        # A Box(1,) buffer and a Discrete model have the same action shape: compare the kinds too.
        return f"dataset actions are of {buffer.action_space} but the env's action space is {action_space}"
    problem = _observation_mismatch(buffer.observation_space, observation_space)
    if problem is not None:
        return problem
    if act_shape != (int(np.prod(env_shape)),):
        return f"dataset actions have shape {act_shape} but the env's action space has shape {env_shape}"
    return None


def _same_kind(ours: spaces.Space, theirs: spaces.Space) -> bool:
    """Whether two flat observation spaces encode alike (a Box's shape is compared apart, to name both)."""
    if type(ours) is not type(theirs):
        return False
    if isinstance(ours, spaces.Discrete) and isinstance(theirs, spaces.Discrete):
        return (int(ours.n), int(ours.start)) == (int(theirs.n), int(theirs.start))
    if isinstance(ours, spaces.MultiDiscrete) and isinstance(theirs, spaces.MultiDiscrete):
        return np.array_equal(ours.nvec, theirs.nvec) and np.array_equal(ours.start, theirs.start)
    return isinstance(ours, spaces.Box) or ours.shape == theirs.shape  # MultiBinary


def _observation_mismatch(ours: spaces.Space, theirs: spaces.Space, field: str = "observations") -> str | None:
    """:return: how a dataset's observation space (``ours``) differs from the env's, or None when they fit"""
    key = field_key(field)
    at = "" if key is None else f" at key {key!r}"
    if isinstance(ours, spaces.Dict) and isinstance(theirs, spaces.Dict):
        if set(ours.spaces) != set(theirs.spaces):
            return (
                f"dataset observations have the keys {sorted(ours.spaces)} but the env's observation space has the "
                f"keys {sorted(theirs.spaces)} (dataset: {ours}, env: {theirs})"
            )
        for name, subspace in ours.spaces.items():
            problem = _observation_mismatch(subspace, theirs.spaces[name], f"{field}.{name}")
            if problem is not None:
                return problem
        return None
    if not _same_kind(ours, theirs):
        env = f"is {theirs}" if key is None else f"has {theirs}{at}"
        return f"dataset {field} are of {ours} but the env's observation space {env}"
    if isinstance(ours, spaces.Box) and isinstance(theirs, spaces.Box) and ours.shape != theirs.shape:
        return f"dataset {field} have shape {ours.shape} but the env's observation space has shape {theirs.shape}{at}"
    return None


def check_action_bounds(buffer: ReplayBuffer, action_space: spaces.Space) -> None:
    """
    Raise unless a buffer's actions were scaled to [-1, 1] from the bounds of this action space: SB3's buffers hold
    scaled actions, so data scaled from other bounds would be unscaled into the wrong units when the policy acts.

    :param buffer: the dataset
    :param action_space: the model's (env's) action space
    """
    ours = buffer.action_space
    if not isinstance(action_space, spaces.Box) or not isinstance(ours, spaces.Box):
        return
    if np.allclose(ours.low, action_space.low) and np.allclose(ours.high, action_space.high):
        return
    raise DatasetError(
        f"the dataset's actions were scaled to [-1, 1] from the bounds low={_bounds(ours.low)}, "
        f"high={_bounds(ours.high)} of its action space, but the env's action space has low="
        f"{_bounds(action_space.low)}, high={_bounds(action_space.high)}: a policy trained on it would act in the "
        "wrong units. Record (or import) the data with the env's action space"
    )


def _bounds(values: np.ndarray) -> str:
    return np.array2string(np.asarray(values, dtype=np.float64), precision=4, separator=", ", threshold=8)


def check_buffer_data(buffer: ReplayBuffer, batch_size: int | None = None) -> None:
    """
    Check that a buffer holds trainable data: not empty, at least ``batch_size`` transitions, every value finite,
    observations that their space holds (Discrete, MultiDiscrete: whole numbers in [0, n); MultiBinary: 0 or 1),
    actions inside SB3's scaled range [-1, 1] (a Discrete action space: whole numbers in [0, n)).

    :param buffer: the dataset
    :param batch_size: the mini-batch size it must supply, if any
    """
    size = n_transitions(buffer)
    if size == 0:
        raise DatasetError("the dataset is empty: it holds no transitions")
    if batch_size is not None and batch_size > size:
        raise DatasetError(f"batch_size={batch_size} is larger than the dataset ({size} transitions)")
    fields = _fields(buffer)
    for name, values in fields.items():
        if np.issubdtype(values.dtype, np.integer) or values.dtype == np.bool_:
            continue  # integers are finite (and an image's isfinite would cost a boolean copy of it)
        bad = int(np.size(values) - np.count_nonzero(np.isfinite(values)))
        if bad:
            raise DatasetError(f"the dataset's {name} hold {bad} non-finite values (NaN or inf)")
    for prefix in ("observations", "next_observations"):
        for name, space in observation_fields(buffer.observation_space, prefix).items():
            problem = observation_range_problem(name, fields[name], space)
            if problem is not None:
                raise DatasetError(f"the dataset's {problem}")
    actions = fields["actions"]
    if isinstance(buffer.action_space, spaces.Discrete):
        _check_discrete_actions(actions, buffer.action_space)
        return
    worst = float(np.abs(actions).max())
    if worst > 1.0 + 1e-6:
        raise DatasetError(
            f"dataset actions reach magnitude {worst:.3g}, outside SB3's scaled range [-1, 1]: buffers hold actions "
            "scaled with policy.scale_action, scale env actions before adding them"
        )


def _check_discrete_actions(actions: np.ndarray, action_space: spaces.Discrete) -> None:
    """Raise unless every action is a whole number in [0, n): SB3's DQN stores the index, not ``start + index``."""
    n = int(action_space.n)
    outside = int(np.count_nonzero((actions < 0) | (actions >= n) | (actions != np.round(actions))))
    if outside:
        raise DatasetError(
            f"{outside} dataset actions are not whole numbers in [0, {n}) (the action indices of {action_space}): "
            f"they range over [{float(actions.min()):g}, {float(actions.max()):g}]"
        )


@dataclass(frozen=True)
class _ObservationPart:
    """
    One observation array of a buffer as a :class:`TensorDataset` packs it.

    :param field: its field (``observations``, or ``observations.<key>`` for a Dict space)
    :param shape: SB3's shape of one observation (``get_obs_shape``: (1,) for a Discrete space)
    :param compact: kept in its own bytes (uint8 images, int8 MultiBinary) rather than as float32 columns
    """

    field: str
    shape: tuple[int, ...]
    compact: bool

    @property
    def key(self) -> str | None:
        return field_key(self.field)

    @property
    def dim(self) -> int:
        return int(np.prod(self.shape))


def _observation_parts(buffer: ReplayBuffer) -> list[_ObservationPart]:
    parts = []
    for field, space in observation_fields(buffer.observation_space).items():
        dtype = buffer_array(buffer, field).dtype
        compact = dtype.itemsize == 1 and (np.issubdtype(dtype, np.integer) or dtype == np.bool_)
        parts.append(_ObservationPart(field, buffer_shape(space), bool(compact)))
    return parts


class TensorDataset:
    """
    A buffer's transitions held as one contiguous tensor on the training device, sampled with a torch generator.

    Each row packs ``obs | action | next_obs | reward | done``, so one gather per mini-batch replaces SB3's per-step
    numpy indexing and host-to-device copies; ``done`` already excludes time-limit ends (Appendix D). A buffer that
    another agent is filling is followed: each sync appends the rows added since the last one (all rows are
    re-read once the buffer wraps around and starts overwriting).

    Observations come out as float32 tensors of the raw values, in SB3's shapes, for the policy's
    ``preprocess_obs`` (which divides images by 255 and one-hot encodes Discrete and MultiDiscrete values); a Dict
    space's as one tensor per key, in SB3's ``DictReplayBufferSamples``. Its keys take their places in ``obs`` and
    ``next_obs`` one after the other. Observations of one byte each (uint8 images, int8 MultiBinary) are packed
    apart, in ``compact`` (``obs | next_obs`` of their dtype), and cast when gathered: a float32 copy of an image
    dataset would take four times its size.

    :param buffer: the dataset (never written to)
    :param device: the training device
    :param generator: the torch generator that draws the mini-batch indices
    """

    def __init__(self, buffer: ReplayBuffer, device: th.device, generator: th.Generator) -> None:
        self.buffer = buffer
        self.device = device
        self.generator = generator
        self.dict_observations = isinstance(buffer.observation_space, spaces.Dict)
        shape: Any = buffer.obs_shape  # SB3's: a dict of shapes for a DictReplayBuffer
        self.obs_shape: Any = dict(shape) if self.dict_observations else tuple(shape)
        self._parts = _observation_parts(buffer)
        self._float_parts = [part for part in self._parts if not part.compact]
        self._compact_parts = [part for part in self._parts if part.compact]
        self.obs_dim = sum(part.dim for part in self._float_parts)  # an observation's float32 columns in ``data``
        self.action_dim = int(buffer.action_dim)
        # One flat observation in float32 columns: the gather of the Box datasets the paper trains on.
        self._flat = not self.dict_observations and not self._compact_parts
        self._version: tuple[int, bool] | None = None
        self._synced_rows = 0  # buffer rows (each n_envs transitions) already packed
        self._storage = th.empty((0, 2 * self.obs_dim + self.action_dim + 2), device=device)
        self.data = self._storage
        self._compact_dtype: np.dtype | None = None
        self._compact_storage: th.Tensor | None = None
        if self._compact_parts:
            dtypes = [buffer_array(buffer, part.field).dtype for part in self._compact_parts]
            self._compact_dtype = np.result_type(*dtypes)  # uint8, int8, bool (int16 for uint8 and int8)
            columns = 2 * sum(part.dim for part in self._compact_parts)
            self._compact_storage = th.from_numpy(np.empty((0, columns), self._compact_dtype)).to(device)
        self.compact = self._compact_storage
        self.sync()

    def __len__(self) -> int:
        return self.data.shape[0]

    @property
    def version(self) -> tuple[int, bool] | None:
        """The buffer's (pos, full) at the last sync: it changes whenever rows are added, a wrapped buffer's too."""
        return self._version

    def sync(self) -> None:
        """Pack the rows added to the buffer since the last sync."""
        pos, full = self.buffer.pos, self.buffer.full
        if (pos, full) == self._version:
            return
        rows = self.buffer.buffer_size if full else pos
        appended = self._version is not None and not full and pos >= self._synced_rows
        n = self.buffer.n_envs
        if appended:
            self._reserve(rows * n)
            packed, compact = self._pack(self._synced_rows, rows)
            self._storage[self._synced_rows * n : rows * n] = th.from_numpy(packed).to(self.device)
            if compact is not None and self._compact_storage is not None:
                self._compact_storage[self._synced_rows * n : rows * n] = th.from_numpy(compact).to(self.device)
        else:
            # The packed rows become the storage: on the CPU, no second copy of the dataset is made.
            packed, compact = self._pack(0, rows)
            self._storage = th.from_numpy(packed).to(self.device)
            if compact is not None:
                self._compact_storage = th.from_numpy(compact).to(self.device)
        self.data = self._storage[: rows * n]
        self.compact = None if self._compact_storage is None else self._compact_storage[: rows * n]
        self._synced_rows, self._version = rows, (pos, full)

    def _reserve(self, size: int) -> None:
        # Capacity doubles (up to the buffer's), so a growing buffer costs amortised O(1) copies per transition.
        if size <= self._storage.shape[0]:
            return
        capacity = min(max(size, 2 * self._storage.shape[0]), self.buffer.buffer_size * self.buffer.n_envs)
        storage = th.empty((capacity, self._storage.shape[1]), device=self.device)
        storage[: self._storage.shape[0]] = self._storage
        self._storage = storage
        if self._compact_storage is not None:
            compact = self._compact_storage.new_empty((capacity, self._compact_storage.shape[1]))
            compact[: self._compact_storage.shape[0]] = self._compact_storage
            self._compact_storage = compact

    def _pack(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Rows ``[start, stop)`` packed: the float32 rows of ``data``, and those of ``compact`` (None: none)."""
        fields = _fields(self.buffer, start, stop)
        size = fields["rewards"].shape[0]
        # Time-limit ends bootstrap like any other step; only real terminal states cut the target (Eq. 12).
        dones = (
            fields["dones"] * (1.0 - fields["timeouts"]) if self.buffer.handle_timeout_termination else fields["dones"]
        )
        columns = [
            *(fields[part.field].reshape(size, part.dim) for part in self._float_parts),
            fields["actions"].reshape(size, self.action_dim),
            *(fields[f"next_{part.field}"].reshape(size, part.dim) for part in self._float_parts),
            fields["rewards"].reshape(size, 1),
            dones.reshape(size, 1),
        ]
        packed = _packed(columns, size, self._storage.shape[1], np.dtype(np.float32))
        if self._compact_storage is None or self._compact_dtype is None:
            return packed, None
        compact_columns = [
            *(fields[part.field].reshape(size, part.dim) for part in self._compact_parts),
            *(fields[f"next_{part.field}"].reshape(size, part.dim) for part in self._compact_parts),
        ]
        return packed, _packed(compact_columns, size, self._compact_storage.shape[1], self._compact_dtype)

    def sample(self, batch_size: int) -> ReplayBufferSamples | DictReplayBufferSamples:
        """
        Draw a mini-batch uniformly with replacement.

        :param batch_size: number of transitions
        :return: SB3's ``ReplayBufferSamples`` (``DictReplayBufferSamples`` for a Dict observation space; rewards and
            dones of shape (batch_size, 1))
        """
        return self.gather(self.draw(batch_size))

    def draw(self, batch_size: int, out: th.Tensor | None = None) -> th.Tensor:
        """
        Draw mini-batch indices uniformly with replacement, from the sampler's generator.

        :param batch_size: number of transitions
        :param out: a (batch_size,) int64 tensor on the device to write them into (a captured step's static input)
        :return: the indices
        """
        if len(self) == 0:
            raise DatasetError("the dataset is empty: it holds no transitions")
        return th.randint(0, len(self), (batch_size,), device=self.device, generator=self.generator, out=out)

    def gather(self, index: th.Tensor) -> ReplayBufferSamples | DictReplayBufferSamples:
        """
        The transitions at ``index``.

        :param index: (batch_size,) int64 row indices on the device
        :return: SB3's ``ReplayBufferSamples`` (``DictReplayBufferSamples`` for a Dict observation space; rewards and
            dones of shape (batch_size, 1))
        """
        batch_size = index.shape[0]
        if self._flat:
            obs, actions, next_obs, rewards, dones = th.split(
                self.data[index], [self.obs_dim, self.action_dim, self.obs_dim, 1, 1], dim=1
            )
            return ReplayBufferSamples(
                observations=obs.view(batch_size, *self.obs_shape),
                actions=actions,
                next_observations=next_obs.view(batch_size, *self.obs_shape),
                dones=dones,
                rewards=rewards,
            )
        dims = [part.dim for part in self._float_parts]
        columns = th.split(self.data[index], [*dims, self.action_dim, *dims, 1, 1], dim=1)
        k = len(dims)
        # (batch, dim) columns of each part, viewed in SB3's shape: field -> (batch, *shape)
        out = {f"next_{part.field}": columns[k + 1 + i] for i, part in enumerate(self._float_parts)}
        out.update({part.field: columns[i] for i, part in enumerate(self._float_parts)})
        actions, rewards, dones = columns[k], columns[2 * k + 1], columns[2 * k + 2]
        if self._compact_parts and self.compact is not None:
            compact_dims = [part.dim for part in self._compact_parts]
            compact = th.split(self.compact[index].float(), [*compact_dims, *compact_dims], dim=1)
            j = len(compact_dims)
            out.update({part.field: compact[i] for i, part in enumerate(self._compact_parts)})
            out.update({f"next_{part.field}": compact[j + i] for i, part in enumerate(self._compact_parts)})
        observations = {part.key: out[part.field].view(batch_size, *part.shape) for part in self._parts}
        next_observations = {part.key: out[f"next_{part.field}"].view(batch_size, *part.shape) for part in self._parts}
        if not self.dict_observations:
            return ReplayBufferSamples(observations[None], actions, next_observations[None], dones, rewards)
        # A Dict space's parts all have a key (part.key is None only for a flat space's one array): str keys here.
        return DictReplayBufferSamples(observations, actions, next_observations, dones, rewards)  # type: ignore[arg-type]


def _packed(columns: list[np.ndarray], size: int, width: int, dtype: np.dtype) -> np.ndarray:
    # Each column is cast into its place: no copy of a whole column in the packed dtype is held beside the rows.
    packed = np.empty((size, width), dtype=dtype)
    offset = 0
    for column in columns:
        packed[:, offset : offset + column.shape[1]] = column
        offset += column.shape[1]
    return packed
