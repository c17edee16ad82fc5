"""The thread count of a training run (sb3_bcq.common.threads): chosen counts win, otherwise one per idle core."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EveryNTimesteps

from sb3_bcq import BC
from sb3_bcq.common import threads
from tests.conftest import SMALL_NET


@pytest.fixture
def start_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """torch's count as at start-up, nobody's choice, and no variable set."""
    monkeypatch.delenv(threads.THREADS_VARIABLE, raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "_START_UP_THREADS", th.get_num_threads())


def ticks(idle_share: dict[int, float], total: int = 1000) -> dict[int, tuple[int, int]]:
    return {core: (int(share * total), total) for core, share in idle_share.items()}


@pytest.mark.parametrize(
    ("shares", "expected"),
    [({0: 0.95, 1: 0.9}, 2), ({0: 0.95, 1: 0.02}, 1), ({0: 0.1, 1: 0.2}, 0), ({0: 0.5, 1: 0.49}, 1)],
)
def test_idle_cores_counts_the_cores_mostly_idle_over_the_window(monkeypatch, shares, expected):
    readings = iter([ticks({0: 0, 1: 0}, total=0), ticks(shares)])
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(readings))
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1})
    assert threads.idle_cores(window_s=0) == expected


def test_idle_cores_from_readings_since_boot(monkeypatch):
    """The shares are of the ticks within the window (after minus before), not of the counts since boot."""
    before = {0: (9000, 10000), 1: (100, 10000), 2: (50, 100)}
    after = {0: (9100, 11000), 1: (1100, 11000), 2: (51, 101)}  # core 0 busy, 1 idle, 2 one idle tick
    readings = iter([before, after])
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(readings))
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1, 2})
    assert threads.idle_cores(window_s=0) == 2
    readings = iter([before, before])  # no tick at all in the window: no core counts, and nothing divides by 0
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(readings))
    assert threads.idle_cores(window_s=0) == 0

    def missing(pid):
        raise AttributeError("sched_getaffinity")

    readings = iter([before, after])  # without an affinity call, every core of /proc/stat is ours
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(readings))
    monkeypatch.setattr(threads.os, "sched_getaffinity", missing)
    assert threads.idle_cores(window_s=0) == 2


def test_idle_cores_reads_only_the_cores_this_process_may_use(monkeypatch):
    readings = iter([ticks({0: 0, 1: 0, 2: 0}, total=0), ticks({0: 1.0, 1: 1.0, 2: 1.0})])
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(readings))
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {1})
    assert threads.idle_cores(window_s=0) == 1


def test_idle_cores_on_a_real_machine_is_within_its_cores():
    idle = threads.idle_cores(window_s=0.05)
    assert idle is None or 0 <= idle <= threads.available_cores()


def test_one_thread_per_idle_core_at_least_one(monkeypatch, start_up):
    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    for idle, expected in [(3, 3), (0, 1), (9, 4)]:
        monkeypatch.setattr(threads, "idle_cores", lambda idle=idle: idle)
        assert threads.choose_threads() == expected
    monkeypatch.setattr(threads, "idle_cores", lambda: None)
    assert threads.choose_threads() == th.get_num_threads()


def test_chosen_counts_win_in_order(monkeypatch, start_up):
    monkeypatch.setattr(threads, "idle_cores", lambda: 1)
    monkeypatch.setenv(threads.THREADS_VARIABLE, "3")
    assert threads.choose_threads(2) == 2
    assert threads.choose_threads() == 3
    monkeypatch.setenv(threads.THREADS_VARIABLE, "two")
    with pytest.raises(ValueError, match="SB3_BCQ_THREADS='two': expected a whole number"):
        threads.choose_threads()
    with pytest.raises(ValueError, match="at least 1"):
        threads.choose_threads(0)
    monkeypatch.delenv(threads.THREADS_VARIABLE)
    monkeypatch.setattr(threads, "_START_UP_THREADS", th.get_num_threads() + 1)  # someone set torch's count
    assert threads.choose_threads() == th.get_num_threads()
    monkeypatch.setattr(threads, "_START_UP_THREADS", th.get_num_threads())
    monkeypatch.setattr(threads, "idle_cores", lambda: th.get_num_threads() + 1)  # the default would differ
    monkeypatch.setattr(threads, "available_cores", lambda: 64)
    assert threads.choose_threads() == th.get_num_threads() + 1
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # OpenMP's count, which torch's start-up count follows
    assert threads.choose_threads() == th.get_num_threads()


def test_learn_trains_on_the_chosen_count_and_restores_torchs(monkeypatch, pendulum_buffer, start_up):
    monkeypatch.setattr(threads, "idle_cores", lambda: 2)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    seen = []
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    step = model._train_step
    model._train_step = lambda data: seen.append(th.get_num_threads()) or step(data)  # type: ignore[method-assign]
    before = th.get_num_threads()
    model.learn(2)
    assert seen == [2, 2] and th.get_num_threads() == before
    model.num_threads = 1
    model.learn(1)
    assert seen[-1] == 1 and th.get_num_threads() == before


class LambdaCallback(BaseCallback):
    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn

    def _on_step(self) -> bool:
        self.fn()
        return True


@pytest.fixture
def two_threads_at_start_up(monkeypatch: pytest.MonkeyPatch, start_up: None):
    """torch at 2 threads as its start-up default, so that one thread is a choice predict() makes."""
    before = th.get_num_threads()
    th.set_num_threads(2)
    monkeypatch.setattr(threads, "_START_UP_THREADS", 2)
    yield
    th.set_num_threads(before)


def spied_predict(model) -> list[int]:
    """The torch thread count each of ``model``'s policy predictions ran on."""
    seen: list[int] = []
    predict = model.policy.predict
    model.policy.predict = lambda *a, **k: seen.append(th.get_num_threads()) or predict(*a, **k)
    return seen


def test_predict_runs_on_one_thread_unless_a_count_was_chosen(monkeypatch, pendulum_buffer, two_threads_at_start_up):
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    seen = spied_predict(model)
    obs = np.zeros((3, 3), dtype=np.float32)
    model.predict(obs)
    assert seen == [1] and th.get_num_threads() == 2  # torch's count restored after the call
    model.num_threads = 2
    model.predict(obs)
    model.num_threads = None
    monkeypatch.setenv(threads.THREADS_VARIABLE, "2")
    model.predict(obs)
    assert seen == [1, 2, 2] and th.get_num_threads() == 2


def test_predict_inside_learn_keeps_the_trainings_count(monkeypatch, pendulum_buffer, two_threads_at_start_up):
    """An evaluation during learn() must not resize the pool whose threads carry the subnormal flush."""
    monkeypatch.setattr(threads, "idle_cores", lambda: 2)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    seen = spied_predict(model)
    obs = np.zeros((1, 3), dtype=np.float32)
    model.learn(2, callback=EveryNTimesteps(1, LambdaCallback(lambda: model.predict(obs))))
    assert seen == [2, 2]
    model.predict(obs)
    assert seen[-1] == 1 and th.get_num_threads() == 2


STAT = """cpu  60935 1806 6687 106132 497 0 212 122 0 0
cpu0 15604 898 2365 68957 96 0 121 61 0 0
cpu1 45330 907 4322 37174 400 0 90 60 7 9

intr 401660 0 0
cpu12 1 2 3 4 5 6 7 8 9 10
"""


def test_proc_stat_is_read_per_core():
    # idle = idle + iowait (fields 4 and 5); all = user, nice, system, idle, iowait, irq, softirq, steal (guest
    # time is already counted in user); the machine's total line and other lines are not cores.
    assert threads.parse_cpu_times(STAT) == {
        0: (68957 + 96, 15604 + 898 + 2365 + 68957 + 96 + 0 + 121 + 61),
        1: (37174 + 400, 45330 + 907 + 4322 + 37174 + 400 + 0 + 90 + 60),
        12: (4 + 5, 1 + 2 + 3 + 4 + 5 + 6 + 7 + 8),
    }


def test_cores_without_an_affinity_call_are_the_machines(monkeypatch):
    def missing(pid):
        raise AttributeError("sched_getaffinity")

    monkeypatch.setattr(threads.os, "sched_getaffinity", missing)
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 6)
    assert threads.available_cores() == 6
    monkeypatch.setattr(threads.os, "cpu_count", lambda: None)
    assert threads.available_cores() == 1
