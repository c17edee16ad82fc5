"""Writing files and folders so that no reader ever sees half of one: every writer of the package comes here.

A file is written under a hidden temporary name beside it (``.<stem>.tmp-<pid>-<token><suffix>``: the same folder,
so that the final rename is atomic, and the same suffix, so that writers which append one, ``np.savez`` and SB3's
``save``, leave the name alone) and renamed into place once complete. A folder is built the same way, under a
temporary sibling, and renamed into place once the block that fills it completes. A killed process leaves at most a
hidden temporary, never a file or a folder that looks complete.

Two processes must not build the same output at once: :func:`output_lock` holds an exclusive lock beside it for as
long as a run works on it, and refuses a second one with :class:`OutputBusyError`.

Nothing here syncs to disk: a killed process loses nothing that was renamed into place, but a machine that loses
power may (a dataset's SHA-256 record finds such damage).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pathlib
import secrets
import shutil
from collections.abc import Iterator
from typing import Any

import numpy as np


class OutputBusyError(RuntimeError):
    """Another process holds the lock of an output: it is being written now."""


def jsonable(value: Any) -> Any:
    """
    A value as it is recorded in JSON (and compared when a run resumes): dicts with string keys, lists, numbers,
    strings, booleans and None as they are, numpy values and arrays as Python ones, paths as strings, anything else
    by its ``repr``.

    :param value: the value
    :return: its JSON form
    """
    if isinstance(value, dict):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(item) for item in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, pathlib.PurePath):
        return str(value)
    return repr(value)


def temporary_sibling(path: str | os.PathLike) -> pathlib.Path:
    """:return: a fresh hidden name beside ``path`` with its suffix, unique to this process and call"""
    path = pathlib.Path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")


def _remove(path: pathlib.Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """
    Write a file (or a folder) through a temporary name: the block writes the yielded path, which is renamed to
    ``path`` if the block completes and removed if it raises. An existing ``path`` is replaced.

    :param path: the final path
    :return: (yields) the temporary path to write
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write JSON atomically, values converted by :func:`jsonable`."""
    write_text(path, json.dumps(jsonable(data), indent=2, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike) -> Any | None:
    """:return: the JSON in a file, or None when it is missing or not readable JSON (a record not written yet)"""
    try:
        return json.loads(pathlib.Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def savez(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """``np.savez`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        # numpy's default allow_pickle, named: an array called "allow_pickle" is refused, not taken for the flag.
        np.savez(handle, allow_pickle=True, **arrays)


def check_output(path: str | os.PathLike, overwrite: bool, folder: bool | None = None) -> pathlib.Path:
    """
    Refuse an output path that exists, unless ``overwrite``; never replace a folder by a file or the reverse.

    :param path: the file or folder to be written
    :param overwrite: replace it when it exists
    :param folder: whether the output is a folder (None: either)
    :return: the path
    """
    path = pathlib.Path(path)
    if not path.exists():
        return path
    if not overwrite:
        raise FileExistsError(f"{str(path)!r} exists; pass overwrite=True (--overwrite) to replace it")
    if folder is not None and path.is_dir() != folder:
        raise FileExistsError(
            f"{str(path)!r} is a {'folder' if path.is_dir() else 'file'}; refusing to replace it with a "
            f"{'folder' if folder else 'file'}"
        )
    return path


def _previous(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(f".{path.name}.old")


def recover(path: str | os.PathLike) -> None:
    """
    Finish a replacement by :func:`building` that was interrupted between its two renames: the previous folder is
    put back when the new one never arrived, and removed when it did.

    :param path: the folder
    """
    path = pathlib.Path(path)
    old = _previous(path)
    if old.exists():
        if path.exists():
            _remove(old)
        else:
            os.replace(old, path)


def remove_temporaries(path: str | os.PathLike) -> None:
    """
    Remove the temporaries that killed writers of ``path`` left beside it. Only for a caller that holds the
    output's lock (:func:`output_lock`): any temporary of it is then a dead process's.

    :param path: the file or folder
    """
    path = pathlib.Path(path)
    if path.parent.is_dir():
        for item in path.parent.glob(f".{path.stem}.tmp-*{path.suffix}"):
            _remove(item)


@contextlib.contextmanager
def building(path: str | os.PathLike, overwrite: bool = False) -> Iterator[pathlib.Path]:
    """
    Build a folder under a temporary sibling name and move it into place only if the block completes.

    :param path: the final folder
    :param overwrite: replace an existing folder (it is removed only once the new one is complete)
    :return: (yields) the temporary folder to fill
    """
    path = pathlib.Path(path)
    recover(path)
    check_output(path, overwrite, folder=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_sibling(path)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    check_output(path, overwrite, folder=True)
    old = _previous(path)
    _remove(old)
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    _remove(old)


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike) -> Iterator[int | None]:
    """
    An exclusive ``flock`` on ``path``, without waiting. The operating system releases it when the process dies,
    however it dies, so a killed process never leaves anything locked; the file is removed on release.

    :param path: the lock file (created if missing)
    :return: (yields) its descriptor while the lock is held, or None when another process holds it
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(3):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            yield None
            return
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        # The previous holder removed the file between our open and our lock: lock the new one instead.
        os.close(fd)
    else:
        yield None
        return
    try:
        yield fd
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)


def lock_path(path: str | os.PathLike) -> pathlib.Path:
    """:return: the lock file of an output: ``.<name>.lock`` beside it"""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.lock")


@contextlib.contextmanager
def output_lock(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """
    Hold the lock of an output (:func:`lock_path`) for the duration of the block, so that a second process
    building the same output (and its ``.partial`` checkpoints) is refused instead of writing into the same
    folders.

    Once it holds the lock it removes what killed writers of the output left (:func:`remove_temporaries`,
    :func:`recover`).

    :param path: the output file or folder
    :return: (yields) the lock file
    :raises OutputBusyError: another process holds the lock
    """
    lock = lock_path(path)
    with exclusive_lock(lock) as fd:
        if fd is None:
            raise OutputBusyError(
                f"another process is writing {str(path)!r} (it holds {str(lock)!r}); wait for it to finish or stop "
                "it, then run again"
            )
        remove_temporaries(path)
        recover(path)
        yield lock


@contextlib.contextmanager
def claimed_output(path: str | os.PathLike, overwrite: bool, folder: bool | None = None) -> Iterator[pathlib.Path]:
    """
    What every writer of an output does first: hold its lock (:func:`output_lock`), then refuse it if it exists
    (:func:`check_output`), for the duration of the block that writes it.

    :param path: the output file or folder
    :param overwrite: replace it when it exists
    :param folder: whether the output is a folder (None: either)
    :return: (yields) the path
    """
    with output_lock(path):
        yield check_output(path, overwrite, folder)
