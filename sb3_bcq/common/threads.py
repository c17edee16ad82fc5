"""The torch thread count of a training run, chosen from the cores that are idle when it starts, and of a
``predict`` call outside training (one thread unless someone chose another: :func:`inference_threads`).

Two torch threads on two cores run BCQ's step faster than one on an idle machine, and several times slower when
another process keeps one of the cores busy: each product waits for the thread that shares a core (measured in
docs/benchmarks.md). No fixed count wins both, so by default a run counts the cores of its CPU set that were idle
over a short window before it starts (Linux's ``/proc/stat``) and takes one thread per idle core.

A count that someone chose wins, in this order: a model's ``num_threads``, the ``SB3_BCQ_THREADS`` variable (a whole
number), torch's count when ``OMP_NUM_THREADS`` is set, and a count set with ``torch.set_num_threads`` before the
run to anything other than what torch had when this module was imported (its start-up default, unless it was set
before).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch as th

THREADS_VARIABLE = "SB3_BCQ_THREADS"
# OpenMP's own setting, which torch's start-up count follows: someone who set it chose the count.
_OPENMP_VARIABLE = "OMP_NUM_THREADS"
# torch's count when the package was imported: a different count at a run's start was set by someone, and is kept.
_START_UP_THREADS = th.get_num_threads()
# A core counts as idle when at least this share of its time in the window was idle.
_IDLE_SHARE = 0.5
# True inside training_threads: inference_threads leaves the count of a running learn() as it is.
_IN_TRAINING: ContextVar[bool] = ContextVar("sb3_bcq_in_training", default=False)
_WINDOW_S = 0.2


def _cpu_times() -> dict[int, tuple[int, int]] | None:
    """Per core: (idle ticks, all ticks) since boot, from /proc/stat; None where it cannot be read."""
    try:
        with open("/proc/stat") as stat:
            return parse_cpu_times(stat.read())
    except OSError:
        return None


def parse_cpu_times(text: str) -> dict[int, tuple[int, int]]:
    """
    :param text: the content of Linux's ``/proc/stat``
    :return: per core number: (idle ticks, all ticks), idle counting ``iowait`` and all counting user to steal
    """
    times = {}
    for line in text.splitlines():
        name, *values = line.split() or [""]
        if name.startswith("cpu") and name[3:].isdigit():
            ticks = [int(value) for value in values[:8]]
            times[int(name[3:])] = (ticks[3] + ticks[4], sum(ticks))  # idle + iowait; user to steal
    return times


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def idle_cores(window_s: float = _WINDOW_S) -> int | None:
    """
    :param window_s: how long to watch the cores
    :return: how many of this process's cores were mostly idle over the window, or None where that cannot be read
    """
    before = _cpu_times()
    if before is None:
        return None
    time.sleep(window_s)
    after = _cpu_times() or {}
    try:
        allowed = os.sched_getaffinity(0)
    except AttributeError:
        allowed = set(after)
    idle = 0
    for core in allowed & before.keys() & after.keys():
        idle_ticks, all_ticks = (after[core][k] - before[core][k] for k in (0, 1))
        if all_ticks > 0 and idle_ticks / all_ticks >= _IDLE_SHARE:
            idle += 1
    return idle


def chosen_threads(requested: int | None = None) -> int | None:
    """
    A thread count that someone chose: ``requested`` when given, else ``SB3_BCQ_THREADS`` when set, else torch's
    current count when ``OMP_NUM_THREADS`` is set or the count changed since start-up.

    :param requested: a fixed count (None: look for one)
    :return: the count, or None where nobody chose one
    """
    if requested is None:
        variable = os.environ.get(THREADS_VARIABLE, "").strip()
        if variable:
            if not variable.isdigit() or int(variable) < 1:
                raise ValueError(f"{THREADS_VARIABLE}={variable!r}: expected a whole number of threads, at least 1")
            requested = int(variable)
    if requested is not None:
        if requested < 1:
            raise ValueError(f"num_threads must be at least 1, got {requested}")
        return requested
    if th.get_num_threads() != _START_UP_THREADS or _OPENMP_VARIABLE in os.environ:
        return th.get_num_threads()
    return None


def choose_threads(requested: int | None = None) -> int:
    """
    The thread count for a run: :func:`chosen_threads`'s where someone chose one, else one per idle core (at least
    one; torch's count where idleness cannot be read).

    :param requested: a fixed count (None: choose)
    :return: the count
    """
    chosen = chosen_threads(requested)
    if chosen is not None:
        return chosen
    idle = idle_cores()
    if idle is None:
        return th.get_num_threads()
    return max(1, min(idle, available_cores()))


@contextmanager
def training_threads(requested: int | None = None) -> Iterator[int]:
    """
    Run the block on :func:`choose_threads`'s count of torch threads, then restore the count found before.

    :param requested: a fixed count (None: choose)
    :return: the count used
    """
    previous = th.get_num_threads()
    threads = choose_threads(requested)
    th.set_num_threads(threads)
    token = _IN_TRAINING.set(True)
    try:
        yield threads
    finally:
        _IN_TRAINING.reset(token)
        th.set_num_threads(previous)


@contextmanager
def inference_threads(requested: int | None = None) -> Iterator[int]:
    """
    Run a ``predict`` call on :func:`chosen_threads`'s count, else on one thread, then restore the count found
    before. One action's products (100 candidates through 400-300 networks) are too small for a second thread to
    pay: with another process busy on one of two cores, two Pendulum-v1 episodes took 2.1-3.5 s at 2 threads against
    0.9-1.0 s at 1 (docs/benchmarks.md), and a per-call measure of idle cores would cost more than the call.

    Inside :func:`training_threads` (an evaluation callback during ``learn()``) the training's count stays: the
    subnormal flush was set on the threads of its pool, which a resize could replace.

    :param requested: a fixed count (None: one unless someone chose another)
    :return: the count used
    """
    previous = th.get_num_threads()
    threads = previous if _IN_TRAINING.get() else chosen_threads(requested) or 1
    if threads != previous:
        th.set_num_threads(threads)
    try:
        yield threads
    finally:
        if threads != previous:
            th.set_num_threads(previous)
