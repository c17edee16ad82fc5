"""The thread count of a training run (sb3_bcq.common.threads): chosen counts win, otherwise one per idle core."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EveryNTimesteps

from sb3_bcq import BC
from sb3_bcq.common import threads
from sb3_bcq.common.utils import denormals_flushed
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


def spied_train_steps(model) -> list[int]:
    """The torch thread count each of ``model``'s gradient steps ran on."""
    seen: list[int] = []
    step = model._train_step
    model._train_step = lambda data: seen.append(th.get_num_threads()) or step(data)
    return seen


def test_learn_trains_on_the_chosen_count_and_restores_torchs(monkeypatch, pendulum_buffer, start_up):
    monkeypatch.setattr(threads, "idle_cores", lambda: 2)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    seen = spied_train_steps(model)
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


@pytest.mark.parametrize(
    ("idle", "own", "expected"),
    [
        (0.0, 1.9, 2),  # alone on both cores
        (0.95, 1.0, 2),  # alone on one thread, the other core idle: it takes the second
        (0.0, 1.1, 1),  # another process on the other core: the thread that shares a core is given up
        (0.0, 1.33, 1),  # two threads beside another run's one thread
        (0.05, 0.3, 1),  # at least one
        (4.0, 4.0, 2),  # at most the cores it may run on
    ],
)
def test_balanced_threads_one_per_core_idle_or_its_own(idle, own, expected):
    assert threads.balanced_threads(idle, own, cores=2) == expected


class FakeClock:
    """time for the balance: each reading of the wall clock advances it 1 s, this process using ``own`` cores."""

    def __init__(self, own: float) -> None:
        self.wall, self.own = 0.0, own

    def monotonic(self) -> float:
        self.wall += 1.0
        return self.wall

    def process_time(self) -> float:
        return self.wall * self.own

    def sleep(self, seconds: float) -> None:
        pass


def test_learn_rechooses_a_count_nobody_chose_and_keeps_a_chosen_one(monkeypatch, pendulum_buffer, start_up):
    """Two runs that started together took both idle cores: with the machine busy and this process on one core's
    worth of time, the next stretch runs on one thread; a chosen count is never re-chosen."""
    monkeypatch.setattr(threads, "idle_cores", lambda: 2)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    monkeypatch.setattr(threads, "REBALANCE_S", 0.5)
    monkeypatch.setattr(threads, "time", FakeClock(own=1.0))
    busy = iter(ticks({0: 0.0, 1: 0.0}, total=1000 * k) for k in range(1, 100))  # no idle tick, ever
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(busy))
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    seen = spied_train_steps(model)
    before = th.get_num_threads()
    model.learn(3)
    assert seen == [1, 1, 1] and th.get_num_threads() == before
    model.num_threads = 2
    model.learn(3)
    assert seen[3:] == [2, 2, 2] and th.get_num_threads() == before
    assert threads.rebalance_threads() == before  # outside learn() it changes nothing


def test_a_rebalanced_pool_flushes_on_every_thread_and_restores_every_thread(monkeypatch):
    """The flush is per thread: threads a larger count adds flush too, and a restore reaches threads that a smaller
    count left idle in the pool."""
    from sb3_bcq.common.utils import _PARALLEL_ELEMENTS, _SUBNORMAL, _openmp_runtime, flush_denormal

    if _openmp_runtime() is None:
        pytest.skip("torch's parallel backend here is not OpenMP: only the calling thread can be set")
    before = th.get_num_threads()
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    idle = iter([ticks({0: 1.0, 1: 1.0}, total=1000), ticks({0: 1.0, 1: 1.0}, total=2000)])  # both cores idle
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(idle))
    try:
        th.set_num_threads(1)
        with flush_denormal():
            balance = threads._Balance(1)
            balance.wall -= threads.REBALANCE_S  # its stretch is over
            assert balance.step() == 2 and th.get_num_threads() == 2
            assert denormals_flushed(every_thread=True)
            th.set_num_threads(1)  # the pool keeps its second thread, flushing
        th.set_num_threads(2)
        assert not (th.full((_PARALLEL_ELEMENTS,), _SUBNORMAL) * 1.0 == 0.0).any()  # no thread flushes any more
    finally:
        th.set_num_threads(before)


def test_the_behavioural_agents_rechoose_their_count_as_they_train(monkeypatch, tmp_path):
    """SB3's own learn() of the dataset commands' DDPG and DQN calls the re-choice at every env step."""
    from sb3_bcq.datasets import make_fixed
    from sb3_bcq.datasets.discrete import train_behavioral_dqn

    calls = []
    monkeypatch.setattr(threads, "rebalance_threads", lambda: calls.append(1) or th.get_num_threads())
    make_fixed("Pendulum-v1", 120, tmp_path / "fixed", learning_starts=100, net_arch=[16], seed=0, progress_bar=False)
    assert len(calls) >= 120
    calls.clear()
    train_behavioral_dqn("CartPole-v1", 60, dqn_kwargs={"learning_starts": 20, "policy_kwargs": {"net_arch": [16]}},
                         progress_bar=False)  # fmt: skip
    assert len(calls) >= 60


def test_a_compiled_step_keeps_the_count_it_was_compiled_for(monkeypatch, pendulum_buffer, start_up):
    """torch.compile guards the compiled step on the thread count: BCQ(compile_step=True) is never re-chosen."""
    from sb3_bcq import BCQ

    monkeypatch.setattr(threads, "idle_cores", lambda: 2)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    with threads.training_threads(rebalance=False):
        assert threads._BALANCE.get() is None
    with threads.training_threads():
        assert threads._BALANCE.get() is not None
    model = BCQ("MlpPolicy", None, replay_buffer=pendulum_buffer, policy_kwargs=SMALL_NET)
    assert model._threads_may_change
    model.compile_step = True
    assert not model._threads_may_change
