"""A grid's task folders: their layout, their state (finished, running, unfinished) and their clearing for a retry.

``<root>/<task.path>/`` holds what the task writes, and the bookkeeping: ``task.json`` (the task), ``attempts.json``
(one entry per attempt), ``log.txt`` (every attempt's output), ``.lock`` (held by the task's process while it runs)
and, written last once its outputs are found, ``done.json``. A folder without ``done.json`` is unfinished, whatever
else it holds, and is never read as a result.
"""

from __future__ import annotations

import pathlib
import shutil
from typing import Any

from sb3_bcq.common.buffers import NPZ_NAME, PROVENANCE_NAME
from sb3_bcq.common.files import exclusive_lock, read_json, write_json
from sb3_bcq.experiments.planning import Task

DONE_NAME = "done.json"
TASK_NAME = "task.json"
ATTEMPTS_NAME = "attempts.json"
LOCK_NAME = ".lock"
LOG_NAME = "log.txt"
GRID_LOCK_NAME = ".grid.lock"


def done_record(root: pathlib.Path, task: Task) -> dict[str, Any] | None:
    """:return: the task's ``done.json``, or None when it is not finished"""
    return read_json(root / task.path / DONE_NAME)


def is_done(root: pathlib.Path, path: str) -> bool:
    """Whether the task folder ``path`` holds a ``done.json``."""
    return (root / path / DONE_NAME).is_file()


def dataset_digests(folder: pathlib.Path) -> dict[str, str]:
    """:return: each file of the dataset a task folder holds and its SHA-256, as the dataset's provenance records
    them (empty: no dataset)"""
    files = (read_json(folder / "dataset" / PROVENANCE_NAME) or {}).get("files", {})
    return {name: entry["sha256"] for name, entry in files.items() if isinstance(entry, dict) and "sha256" in entry}


def input_digests(root: pathlib.Path, task: Task) -> dict[str, dict[str, str]]:
    """:return: the datasets a task reads, per dependency: what ``done.json`` records as its ``inputs``"""
    return {dep: digests for dep in task.deps if (digests := dataset_digests(root / dep))}


def changed_inputs(root: pathlib.Path, task: Task, record: dict[str, Any]) -> list[str]:
    """
    :param record: the finished task's ``done.json``
    :return: each dataset file the task ran on (its record's ``inputs``) that its dependency's folder now holds with
        other contents, naming both digests (empty also for a record without ``inputs``)
    """
    recorded = record.get("inputs") or {}
    changed = []
    for dep, now in input_digests(root, task).items():
        for name, then in recorded.get(dep, {}).items():
            if name in now and now[name] != then:
                changed.append(f"{dep}/dataset/{name}: SHA-256 {then[:12]} when it ran, {now[name][:12]} now")
    return changed


def missing_outputs(task: Task, folder: pathlib.Path) -> list[str]:
    """What a task must have written, and has not."""
    params = task.params
    if task.kind == "train":
        wanted = ["evaluations.npz"] if params["protocol"]["eval_freq"] else []
        models = list((folder / "zoo" / params["algo"]).glob(f"*/{params['env_id']}.zip"))
        missing = [name for name in wanted if not (folder / name).is_file()]
        return missing + ([] if models else [f"zoo/{params['algo']}/*/{params['env_id']}.zip"])
    # A dataset is its provenance and its arrays: a copy holding only the small files has the first alone.
    dataset = ["dataset/provenance.json", f"dataset/{NPZ_NAME}"]
    wanted = {
        "fixed_data": dataset,
        "imitation_data": dataset,
        "noisy_data": dataset,
        "random_data": dataset,
        "expert": [f"seed_{params.get('seed')}.zip"],
        "experts": ["experts/experts.json"],
        "concurrent": ["concurrent/run.json"],
        "author_train": ["author.json", *(["evaluations.npz"] if params.get("protocol", {}).get("eval_freq") else [])],
    }[task.kind]
    if task.kind == "experts":
        # The experts the datasets are collected with, as the index names them.
        index = read_json(folder / "experts" / "experts.json") or {}
        wanted += [f"experts/{name}" for name in index.get("kept", [])]
    return [name for name in wanted if not (folder / name).exists()]


def _kept_on_retry(task: Task) -> tuple[str, ...]:
    """What a retry keeps besides the bookkeeping: the datasets module's checkpoints and the logs they resume."""
    if task.kind == "fixed_data":
        return ("dataset.partial", "behavioral")
    if task.kind == "concurrent":
        return ("concurrent.partial", "protocol")
    if task.kind == "expert":
        return (f"seed_{task.params['seed']}.zip.partial",)
    return ()


def clear_folder(task: Task, folder: pathlib.Path) -> None:
    """
    Empty an unfinished task folder for a new attempt. With the same settings as before, the checkpoints (and the
    logs they resume) stay; with other settings, only the bookkeeping does.
    """
    previous = read_json(folder / TASK_NAME)
    same = previous is not None and previous.get("config_hash") == task.config_hash
    keep = {LOCK_NAME, ATTEMPTS_NAME, LOG_NAME, *(_kept_on_retry(task) if same else ())}
    for item in folder.iterdir() if folder.is_dir() else ():
        if item.name in keep:
            continue
        if item.is_dir() and not item.is_symlink():
            shutil.rmtree(item)
        else:
            item.unlink()


def is_running(folder: pathlib.Path) -> bool:
    """Whether a task process holds the folder's lock now."""
    if not (folder / LOCK_NAME).exists():
        return False
    with exclusive_lock(folder / LOCK_NAME) as fd:
        return fd is None


def read_attempts(folder: pathlib.Path) -> list[dict[str, Any]]:
    """:return: the folder's ``attempts.json`` entries, oldest first"""
    return (read_json(folder / ATTEMPTS_NAME) or {}).get("attempts", [])


def record_attempt(folder: pathlib.Path, entry: dict[str, Any], update: bool = False) -> int:
    """
    Add an attempt to ``attempts.json``, or complete the last one.

    :param folder: the task folder
    :param entry: what to record (start, pid, host; or rc, wall time, reason)
    :param update: merge ``entry`` into the last attempt instead of adding one
    :return: the number of attempts
    """
    entries = read_attempts(folder)
    if update and entries:
        entries[-1].update(entry)
    else:
        entries.append(entry)
    write_json(folder / ATTEMPTS_NAME, {"attempts": entries})
    return len(entries)
