"""Loading, checking and sampling the fixed datasets that offline algorithms train from.

A dataset is an SB3 :class:`~stable_baselines3.common.buffers.ReplayBuffer`: observations stored raw, actions
scaled to [-1, 1] (SB3's ``policy.scale_action``) for a Box action space and stored as indices in [0, n) for a
Discrete one, ``timeouts`` marking time-limit ends that are not terminal.
It can live in memory, in SB3's pickle (``save_replay_buffer``), in a pickle-free ``.npz`` file, or in a dataset
folder holding ``replay_buffer.pkl`` and/or ``replay_buffer.npz``.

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
import zipfile
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_bcq.common.errors import DatasetError
from sb3_bcq.common.files import savez
from sb3_bcq.common.minari_source import MINARI_PREFIX, minari_buffer, read_minari

PICKLE_NAME = "replay_buffer.pkl"
NPZ_NAME = "replay_buffer.npz"
PROVENANCE_NAME = "provenance.json"  # a dataset folder's record of where its data came from (sb3_bcq.datasets.io)
NPZ_FORMAT = "sb3_bcq.replay_buffer"
NPZ_FORMAT_VERSION = 1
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


def _fields(buffer: ReplayBuffer, start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
    """
    Buffer rows ``[start, stop)`` (default: every filled row), flattened over env columns:
    (rows, n_envs, ...) -> (rows * n_envs, ...).
    """
    stop = (buffer.buffer_size if buffer.full else buffer.pos) if stop is None else stop
    names = ("observations", "actions", "next_observations", "rewards", "dones", "timeouts")
    out = {name: getattr(buffer, name)[start:stop] for name in names}
    return {key: value.reshape((stop - start) * buffer.n_envs, *value.shape[2:]) for key, value in out.items()}


def check_buffer_spaces(
    buffer: ReplayBuffer,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    recorded_env: str | None = None,
) -> None:
    """
    Check that a buffer can feed a model with these spaces: a plain ``ReplayBuffer`` with matching shapes.

    :param buffer: the dataset
    :param observation_space: the model's (env's) observation space
    :param action_space: the model's (env's) action space
    :param recorded_env: the env the dataset's provenance says it was recorded in, named in a mismatch's error
    """
    if isinstance(buffer, DictReplayBuffer) or not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"a dataset must be a flat SB3 ReplayBuffer, got {type(buffer).__name__}")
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
    obs_shape, act_shape = tuple(buffer.obs_shape), (buffer.action_dim,)
    if isinstance(action_space, spaces.Discrete) != isinstance(buffer.action_space, spaces.Discrete) or (
        isinstance(action_space, spaces.Discrete) and action_space.n != buffer.action_space.n
    ):
        # A Box(1,) buffer and a Discrete model have the same action shape: compare the kinds too.
        return f"dataset actions are of {buffer.action_space} but the env's action space is {action_space}"
    if obs_shape != tuple(observation_space.shape):
        return (
            f"dataset observations have shape {obs_shape} but the env's observation space has shape "
            f"{tuple(observation_space.shape)}"
        )
    if act_shape != (int(np.prod(action_space.shape)),):
        return (
            f"dataset actions have shape {act_shape} but the env's action space has shape {tuple(action_space.shape)}"
        )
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
    actions inside SB3's scaled range [-1, 1] (a Discrete action space: whole numbers in [0, n)).

    :param buffer: the dataset
    :param batch_size: the mini-batch size it must supply, if any
    """
    size = n_transitions(buffer)
    if size == 0:
        raise DatasetError("the dataset is empty: it holds no transitions")
    if batch_size is not None and batch_size > size:
        raise DatasetError(f"batch_size={batch_size} is larger than the dataset ({size} transitions)")
    for name, values in _fields(buffer).items():
        bad = int(np.size(values) - np.count_nonzero(np.isfinite(values)))
        if bad:
            raise DatasetError(f"the dataset's {name} hold {bad} non-finite values (NaN or inf)")
    actions = _fields(buffer)["actions"]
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


class TensorDataset:
    """
    A buffer's transitions held as one contiguous tensor on the training device, sampled with a torch generator.

    Each row packs ``obs | action | next_obs | reward | done``, so one gather per mini-batch replaces SB3's per-step
    numpy indexing and host-to-device copies; ``done`` already excludes time-limit ends (Appendix D). A buffer that
    another agent is filling is followed: each sync appends the rows added since the last one (all rows are
    re-read once the buffer wraps around and starts overwriting).

    :param buffer: the dataset (never written to)
    :param device: the training device
    :param generator: the torch generator that draws the mini-batch indices
    """

    def __init__(self, buffer: ReplayBuffer, device: th.device, generator: th.Generator) -> None:
        self.buffer = buffer
        self.device = device
        self.generator = generator
        self.obs_shape = tuple(buffer.obs_shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.action_dim = int(buffer.action_dim)
        self._version: tuple[int, bool] | None = None
        self._synced_rows = 0  # buffer rows (each n_envs transitions) already packed
        self._storage = th.empty((0, 2 * self.obs_dim + self.action_dim + 2), device=device)
        self.data = self._storage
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
            self._storage[self._synced_rows * n : rows * n] = th.from_numpy(self._pack(self._synced_rows, rows)).to(
                self.device
            )
        else:
            # The packed rows become the storage: on the CPU, no second copy of the dataset is made.
            self._storage = th.from_numpy(self._pack(0, rows)).to(self.device)
        self.data = self._storage[: rows * n]
        self._synced_rows, self._version = rows, (pos, full)

    def _reserve(self, size: int) -> None:
        # Capacity doubles (up to the buffer's), so a growing buffer costs amortised O(1) copies per transition.
        if size <= self._storage.shape[0]:
            return
        capacity = min(max(size, 2 * self._storage.shape[0]), self.buffer.buffer_size * self.buffer.n_envs)
        storage = th.empty((capacity, self._storage.shape[1]), device=self.device)
        storage[: self._storage.shape[0]] = self._storage
        self._storage = storage

    def _pack(self, start: int, stop: int) -> np.ndarray:
        fields = _fields(self.buffer, start, stop)
        size = fields["rewards"].shape[0]
        # Time-limit ends bootstrap like any other step; only real terminal states cut the target (Eq. 12).
        dones = (
            fields["dones"] * (1.0 - fields["timeouts"]) if self.buffer.handle_timeout_termination else fields["dones"]
        )
        columns = [
            fields["observations"].reshape(size, self.obs_dim),
            fields["actions"].reshape(size, self.action_dim),
            fields["next_observations"].reshape(size, self.obs_dim),
            fields["rewards"].reshape(size, 1),
            dones.reshape(size, 1),
        ]
        # Each column is cast into its place: no float32 copy of a whole column is held beside the packed rows.
        packed = np.empty((size, self._storage.shape[1]), dtype=np.float32)
        offset = 0
        for column in columns:
            packed[:, offset : offset + column.shape[1]] = column
            offset += column.shape[1]
        return packed

    def sample(self, batch_size: int) -> ReplayBufferSamples:
        """
        Draw a mini-batch uniformly with replacement.

        :param batch_size: number of transitions
        :return: SB3's ``ReplayBufferSamples`` (rewards and dones of shape (batch_size, 1))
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

    def gather(self, index: th.Tensor) -> ReplayBufferSamples:
        """
        The transitions at ``index``.

        :param index: (batch_size,) int64 row indices on the device
        :return: SB3's ``ReplayBufferSamples`` (rewards and dones of shape (batch_size, 1))
        """
        batch_size = index.shape[0]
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


def _space_arrays(prefix: str, space: spaces.Box | spaces.Discrete) -> dict[str, np.ndarray]:
    if isinstance(space, spaces.Discrete):
        return {f"{prefix}_n": np.asarray(space.n), f"{prefix}_start": np.asarray(space.start)}
    return {f"{prefix}_low": np.asarray(space.low), f"{prefix}_high": np.asarray(space.high)}


def save_npz(buffer: ReplayBuffer, path: str | os.PathLike, extras: dict[str, np.ndarray] | None = None) -> None:
    """
    Write a buffer as a pickle-free ``.npz`` (arrays plus a JSON header), atomically: a temporary file is written
    and renamed, so an interrupted save never leaves a file that looks complete.

    :param buffer: the buffer (a Box observation space, a Box or Discrete action space)
    :param path: the ``.npz`` path
    :param extras: further per-transition arrays to store beside the buffer's, keyed by name
    """
    if not isinstance(buffer.observation_space, spaces.Box) or not isinstance(
        buffer.action_space, spaces.Box | spaces.Discrete
    ):
        raise DatasetError(
            "the .npz format holds buffers with a Box observation space and a Box or Discrete action space"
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
        "observation_dtype": np.dtype(buffer.observation_space.dtype).str,
        "action_dtype": np.dtype(buffer.action_space.dtype).str,
        "action_space": type(buffer.action_space).__name__,
        "extras": sorted(extras or {}),
    }
    arrays: dict[str, Any] = {
        "header": np.array(json.dumps(header)),
        "observations": buffer.observations[:rows],
        "next_observations": buffer.next_observations[:rows],
        "actions": buffer.actions[:rows],
        "rewards": buffer.rewards[:rows],
        "dones": buffer.dones[:rows],
        "timeouts": buffer.timeouts[:rows],
        **_space_arrays("observation", buffer.observation_space),
        **_space_arrays("action", buffer.action_space),
    }
    for name, value in (extras or {}).items():
        arrays[f"extra_{name}"] = np.asarray(value)
    savez(path, **arrays)


def load_npz(path: str | os.PathLike, with_extras: bool = False) -> Any:
    """
    Read a buffer written by :func:`save_npz`, without unpickling anything.

    :param path: the ``.npz`` path
    :param with_extras: also return the extra per-transition arrays
    :return: the buffer, or ``(buffer, extras)`` when ``with_extras``
    :raises DatasetError: not a ``.npz`` of this format, damaged (truncated, a member that fails its CRC), missing
        arrays, arrays of the wrong shape, or another format version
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
    keys = ("buffer_size", "n_envs", "pos", "full", "handle_timeout_termination", "observation_dtype", "action_dtype")
    missing = [key for key in (*keys, "extras") if key not in header]
    if missing:
        raise DatasetError(f"{str(path)!r} is damaged: its header lacks {', '.join(missing)}")
    return header


_NPZ_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _read_npz(path: pathlib.Path, data: np.lib.npyio.NpzFile, with_extras: bool) -> Any:
    header = _npz_header(path, data)
    discrete = header.get("action_space", "Box") == "Discrete"  # files written before Discrete support hold Box
    space_arrays = ("action_n", "action_start") if discrete else ("action_low", "action_high")
    extra_arrays = [f"extra_{name}" for name in header["extras"]]
    wanted = (*_NPZ_FIELDS, "observation_low", "observation_high", *space_arrays, *extra_arrays)
    missing = [name for name in wanted if name not in data.files]
    if missing:
        raise DatasetError(f"{str(path)!r} is damaged: it lacks the arrays {', '.join(missing)}")
    obs_dtype = np.dtype(header["observation_dtype"])
    obs_space = spaces.Box(data["observation_low"], data["observation_high"], dtype=obs_dtype)
    act_space: spaces.Space
    if discrete:
        act_space = spaces.Discrete(
            int(data["action_n"]), start=int(data["action_start"]), dtype=np.dtype(header["action_dtype"])
        )
    else:
        act_space = spaces.Box(data["action_low"], data["action_high"], dtype=np.dtype(header["action_dtype"]))
    buffer = ReplayBuffer(
        header["buffer_size"] * header["n_envs"],
        obs_space,
        act_space,
        device="cpu",
        n_envs=header["n_envs"],
        handle_timeout_termination=header["handle_timeout_termination"],
    )
    rows = data["rewards"].shape[0]
    expected_rows = buffer.buffer_size if header["full"] else header["pos"]
    if rows != expected_rows:
        raise DatasetError(f"{str(path)!r} is damaged: it holds {rows} rows, its header says {expected_rows}")
    for name in _NPZ_FIELDS:
        values, target = data[name], getattr(buffer, name)
        if values.shape != (rows, *target.shape[1:]):
            raise DatasetError(
                f"{str(path)!r} is damaged: its {name} have shape {values.shape}, expected {(rows, *target.shape[1:])}"
            )
        target[:rows] = values
    buffer.pos, buffer.full = header["pos"], header["full"]
    extras = {name: data[f"extra_{name}"] for name in header["extras"]}
    return (buffer, extras) if with_extras else buffer
