"""A dataset's most recent transitions as a dataset of their own (``python -m sb3_bcq.datasets subset``).

Issue 31 asks whether BCQ falls below its behavioural agent in the concurrent setting because its generator models
the whole buffer, most of it from the agent's early policies: training on the buffer's last part only, where the
agent's current policy dominates, tests that. The subset keeps the chronological order of the source (a buffer that
wrapped around is read from its oldest row), its simulator states and other per-transition arrays row for row, and
the source's provenance, with a ``subset`` record naming the source folder, its files' SHA-256 and the rows taken,
and its behavioural model. The episode statistics leave out the first episode when the subset cut it.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import DictReplayBuffer

from sb3_bcq.common.buffers import chronological_rows
from sb3_bcq.common.errors import DatasetError
from sb3_bcq.datasets.io import MODEL_NAME, load_dataset, write_dataset

# What write_dataset records afresh for the subset; the rest of the source's provenance says how the data was made.
_RECOMPUTED = ("format", "format_version", "size", "episodes", "files", "created", "versions")
_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _rows(values: Any, index: np.ndarray) -> Any:
    return {key: array[index] for key, array in values.items()} if isinstance(values, dict) else values[index]


def take_last(source: str | os.PathLike, out: str | os.PathLike, last: int, overwrite: bool = False) -> pathlib.Path:
    """
    Write the ``last`` most recent transitions of a dataset folder as a new dataset folder.

    :param source: a dataset folder
    :param out: the folder to write (refused if it exists, unless ``overwrite``)
    :param last: transitions to keep, per env column of the buffer (the buffer's rows), counted back from its
        newest
    :param overwrite: replace an existing ``out``
    :return: the written folder
    """
    if isinstance(last, bool) or not isinstance(last, (int, np.integer)) or last < 1:
        raise ValueError(f"last must be a positive whole number of transitions, got {last!r}")
    source, out = pathlib.Path(source), pathlib.Path(out)
    if out.resolve() == source.resolve():
        raise ValueError(f"the subset's folder {str(out)!r} is its source: write it elsewhere")
    dataset = load_dataset(source)
    buffer = dataset.buffer
    order = chronological_rows(buffer)
    rows = len(order)
    if last > rows:
        raise DatasetError(f"{str(source)!r} holds {rows} transitions per env column, fewer than last={last}")
    index = order[rows - last :]
    subset = type(buffer)(
        last,
        buffer.observation_space,
        buffer.action_space,
        device="cpu",
        n_envs=buffer.n_envs,
        handle_timeout_termination=buffer.handle_timeout_termination,
    )
    for name in _FIELDS:
        values = _rows(getattr(buffer, name), index)  # a dataset never holds a memory-optimised buffer (npz.py)
        target = getattr(subset, name)
        if isinstance(subset, DictReplayBuffer) and name in ("observations", "next_observations"):
            for key in target:
                target[key][...] = values[key]
        else:
            target[...] = values
    subset.full, subset.pos = True, 0
    # Per-transition arrays are stored flattened over env columns, row by row.
    extras = {
        name: values.reshape(rows, buffer.n_envs, *values.shape[1:])[index].reshape(
            last * buffer.n_envs, *values.shape[1:]
        )
        for name, values in dataset.extras.items()
    }
    provenance = {key: value for key, value in dataset.provenance.items() if key not in _RECOMPUTED}
    provenance["subset"] = {
        "source": str(source.resolve()),
        "source_files": dataset.provenance.get("files"),
        "source_size": rows * buffer.n_envs,
        "last": int(last),
        "first_row": int(rows - last),
    }
    # The first episode is cut off unless the row before the subset ended one (in every column: a column whose
    # episode did end loses its first complete one from the statistics, never gains a partial one).
    first_complete = None if last == rows else bool(np.all(buffer.dones[order[rows - last - 1]] > 0.5))
    model = source / MODEL_NAME
    return write_dataset(
        out,
        subset,
        provenance,
        extras=extras,
        overwrite=overwrite,
        model_file=model if model.is_file() else None,
        first_episode_complete=first_complete,
    )
