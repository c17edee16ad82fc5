"""Minari datasets in and out: :func:`load_minari` and :func:`export_minari` (``python -m sb3_bcq.datasets
export-minari``). Both need the ``minari`` extra.

**In.** :func:`load_minari` reads a dataset of the local Minari cache (``MINARI_DATASETS_PATH``, default
``~/.minari/datasets``; ``download=True`` fetches a missing one) into the :class:`~sb3_bcq.datasets.io.Dataset`
that :func:`~sb3_bcq.datasets.load_dataset` returns (:mod:`sb3_bcq.common.minari_source` does the reading, so that
``replay_buffer="minari:<id>"`` works in every algorithm): the buffer, per-transition infos as extras (``qpos`` and
``qvel`` as simulator states), the env id, and the reference scores when the metadata has them.

**Out.** :func:`export_minari` writes one of our dataset folders as a Minari dataset with Minari's own
``create_dataset_from_buffers`` (no jax needed): each env column of the buffer, read in chronological order, is
cut into episodes at every ``done`` and wherever a transition's next observation is not the following one's
observation (so that every transition is kept as it is). Observations go out as Minari stores them: a Dict
dataset's as a dict per key, a Discrete one as one number per step; images unencoded (no JPEG), so that the
transitions come back exactly. Actions go out in the env's units; the simulator states
and every other per-transition extra go out as per-step infos (one row per step: the state before its action, as
D4RL's ``infos/qpos``); our provenance goes into the metadata (``sb3_bcq_provenance``); the reference scores are
the random policy's average return (measured by Minari, 100 episodes by default, or given) and the behavioural
policy's (the average return of the complete episodes in the data, or given), so that
``minari.get_normalized_score`` works. :func:`load_minari` gives back the same transitions.

The export is built under a temporary name in the cache and renamed into place when complete (Minari itself
writes in place); an existing id is refused unless ``overwrite``.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import pathlib
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_bcq.common.buffers import DatasetError, chronological_rows
from sb3_bcq.common.envs import unscale_action
from sb3_bcq.common.evaluation import ReferenceScores
from sb3_bcq.common.files import building
from sb3_bcq.common.minari_source import MINARI_PREFIX, import_minari, minari_folder, minari_name, read_minari
from sb3_bcq.common.observations import observation_space_problem
from sb3_bcq.datasets.imported import imported_dataset, minari_reference_scores
from sb3_bcq.datasets.io import Dataset, load_dataset
from sb3_bcq.datasets.simstate import MUJOCO

PROVENANCE_KEY = "sb3_bcq_provenance"
"""The Minari metadata key that holds the provenance of a dataset exported from one of our folders."""
DEFAULT_REFERENCE_EPISODES = 100  # Minari's num_episodes_average_score


def load_minari(dataset_id_or_path: str | os.PathLike, download: bool = False) -> Dataset:
    """
    Read a Minari dataset as a :class:`~sb3_bcq.datasets.io.Dataset`.

    :param dataset_id_or_path: a Minari id (``mujoco/hopper/expert-v0``, a ``minari:`` prefix allowed) of the local
        cache, or a Minari dataset's folder
    :param download: fetch a missing id from Minari's remote (needs network access)
    :return: the dataset: ``buffer`` (actions scaled to [-1, 1]), ``extras`` (per-transition infos, nested keys
        joined with ``.``), ``provenance`` (``kind: minari``, the env id, ``reference_scores`` when the metadata has
        them, Minari's own record, and our provenance when we exported it), ``sim_states`` when the infos hold
        ``qpos`` and ``qvel``
    :raises FileNotFoundError: the id is not in the local cache (the error says how to download it)
    :raises DatasetError: actions not of a Box, observations of a space SB3's buffers cannot hold (Tuple, Text...),
        or values that fail the checks (non-finite...)
    """
    name = minari_name(str(dataset_id_or_path))
    data = read_minari(name, download)
    metadata = data.metadata
    exported = metadata.get(PROVENANCE_KEY) if isinstance(metadata.get(PROVENANCE_KEY), dict) else None
    sim_kind = ((exported or {}).get("sim_state") or {}).get("kind") or MUJOCO
    extras = {key.replace("/", "."): values for key, values in data.infos.items()}
    source = name if minari_folder(name) is not None else f"{MINARI_PREFIX}{name}"
    minari_record = {
        key: metadata.get(key)
        for key in ("dataset_id", "minari_version", "total_episodes", "total_steps", "algorithm_name", "description")
    }
    minari_record["dropped_infos"] = data.dropped_infos
    record: dict[str, Any] = {"minari": minari_record}
    if exported is not None:
        record["exported_from"] = exported
    return imported_dataset(
        data.buffer, "minari", source, data.env_id, extras, minari_reference_scores(metadata), sim_kind, **record
    )


# --------------------------------------------------------------------------------------------------------------------
# Out


def _episode_slices(
    obs: dict[str | None, np.ndarray], next_obs: dict[str | None, np.ndarray], dones: np.ndarray
) -> list[tuple[int, int]]:
    """
    Chronological transitions of one env column cut into episodes: after every ``done``, and wherever a next
    observation is not the following observation (a cut that a Minari episode, T + 1 observations, cannot span).

    :param obs: the observations by Dict key (None: a flat space's one array)
    :param next_obs: the next observations, keyed alike
    :param dones: the done flags
    :return: (start, stop) pairs covering every transition
    """
    size = len(dones)
    chained = np.ones(max(size - 1, 0), dtype=bool)
    for key, values in obs.items():
        flat_next, flat_obs = next_obs[key].reshape(size, -1), values.reshape(size, -1)
        chained &= np.all(flat_next[:-1] == flat_obs[1:], axis=1)
    ends = np.flatnonzero((dones[:-1] > 0.5) | ~chained) + 1
    bounds = [0, *ends.tolist(), size]
    return list(itertools.pairwise(bounds))


def _minari_observations(space: spaces.Space, values: dict[str | None, np.ndarray]) -> Any:
    """Observations as Minari stores them: a Discrete value as one number (SB3's (1,) dropped), a Dict as a dict."""

    def one(subspace: spaces.Space, array: np.ndarray) -> np.ndarray:
        return array.reshape(len(array)) if isinstance(subspace, spaces.Discrete) else array

    if isinstance(space, spaces.Dict):
        return {key: one(subspace, values[key]) for key, subspace in space.spaces.items()}
    return one(space, values[None])


def _column_observations(buffer: Any, name: str, order: np.ndarray, column: int) -> dict[str | None, np.ndarray]:
    """One env column's observations (``observations`` or ``next_observations``) in ``order``, by Dict key."""
    values = getattr(buffer, name)
    if isinstance(values, dict):
        return {key: array[order, column] for key, array in values.items()}
    return {None: values[order, column]}


def _episode_buffers(data: Dataset) -> list[Any]:
    """The dataset as Minari ``EpisodeBuffer`` s, column by column, each column in chronological order."""
    from minari.data_collector import EpisodeBuffer

    buffer = data.buffer
    if not isinstance(buffer.action_space, spaces.Box):
        raise DatasetError(f"export-minari writes datasets of Box actions, this one has {buffer.action_space}")
    problem = observation_space_problem(buffer.observation_space)
    if problem is not None:
        raise DatasetError(f"export-minari cannot write observations of {buffer.observation_space}: {problem}")
    order = chronological_rows(buffer)
    episodes = []
    for column in range(buffer.n_envs):
        obs = _column_observations(buffer, "observations", order, column)
        next_obs = _column_observations(buffer, "next_observations", order, column)
        dones = buffer.dones[order, column]
        timeouts = buffer.timeouts[order, column] if buffer.handle_timeout_termination else np.zeros_like(dones)
        actions = unscale_action(buffer.action_space, buffer.actions[order, column])
        flat_index = order * buffer.n_envs + column  # the extras are in the buffer's flattened order
        extras = {name: np.asarray(values)[flat_index] for name, values in data.extras.items()}
        for start, stop in _episode_slices(obs, next_obs, dones):
            span = slice(start, stop)
            # T + 1 observations: the episode's s, then the last transition's s'.
            observations = {key: np.concatenate([obs[key][span], next_obs[key][stop - 1 : stop]]) for key in obs}
            episodes.append(
                EpisodeBuffer(
                    observations=_minari_observations(buffer.observation_space, observations),
                    actions=actions[span],
                    rewards=buffer.rewards[order, column][span],
                    terminations=(dones[span] > 0.5) & (timeouts[span] < 0.5),
                    truncations=(timeouts[span] > 0.5) & (dones[span] > 0.5),
                    infos={name: values[span] for name, values in extras.items()} or None,
                )
            )
    return episodes


@contextlib.contextmanager
def _minari_root(path: pathlib.Path) -> Iterator[None]:
    """Point Minari's cache (``MINARI_DATASETS_PATH``, read at each call) at ``path`` for the block."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _behavioural_return(provenance: dict[str, Any]) -> float | None:
    value = (provenance.get("episodes") or {}).get("mean_return")
    return None if value is None else float(value)


@dataclass
class MinariExport:
    """
    A dataset written to the Minari cache.

    :param dataset_id: its Minari id
    :param path: its folder
    :param episodes: number of episodes written
    :param steps: number of steps (transitions)
    :param reference_scores: the reference scores written, or None (not enough to compute them)
    """

    dataset_id: str
    path: pathlib.Path
    episodes: int
    steps: int
    reference_scores: ReferenceScores | None


def export_minari(
    folder: str | os.PathLike,
    dataset_id: str,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    reference_episodes: int = DEFAULT_REFERENCE_EPISODES,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    overwrite: bool = False,
    verify: bool = True,
) -> MinariExport:
    """
    Write one of our dataset folders as a Minari dataset in the local Minari cache.

    :param folder: the dataset folder (read from its ``replay_buffer.npz``, never from the pickle)
    :param dataset_id: the Minari id, ``<namespace>/<name>-v<version>``
    :param ref_min_score: the random policy's average return (None: the folder's recorded reference scores, else
        Minari measures it over ``reference_episodes`` episodes of the dataset's env, seeded 123)
    :param ref_max_score: the expert's return (None: the folder's recorded reference scores, else the behavioural
        policy's, the mean return of the complete episodes in the data)
    :param reference_episodes: episodes of Minari's random-policy measurement
    :param author: Minari's ``author``
    :param author_email: Minari's ``author_email``
    :param code_permalink: Minari's ``code_permalink``
    :param description: Minari's ``description`` (None: one naming the folder, the kind and the env)
    :param overwrite: replace a Minari dataset of the same id
    :param verify: check the folder's files against their SHA-256 first
    :return: what was written
    """
    minari = import_minari()
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import create_namespace, list_local_namespaces
    from minari.storage import get_dataset_path

    try:
        namespace = parse_dataset_id(dataset_id)[0]
    except ValueError as error:
        raise ValueError(f"--id {dataset_id!r}: expected <namespace>/<name>-v<version> ({error})") from None
    data = load_dataset(folder, verify=verify)
    provenance = data.provenance
    env_id = provenance.get("env_id")
    episodes = _episode_buffers(data)
    recorded = ReferenceScores.from_json(provenance.get("reference_scores"))
    if recorded is not None:
        ref_min_score = recorded.min if ref_min_score is None else ref_min_score
        ref_max_score = recorded.max if ref_max_score is None else ref_max_score
    if ref_max_score is None:
        ref_max_score = _behavioural_return(provenance)
    if env_id is None and ref_max_score is not None and ref_min_score is None:
        ref_max_score = None  # no env to measure a random policy in, and no random return given: no scores
    final = pathlib.Path(get_dataset_path(dataset_id))
    if namespace is not None and namespace not in list_local_namespaces():
        create_namespace(namespace)
    kind = provenance.get("kind", "dataset")
    with building(final, overwrite) as tmp, warnings.catch_warnings():
        # Minari nags about every metadata field left None (author, code_permalink, eval_env...).
        warnings.filterwarnings("ignore", category=UserWarning, module=r"minari\b.*")
        with _minari_root(tmp / "root"):
            created = minari.create_dataset_from_buffers(
                dataset_id,
                episodes,
                env=env_id if env_id is not None and ref_max_score is not None else None,
                algorithm_name=f"sb3_bcq {kind}",
                author=author,
                author_email=author_email,
                code_permalink=code_permalink,
                observation_space=data.buffer.observation_space,
                action_space=data.buffer.action_space,
                ref_min_score=ref_min_score,
                ref_max_score=ref_max_score,
                num_episodes_average_score=reference_episodes,
                description=description or f"sb3_bcq {kind} dataset of {env_id}, exported from {folder}",
                jpeg_encoding=False,
            )
            extra: dict[str, Any] = {PROVENANCE_KEY: provenance}
            if env_id is None and ref_max_score is not None and ref_min_score is not None:
                extra.update(ref_min_score=float(ref_min_score), ref_max_score=float(ref_max_score))
            created.storage.update_metadata(extra)
            metadata = dict(created.storage.metadata)
        shutil.move(str(tmp / "root" / dataset_id / "data"), str(tmp / "data"))
        shutil.rmtree(tmp / "root")
    return MinariExport(
        dataset_id, final, len(episodes), int(metadata["total_steps"]), minari_reference_scores(metadata)
    )


__all__ = ["PROVENANCE_KEY", "MinariExport", "export_minari", "load_minari"]
