"""The torch thread count of a training run, chosen from the cores that are idle when it starts, and of a
``predict`` call outside training (one thread unless someone chose another: :func:`inference_threads`).

Two torch threads on two cores run BCQ's step faster than one on an idle machine, and several times slower when
another process keeps one of the cores busy: each product waits for the thread that shares a core (measured in
docs/benchmarks.md). No fixed count wins both, so by default a run counts the cores of its CPU set that were idle
over a short window before it starts (Linux's ``/proc/stat``) and takes one thread per idle core.

While it trains, a run whose count nobody chose re-chooses it every few seconds (:func:`rebalance_threads`): one
thread per core that was idle or its own over the last stretch, so that a run started beside another at the same
moment (both find every core idle), or one that another run joins later, gives up the thread that would share a
core.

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
from stable_baselines3.common.callbacks import BaseCallback

from sb3_bcq.common.utils import denormals_flushed, set_flush_denormal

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
# How often a training run whose count nobody chose re-chooses it, from what the cores did since its last choice.
REBALANCE_S = 5.0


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
    return sum(share >= _IDLE_SHARE for share in idle_shares(before, after))


def idle_shares(before: dict[int, tuple[int, int]], after: dict[int, tuple[int, int]]) -> list[float]:
    """
    :param before: :func:`parse_cpu_times` at the start of a window
    :param after: the same at its end
    :return: for each of this process's cores, the share of the window it was idle (0 to 1)
    """
    try:
        allowed = os.sched_getaffinity(0)
    except AttributeError:
        allowed = set(after)
    shares = []
    for core in sorted(allowed & before.keys() & after.keys()):
        idle_ticks, all_ticks = (after[core][k] - before[core][k] for k in (0, 1))
        if all_ticks > 0:
            shares.append(idle_ticks / all_ticks)
    return shares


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


def balanced_threads(idle: float, own: float, cores: int) -> int:
    """
    The count for a training run's next stretch, when nobody chose one.

    :param idle: its cores' idle time over the last stretch, in cores (0 to ``cores``)
    :param own: this process's CPU time over the same stretch, in cores
    :param cores: how many cores the process may run on
    :return: one thread per core that was idle or this process's (at least one, at most ``cores``): the threads it
        can have without sharing a core with another process
    """
    return max(1, min(cores, int(idle + own + 0.5)))


class _Balance:
    """The last choice of a training run whose count nobody chose, and what the cores had done by then."""

    def __init__(self, threads: int) -> None:
        self.threads = threads
        self.cores = available_cores()
        self._mark()

    def _mark(self) -> None:
        self.wall, self.cpu, self.stat = time.monotonic(), time.process_time(), _cpu_times()

    def step(self) -> int:
        if time.monotonic() - self.wall < REBALANCE_S:
            return self.threads
        wall, cpu, before = self.wall, self.cpu, self.stat
        self._mark()
        if before is None or self.stat is None:
            return self.threads
        idle = sum(idle_shares(before, self.stat))
        threads = balanced_threads(idle, (self.cpu - cpu) / (self.wall - wall), self.cores)
        if threads != self.threads:
            th.set_num_threads(threads)
            # The flush-to-zero mode is per thread: threads that a larger pool adds must have it too.
            set_flush_denormal(denormals_flushed())
            self.threads = threads
        return threads


_BALANCE: ContextVar[_Balance | None] = ContextVar("sb3_bcq_balance", default=None)


@contextmanager
def training_threads(requested: int | None = None, rebalance: bool = True) -> Iterator[int]:
    """
    Run the block on :func:`choose_threads`'s count of torch threads, then restore the count found before. Where
    nobody chose the count, :func:`rebalance_threads` re-chooses it inside the block unless ``rebalance`` is False.

    :param requested: a fixed count (None: choose)
    :param rebalance: whether the count may change inside the block (False: a graph compiled for one count, which
        ``torch.compile`` would compile again for each new one)
    :return: the count chosen at the start
    """
    previous = th.get_num_threads()
    fixed = not rebalance or chosen_threads(requested) is not None
    threads = choose_threads(requested)
    th.set_num_threads(threads)
    token = _IN_TRAINING.set(True)
    balance = _BALANCE.set(None if fixed else _Balance(threads))
    try:
        yield threads
    finally:
        _BALANCE.reset(balance)
        _IN_TRAINING.reset(token)
        th.set_num_threads(previous)


def rebalance_threads() -> int:
    """
    Called once per iteration by a training loop: inside :func:`training_threads` with a count that nobody chose,
    every :data:`REBALANCE_S` seconds, the count becomes :func:`balanced_threads`'s for the stretch since the last
    choice (two runs started together on two idle cores each took both, and each gives one up; a run alone on
    one thread of two idle cores takes the second). Elsewhere it changes nothing.

    :return: the thread count now
    """
    balance = _BALANCE.get()
    return th.get_num_threads() if balance is None else balance.step()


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


class RebalanceThreads(BaseCallback):
    """:func:`rebalance_threads` at every env step of SB3's own ``learn()`` (the behavioural agents that make the
    datasets), inside :func:`training_threads`, as the offline training loop calls it at every iteration."""

    def _on_step(self) -> bool:
        rebalance_threads()
        return True
