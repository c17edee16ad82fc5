"""Minari datasets read into SB3 replay buffers: what ``replay_buffer="minari:<id>"`` means everywhere.

`Minari <https://minari.farama.org>`_ (D4RL's successor) stores episodes: T + 1 observations (the first and each
next one, so the real last observation is there), T actions in the env's units, rewards, terminations and
truncations, and optional per-step infos. Each episode becomes T transitions of an SB3 buffer (observations raw,
actions scaled to [-1, 1], ``dones`` at every episode end, ``timeouts`` at truncations that are not terminations).
Observations may be of any space SB3's buffers hold (:mod:`sb3_bcq.common.observations`): a Dict dataset becomes a
``DictReplayBuffer``; Tuple, Text or nested Dict observations are refused by name. Actions must be a Box.
An episode that ends with neither flag (data cut off) ends with ``done = 0``: its last transition bootstraps.

This module is in ``sb3_bcq.common`` because the algorithms read datasets through
:func:`sb3_bcq.common.buffers.load_buffer`, which calls it when a source starts with ``minari:`` (the layering
forbids ``common`` to import ``sb3_bcq.datasets``, and a registry filled from above would leave ``BCQ(...,
replay_buffer="minari:...")`` depending on what had been imported). :func:`sb3_bcq.datasets.load_minari` builds on
it (provenance, reference scores, simulator states). Minari is the ``minari`` extra, imported only here and only
when a Minari dataset is read.

Only the local cache is read (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``) unless ``download=True``.
"""

from __future__ import annotations

import difflib
import json
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.errors import DatasetError
from sb3_bcq.common.observations import SUPPORTED_OBSERVATIONS, observation_space_problem
from sb3_bcq.common.transitions import transitions_buffer

# A source "minari:<id>" names a Minari dataset.
MINARI_PREFIX = "minari:"
# What h5py and Minari raise on a damaged file: truncated, overwritten, or missing a group.
_DAMAGED = (OSError, KeyError, TypeError, IndexError, RuntimeError)
MINARI_EXTRA = 'Minari datasets need the minari extra: pip install -e ".[minari]"'


def is_minari_source(source: Any) -> bool:
    """:return: whether a dataset source names a Minari dataset (``minari:<id or path>``)"""
    return isinstance(source, str) and source.startswith(MINARI_PREFIX)


def minari_name(source: str) -> str:
    """:return: the id (or path) of a ``minari:`` source, or the source itself when it has no prefix"""
    return source[len(MINARI_PREFIX) :] if is_minari_source(source) else source


def import_minari() -> Any:
    """:return: the ``minari`` module, or an ImportError that names the extra"""
    try:
        import minari
    except ImportError as error:
        raise ImportError(f"{MINARI_EXTRA} ({error})") from None
    return minari


def minari_folder(name: str) -> pathlib.Path | None:
    """The ``data`` folder of a Minari dataset given by path, or None when ``name`` is not one (then it is an id)."""
    path = pathlib.Path(name).expanduser()
    for folder in (path / "data", path):
        if (folder / "metadata.json").is_file():
            return folder
    return None


def open_minari(name: str, download: bool = False) -> Any:
    """
    Open a Minari dataset from the local cache, or from its folder.

    :param name: a Minari id (``mujoco/hopper/expert-v0``; a ``minari:`` prefix is allowed), or the path of a
        dataset's folder (the one holding ``data/``, or ``data/`` itself)
    :param download: fetch a missing id from Minari's remote (otherwise a missing id is an error)
    :return: the ``minari.MinariDataset``
    :raises FileNotFoundError: the id is not in the local cache (the error says how to download it)
    """
    minari = import_minari()
    name = minari_name(name)
    folder = minari_folder(name)
    if folder is not None:
        return _opened(lambda: minari.MinariDataset(folder), name)
    try:
        return _opened(lambda: minari.load_dataset(name, download=download), name)
    except FileNotFoundError:
        pass
    from minari.storage import get_dataset_path

    try:
        local = sorted(minari.list_local_datasets())
    except Exception:  # a damaged cache entry must not hide the real problem, the missing id
        local = []
    close = difflib.get_close_matches(name, local, n=3)
    hint = f"; close local ids: {', '.join(close)}" if close else (f"; local ids: {', '.join(local)}" if local else "")
    raise FileNotFoundError(
        f"no Minari dataset {name!r} in the local cache {str(get_dataset_path())!r} (set MINARI_DATASETS_PATH to "
        f"read another){hint}. Download it with `minari download {name}` or load_minari({name!r}, download=True) "
        "(downloads need network access)"
    ) from None


def _opened(open_dataset: Any, name: str) -> Any:
    """``open_dataset()``, with what Minari and h5py raise on a damaged or foreign dataset as a DatasetError."""
    try:
        return open_dataset()
    except FileNotFoundError:
        raise
    except ValueError as error:
        raise DatasetError(f"{name!r} is neither a Minari dataset folder nor a Minari id ({error})") from None
    except _DAMAGED as error:
        raise DatasetError(
            f"Minari dataset {name!r} is damaged or unreadable ({type(error).__name__}: {error})"
        ) from None


def _flatten(infos: dict[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Nested info dicts as ``a/b`` keys."""
    flat: dict[str, np.ndarray] = {}
    for key, value in infos.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{name}/"))
        else:
            flat[name] = np.asarray(value)
    return flat


@dataclass
class MinariTransitions:
    """
    A Minari dataset as transitions.

    :param buffer: the transitions, episode after episode
    :param infos: per-transition infos (``a/b`` for nested keys), the info of the step's start state: Minari's
        T + 1 infos lose their last, per-step infos of length T are kept as they are
    :param metadata: the dataset's Minari metadata (``ref_min_score``, ``ref_max_score``, ``env_spec``...)
    :param env_id: the env the data was collected in (None: not recorded)
    :param episode_starts: the buffer row where each episode starts
    :param dropped_infos: info keys that could not be aligned with the transitions, and why
    """

    buffer: ReplayBuffer
    infos: dict[str, np.ndarray]
    metadata: dict[str, Any]
    env_id: str | None
    episode_starts: np.ndarray
    dropped_infos: dict[str, str] = field(default_factory=dict)


def minari_env_id(dataset: Any) -> str | None:
    """:return: the id of the env a Minari dataset was collected in (its eval env when only that is recorded)"""
    spec = dataset.env_spec
    if spec is not None:
        return spec.id
    recorded = dataset.storage.metadata.get("eval_env_spec")
    if isinstance(recorded, str):
        try:
            return json.loads(recorded).get("id")
        except (ValueError, AttributeError):
            return None
    return None


def read_minari(name: str, download: bool = False) -> MinariTransitions:
    """
    Read a Minari dataset into a replay buffer (:func:`~sb3_bcq.common.transitions.transitions_buffer` checks it).

    :param name: a Minari id or dataset folder (see :func:`open_minari`)
    :param download: fetch a missing id from Minari's remote
    :return: the transitions, infos and metadata
    """
    dataset = open_minari(name, download)
    source = f"Minari dataset {minari_name(name)!r}"
    try:
        return _read_transitions(dataset, source)
    except (DatasetError, FileNotFoundError):
        raise
    except (*_DAMAGED, ValueError) as error:
        raise DatasetError(f"{source} is damaged or unreadable ({type(error).__name__}: {error})") from None


def _episode_observations(observations: Any, space: Any, source: str, episode: Any) -> dict[str | None, np.ndarray]:
    """An episode's T + 1 observations by Dict key (None: a flat space's one array)."""
    if isinstance(space, spaces.Dict):
        if not isinstance(observations, dict) or set(observations) != set(space.spaces):
            found = sorted(observations) if isinstance(observations, dict) else type(observations).__name__
            raise DatasetError(f"{source}: episode {episode} holds observations {found} for the space {space}")
        return {key: np.asarray(observations[key]) for key in space.spaces}
    return {None: np.asarray(observations)}


def _read_transitions(dataset: Any, source: str) -> MinariTransitions:
    space = dataset.observation_space
    problem = observation_space_problem(space)
    if problem is not None:
        raise DatasetError(
            f"{source}: its observation space {space} is not one SB3's buffers hold ({SUPPORTED_OBSERVATIONS}): "
            f"{problem}"
        )
    fields: dict[str, list[Any]] = {key: [] for key in ("obs", "act", "rew", "term", "trunc")}
    infos: dict[str, list[np.ndarray]] | None = None
    dropped: dict[str, str] = {}
    starts = []
    rows = 0
    for episode in dataset.iterate_episodes():
        observations = _episode_observations(episode.observations, space, source, episode.id)
        length = len(episode.rewards)
        for values in observations.values():
            if len(values) != length + 1:
                raise DatasetError(
                    f"{source}: episode {episode.id} has {len(values)} observations for {length} steps (expected "
                    f"{length + 1}: the first and each next one)"
                )
        starts.append(rows)
        rows += length
        fields["obs"].append(observations)
        fields["act"].append(np.asarray(episode.actions))
        fields["rew"].append(np.asarray(episode.rewards))
        fields["term"].append(np.asarray(episode.terminations))
        fields["trunc"].append(np.asarray(episode.truncations))
        step_infos = {}
        for key, value in _flatten(episode.infos or {}).items():
            if value.ndim and len(value) in (length, length + 1):
                step_infos[key] = value[:length]
            else:
                dropped[key] = f"{len(value) if value.ndim else 'no'} rows in an episode of {length} steps"
        if infos is None:
            infos = {key: [value] for key, value in step_infos.items()}
        else:
            for key in set(infos) ^ set(step_infos):
                dropped[key] = f"not in every episode (episode {episode.id})"
            infos = {key: [*values, step_infos[key]] for key, values in infos.items() if key in step_infos}
    if not starts:
        raise DatasetError(f"{source}: no episodes")
    # Each episode's T + 1 observations give its T transitions' s (all but the last) and s' (all but the first).
    obs = {key: np.concatenate([episode[key][:-1] for episode in fields["obs"]]) for key in fields["obs"][0]}
    next_obs = {key: np.concatenate([episode[key][1:] for episode in fields["obs"]]) for key in fields["obs"][0]}
    flat = None in obs
    buffer = transitions_buffer(
        obs[None] if flat else obs,
        np.concatenate(fields["act"]),
        np.concatenate(fields["rew"]),
        next_obs[None] if flat else next_obs,
        np.concatenate(fields["term"]),
        np.concatenate(fields["trunc"]),
        observation_space=dataset.observation_space,
        action_space=dataset.action_space,
        source=source,
    )
    merged = {key: np.concatenate(values) for key, values in (infos or {}).items() if key not in dropped}
    # The spaces are in the buffer; what remains is JSON.
    metadata = {
        key: sorted(value) if isinstance(value, set) else value  # author, author_email
        for key, value in dataset.storage.metadata.items()
        if key not in ("observation_space", "action_space")
    }
    return MinariTransitions(
        buffer,
        merged,
        metadata,
        minari_env_id(dataset),
        np.asarray(starts, dtype=np.int64),
        dropped,
    )


def minari_buffer(source: str | os.PathLike, download: bool = False) -> ReplayBuffer:
    """:return: the replay buffer of a ``minari:<id>`` source (what ``load_buffer`` reads)"""
    return read_minari(str(source), download).buffer
