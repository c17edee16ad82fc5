"""The experiments: Appendix C's protocol (value estimates, true values), grids (local and Ray), figures, scales."""

from __future__ import annotations

import fnmatch
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq import BC, BCQ, VAEBC, DiscretizedDQN, OfflineDDPG
from sb3_bcq.common.envs import unscale_action
from sb3_bcq.common.evaluation import ReferenceScores
from sb3_bcq.datasets import OfflineLearner, make_random, run_concurrent
from sb3_bcq.datasets.behavioral import PaperDDPGPolicy
from sb3_bcq.datasets.io import file_sha256, load_dataset
from sb3_bcq.datasets.simstate import restore
from sb3_bcq.evaluation import q_estimates, true_values
from sb3_bcq.experiments import figure_data, figures, grid, planning, protocol, records, tables
from sb3_bcq.experiments.__main__ import main as cli
from sb3_bcq.experiments.scales import SCALES, estimate_seconds, get_scale

SMALL_NET = {"net_arch": [32, 32]}
TINY_GRID = {
    "name": "tiny-test",
    "scale": "tiny",
    "envs": ["Pendulum-v1"],
    "settings": ["random"],
    "algorithms": ["bcq", "offline_ddpg"],
    "seeds": [0],
}


# --------------------------------------------------------------------------------------------------------------------
# True values


class LineWalk(gym.Env):
    """x' = x + a, reward x'; terminates once x' >= 3. Deterministic, its whole state is ``x``."""

    observation_space = spaces.Box(-10.0, 10.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.x = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0.0
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action):
        self.x += float(action[0])
        return np.array([self.x], dtype=np.float32), self.x, self.x >= 3.0, False, {}


class ConstantPolicy:
    """What the estimator needs of a model: a batched deterministic ``predict`` (no value function)."""

    def __init__(self, action: float, gamma: float) -> None:
        self.action, self.gamma = action, gamma

    def predict(self, obs, deterministic=True):
        return np.full((len(obs), 1), self.action, dtype=np.float32), None


def test_true_value_matches_hand_computed_discounted_returns() -> None:
    # Three stored pairs (x, a, elapsed steps) of a 5-step LineWalk; then the policy always adds 0.25; γ = 0.9.
    pairs = [(1.0, 0.5, 2), (2.0, 0.5, 0), (0.0, -1.0, 4)]
    expected = {
        0: (1.5 + 0.9 * 1.75 + 0.81 * 2.0, 3),  # 3 steps left: 1.5, 1.75, 2.0, then the time limit
        1: (2.5 + 0.9 * 2.75 + 0.81 * 3.0, 3),  # terminates on reaching 3.0
        2: (-1.0, 1),  # one step left
    }
    env = LineWalk()
    buffer = ReplayBuffer(3, env.observation_space, env.action_space, device="cpu")
    for x, a, _ in pairs:
        buffer.add(np.array([[x]]), np.array([[x + a]]), np.array([[a]]), np.array([x + a]), np.array([False]), [{}])

    def put_back(wrapped: gym.Env, index: int) -> None:
        wrapped.unwrapped.x = pairs[index][0]
        wrapped._elapsed_steps = pairs[index][2]

    estimator = true_values.TrueValueEstimator(lambda: TimeLimit(LineWalk(), 5), None, n_pairs=12, restore=put_back)
    assert estimator.kind == true_values.RESTORED
    result = estimator.estimate(ConstantPolicy(0.25, gamma=0.9), buffer)
    assert set(result.indices.tolist()) == {0, 1, 2}  # 12 draws from 3 pairs
    np.testing.assert_allclose(result.returns, [expected[int(i)][0] for i in result.indices], atol=1e-6)
    np.testing.assert_array_equal(result.lengths, [expected[int(i)][1] for i in result.indices])
    assert result.replay_error < 1e-6  # the first step reproduces the stored reward
    assert result.q is None and result.mean == pytest.approx(np.mean(result.returns))


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v5"])
def test_true_value_equals_a_sequential_replay_of_the_stored_states(tmp_path: pathlib.Path, env_id: str) -> None:
    """The lockstep estimator against one env replayed pair by pair; the time left comes from the stored states."""
    dataset = load_dataset(make_random(env_id, 300, tmp_path / "data", seed=3, progress_bar=False).path)
    states, buffer = dataset.sim_states, dataset.buffer
    assert states is not None
    low = gym.make(env_id).action_space.low
    policy = ConstantPolicy(float(low[0]) * 0.3, gamma=0.95)
    estimator = true_values.TrueValueEstimator(lambda: gym.make(env_id), states, n_pairs=6, seed=1)
    result = estimator.estimate(policy, buffer)

    replay = gym.make(env_id)
    replay.reset(seed=0)
    for index, ret, length in zip(result.indices, result.returns, result.lengths, strict=True):
        restore(replay, states.qpos[index], states.qvel[index], int(states.elapsed_steps[index]))
        action = unscale_action(replay.action_space, buffer.actions[index, 0])
        total, discount, steps = 0.0, 1.0, 0
        while True:
            _, reward, terminated, truncated, _ = replay.step(action)
            total, discount, steps = total + discount * reward, discount * 0.95, steps + 1
            if terminated or truncated:
                break
            action = policy.predict(np.zeros((1, 1)))[0][0]
        assert ret == pytest.approx(total, rel=1e-9, abs=1e-9)
        assert length == steps
        if env_id == "Pendulum-v1":  # never terminates: the rollout is exactly the time left
            assert length == 200 - states.elapsed_steps[index]
    assert result.replay_error < 1e-4


def test_true_value_falls_back_to_start_states_when_not_restorable(pendulum_buffer: ReplayBuffer) -> None:
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, seed=0, policy_kwargs=SMALL_NET)
    estimator = true_values.TrueValueEstimator(lambda: gym.make("Pendulum-v1"), None, n_pairs=3)
    result = estimator.estimate(model, None, deterministic=True)
    assert result.kind == true_values.START_STATE == estimator.kind
    np.testing.assert_array_equal(result.lengths, [200, 200, 200])  # full episodes from reset
    assert result.q is not None and result.q.shape == (3,)
    # Each return against a rollout by hand from the same reset seed (the estimator's first estimate: seed + i).
    for i, expected in enumerate(result.returns):
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=10_000 + i)
        total, discount, done = 0.0, 1.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(model.predict(obs[None], deterministic=True)[0][0])
            total, discount, done = total + discount * reward, discount * 0.99, terminated or truncated
        assert expected == pytest.approx(total, rel=1e-6)
    assert np.isnan(result.replay_error)


def test_q_estimate_for_every_algorithm(pendulum_buffer: ReplayBuffer) -> None:
    obs, actions = pendulum_buffer.observations[:7, 0], pendulum_buffer.actions[:7, 0]
    kwargs = {"replay_buffer": pendulum_buffer, "seed": 0, "device": "cpu"}
    bcq = BCQ("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL_NET, **kwargs)
    ddpg = OfflineDDPG(PaperDDPGPolicy, "Pendulum-v1", policy_kwargs=SMALL_NET, **kwargs)
    dqn = DiscretizedDQN("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL_NET, **kwargs)
    import torch as th

    tensors = th.as_tensor(obs), th.as_tensor(actions)
    with th.no_grad():
        own = {
            "bcq": bcq.policy.q_value(*tensors),
            "ddpg": ddpg.critic.q1_forward(*tensors),
            "dqn": dqn.policy.q_value(*tensors),
        }
    for name, model in (("bcq", bcq), ("ddpg", ddpg), ("dqn", dqn)):
        values = q_estimates.q_estimate(model, obs, actions)
        assert values.shape == (7,)
        np.testing.assert_allclose(values, own[name].numpy().ravel(), rtol=1e-6)
    for cls in (BC, VAEBC):
        assert (
            q_estimates.q_estimate(cls("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL_NET, **kwargs), obs, actions)
            is None
        )
    mean, std = q_estimates.value_estimate(bcq, pendulum_buffer, np.random.default_rng(0), batch_size=100)
    drawn = np.random.default_rng(0).integers(0, 450, size=100)  # the estimate's pairs: 100 uniform buffer indices
    by_hand = q_estimates.q_estimate(bcq, pendulum_buffer.observations[drawn, 0], pendulum_buffer.actions[drawn, 0])
    assert (mean, std) == pytest.approx((by_hand.mean(), by_hand.std()), rel=1e-6)


# --------------------------------------------------------------------------------------------------------------------
# The behavioural and concurrent protocol callbacks


@pytest.mark.parametrize(
    ("cls", "deterministic", "expected"),
    [(BCQ, None, False), (BCQ, True, True), (VAEBC, None, False), (OfflineDDPG, None, True)],
)
def test_protocol_acts_as_the_paper_unless_told(pendulum_buffer, tmp_path, cls, deterministic, expected) -> None:
    """Eq. 9 with fresh latents for BCQ and VAE-BC (the paper's and the author's acting), deterministic otherwise."""
    model = cls("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, seed=0, policy_kwargs=SMALL_NET)
    flags = []
    predict = model.predict
    model.predict = lambda obs, *args, **kwargs: flags.append(kwargs.get("deterministic")) or predict(obs, **kwargs)
    callback = protocol.ProtocolCallback(
        tmp_path, env_id="Pendulum-v1", eval_freq=4, n_eval_episodes=1, value_freq=0, true_value_freq=4,
        n_true_value_pairs=2, true_value_max_steps=3, deterministic=deterministic,
    )  # fmt: skip
    model.learn(4, callback=callback)
    assert flags and set(flags) == {expected}  # evaluation and true-value rollouts alike
    with np.load(tmp_path / records.EVALUATIONS_NAME) as data:
        assert bool(data["deterministic"]) is expected and list(data["timesteps"]) == [4]


def test_concurrent_protocol_records_learners_and_behavioral_agent(tmp_path: pathlib.Path) -> None:
    callback = protocol.ConcurrentProtocolCallback(
        tmp_path / "protocol", "Pendulum-v1", 300, seed=0, value_freq=50, value_batch_size=16, true_value_freq=150,
        n_true_value_pairs=4,
    )  # fmt: skip
    run_concurrent(
        "Pendulum-v1",
        300,
        tmp_path / "run",
        learners={"bcq": OfflineLearner(BCQ, "Pendulum-v1", seed=0, kwargs={"policy_kwargs": SMALL_NET})},
        eval_freq=150,
        n_eval_episodes=1,
        learning_starts=100,
        net_arch=[32, 32],
        checkpoint_freq=0,
        progress_bar=False,
        callback=callback,
    )
    learner = np.load(tmp_path / "protocol" / "bcq" / "values.npz")
    np.testing.assert_array_equal(learner["timesteps"], [50, 100, 150, 200, 250, 300])
    np.testing.assert_array_equal(learner["true_timesteps"], [150, 300])
    assert str(learner["true_kind"]) == true_values.RESTORED and np.all(learner["true_replay_error"] < 1e-4)
    assert learner["true_returns"].shape == (2, 4) and np.all(learner["true_lengths"] >= 1)
    behavioral = np.load(tmp_path / "protocol" / "behavioral" / "values.npz")
    assert behavioral["timesteps"].size == 6 and behavioral["true_timesteps"].size == 0
    assert not np.allclose(behavioral["q_mean"], learner["q_mean"])  # two critics, not one read twice


def test_value_logs_resume_at_a_checkpoint(tmp_path: pathlib.Path) -> None:
    log = records.ValueLog(tmp_path / "values.npz")
    for step in (100, 200, 300):
        log.add_estimate(step, float(step), 1.0)
    estimate = true_values.TrueValue(true_values.RESTORED, np.ones(2), np.ones(2, dtype=np.int64), np.zeros(2))
    log.add_true_value(300, estimate, 0.99, None)
    resumed = records.ValueLog(tmp_path / "values.npz")
    resumed.resume(200)  # the run continues from a checkpoint at step 200: later records are redone
    assert resumed.timesteps == [100, 200] and resumed.true_timesteps == []
    evaluations = records.EvaluationLog(tmp_path / "evaluations.npz")
    evaluations.add(100, [1.0, 2.0], [5, 5])
    evaluations.add(200, [3.0, 4.0], [5, 5])
    again = records.EvaluationLog(tmp_path / "evaluations.npz")
    again.resume(150)
    assert again.timesteps == [100] and np.load(tmp_path / "evaluations.npz")["results"].shape == (1, 2)


# --------------------------------------------------------------------------------------------------------------------
# Scales and grid specs


GRIDS = pathlib.Path(grid.__file__).parent / "grids"


@pytest.fixture
def author_code_variable(monkeypatch: pytest.MonkeyPatch, fake_author_code: pathlib.Path) -> pathlib.Path:
    """The shipped grids' author_code (${SB3_BCQ_AUTHOR_CODE}) pointed at a stand-in of the author's code."""
    monkeypatch.setenv(planning.AUTHOR_CODE_VARIABLE, str(fake_author_code))
    return fake_author_code


def test_scales_and_the_small_budget(author_code_variable: pathlib.Path) -> None:
    paper, small = SCALES["paper"], SCALES["small"]
    assert (paper.behavioral_steps, paper.iterations, paper.n_seeds) == (1_000_000, 300_000, 5)
    assert (paper.eval_freq, paper.n_eval_episodes, paper.value_freq, paper.n_true_value_pairs) == (5000, 10, 2500, 100)
    assert get_scale("small", {"iterations": 10}).iterations == 10
    with pytest.raises(ValueError, match="did you mean 'iterations'"):
        get_scale("small", {"iteration": 10})
    # Three seeds (0, 1, 2), each imitating its own expert: the best 3 of 4 (the paper: 5 of 15 for 5 seeds).
    assert (small.n_seeds, small.n_experts, small.keep_experts) == (3, 4, 3)
    spec = grid.GridSpec.from_yaml(GRIDS / "hopper_small.yml")
    assert spec.seeds == [0, 1, 2]
    tasks = grid.plan(spec)
    ranks = {task.path: task.params["rank"] for task in tasks if task.kind in ("imitation_data", "noisy_data")}
    assert sorted(ranks.values()) == [0, 0, 1, 1, 2, 2]
    # The docstring's arithmetic: all four Hopper-v5 settings x five algorithms x 3 seeds ~6.3 hours on 2 cores,
    # 8.8 with the author's code beside BCQ.
    hours = sum(task.estimate_s for task in tasks) / 2 / 3600
    ours = sum(task.estimate_s for task in tasks if task.kind != "author_train") / 2 / 3600
    assert 6.0 < ours < 6.5 and 8.5 < hours < 9.0, (ours, hours)
    assert planning.estimate_wall_seconds(tasks, 2) / 3600 == pytest.approx(hours, rel=0.01)
    assert estimate_seconds("train", small, "bcq") > estimate_seconds("train", small, "bc")
    # The small scale's experts (200k steps) keep their best checkpoint (40 evaluations of 10 episodes); the paper's
    # the final.
    assert (small.expert_keep_best, small.expert_eval_freq) == (True, 5000) and not paper.expert_keep_best
    assert small.expert_steps == 200_000 and small.behavioral_steps == 100_000
    assert estimate_seconds("expert", small) == pytest.approx(200_000 / 140 + 40 * 10 * 500 / 1000)
    with pytest.raises(ValueError, match="expert_eval_freq"):
        get_scale("small", {"expert_eval_freq": 0})
    # Its experts are TD3s, a stated deviation (DDPG's stayed below 1000 at 100k steps); the paper's are DDPGs.
    assert (small.expert_algo, paper.expert_algo, get_scale("medium").expert_algo) == ("td3", "ddpg", "td3")
    with pytest.raises(ValueError, match="expert_algo must be one of ddpg, td3, got 'sac'"):
        get_scale("small", {"expert_algo": "sac"})


def test_expert_selection_reaches_the_experts_and_only_them(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sb3_bcq.experiments import task as task_module

    settings = {**TINY_GRID, "settings": ["fixed", "concurrent", "imitation", "noisy"], "algorithms": ["bc"]}
    overrides = {"expert_keep_best": True, "expert_eval_freq": 100, "expert_algo": "td3"}
    keep_best = {**settings, "overrides": overrides}
    tasks = {task.path: task for task in grid.plan(grid.GridSpec.from_dict(keep_best))}
    final = {task.path: task for task in grid.plan(grid.GridSpec.from_dict(settings))}
    experts = [path for path, task in tasks.items() if task.kind in ("expert", "experts")]
    assert len(experts) == 3
    for path, task in tasks.items():
        # "algo" is what a task trains: the expert's agent here, the learner in a training run.
        keys = ("keep_best", "eval_freq", "algo") if path in experts else ("keep_best", "eval_freq")
        chosen = {key: task.params.get(key) for key in keys if key in task.params}
        assert chosen == ({"keep_best": True, "eval_freq": 100, "algo": "td3"} if path in experts else {}), path
        # The paper's final DDPGs plan the tasks they planned before the options; the other tasks are untouched.
        assert not set(keys) & set(final[path].params)
        assert (task.config_hash != final[path].config_hash) == (path in experts), path
    # The task processes hand the selection to train_behavioral and train_experts.
    calls: dict[str, dict] = {}
    monkeypatch.setattr(task_module, "exit_with_parent", lambda: None)
    monkeypatch.setattr(task_module, "train_behavioral", lambda *args, **kwargs: calls.setdefault("expert", kwargs))
    monkeypatch.setattr(task_module, "train_experts", lambda *args, **kwargs: calls.setdefault("experts", kwargs))
    for path in experts[-2:]:
        folder = tmp_path / path
        folder.mkdir(parents=True)
        grid.write_json(folder / "task.json", tasks[path].to_json())
        task_module.run_task(folder)
    for kind in ("expert", "experts"):
        assert (calls[kind]["keep_best"], calls[kind]["eval_freq"], calls[kind]["algo"]) == (True, 100, "td3"), kind


def test_plan_stages_datasets_before_runs(author_code_variable: pathlib.Path) -> None:
    spec = grid.GridSpec.from_yaml(GRIDS / "hopper_small.yml")
    tasks = {task.path: task for task in grid.plan(spec)}
    kinds_count: dict[str, int] = {}
    for task in tasks.values():
        kinds_count[task.kind] = kinds_count.get(task.kind, 0) + 1
    # 3 seeds; 4 experts ranked once for imitation and noisy; 5 algorithms, and the author's code on the three
    # fixed batches (not in the concurrent setting).
    assert kinds_count == {
        "fixed_data": 3, "expert": 4, "experts": 1, "imitation_data": 3, "noisy_data": 3, "concurrent": 15,
        "train": 45, "author_train": 9,
    }  # fmt: skip
    run = tasks["runs/Hopper-v5/fixed/bcq/seed_1"]
    assert run.deps == ["data/Hopper-v5/fixed/seed_1"] and run.params["zoo"]["n_timesteps"] == 25_000
    assert tasks["data/Hopper-v5/noisy/seed_1"].params["rank"] == 1
    assert tasks["data/Hopper-v5/noisy/seed_2"].params["rank"] == 2
    assert tasks["data/Hopper-v5/experts/selected"].deps == [
        f"data/Hopper-v5/experts/seed_{k}" for k in (1000, 1001, 1002, 1003)
    ]
    assert tasks["runs/Hopper-v5/concurrent/bcq/seed_0"].deps == []  # its behavioural DDPG runs inside it
    author = tasks["runs/Hopper-v5/noisy/author_bcq/seed_2"]
    assert author.deps == tasks["runs/Hopper-v5/noisy/bcq/seed_2"].deps and author.params["iterations"] == 25_000
    assert author.params["code"] == str(author_code_variable.resolve())
    assert not any(path.startswith("runs/Hopper-v5/concurrent/author_bcq") for path in tasks)
    assert sorted(tasks.values(), key=lambda task: task.priority)[0].kind in planning.DATA_KINDS


def test_a_grids_own_dataset_can_name_each_seeds_folder(tmp_path: pathlib.Path) -> None:
    """``{seed}`` in a ``datasets`` folder: each seed's run trains on its own (e.g. its concurrent buffer's tail)."""
    spec = grid.GridSpec.from_dict(
        {
            "scale": "tiny",
            "envs": ["Pendulum-v1"],
            "settings": ["last_part"],
            "algorithms": ["bcq", "bc"],
            "seeds": 2,
            "datasets": {"last_part": str(tmp_path / "seed_{seed}" / "dataset")},
        }
    )
    tasks = {task.path: task for task in grid.plan(spec)}
    assert sorted(tasks) == [f"runs/Pendulum-v1/last_part/{algo}/seed_{s}" for algo in ("bc", "bcq") for s in (0, 1)]
    for task in tasks.values():
        assert task.params["dataset"] == str(tmp_path / f"seed_{task.params['seed']}" / "dataset") and not task.deps


def test_the_medium_scale_runs_robust_imitation_in_three_hours_on_two_cores() -> None:
    """noisy_medium.yml: 5 algorithms x 3 seeds with its experts and noisy batches, <= 3 h on 2 workers (RATES)."""
    medium, small = SCALES["medium"], SCALES["small"]
    assert get_scale("medium") is medium and medium.n_seeds == 3 and medium.iterations > small.iterations
    spec = grid.GridSpec.from_yaml(GRIDS / "noisy_medium.yml")
    assert spec.scale is medium and spec.settings == ["noisy"] and spec.seeds == [0, 1, 2]
    assert sorted(spec.algorithms) == sorted(planning.PAPER_ALGORITHMS)
    tasks = grid.plan(spec)
    kinds = sorted(task.kind for task in tasks)
    assert kinds == sorted(["expert"] * 4 + ["experts"] + ["noisy_data"] * 3 + ["train"] * 15)
    # Every task's estimate is the scale's arithmetic; the wall clock is the scheduler played out on 2 workers.
    for task in tasks:
        algo = task.params.get("algo")
        assert task.estimate_s == estimate_seconds(task.kind, medium, algo), task.path
    wall = planning.estimate_wall_seconds(tasks, 2)
    assert wall <= 3 * 3600, f"noisy_medium.yml: {wall / 3600:.2f} h on 2 workers, over its 3-hour budget"
    assert sum(task.estimate_s for task in tasks) / 2 <= wall <= 3 * 3600
    assert planning.critical_path_seconds(tasks) < wall / 2  # no task dominates: both workers stay busy
    # Its data tasks are small's: a small grid's finished data/ is reused in a medium folder.
    small_noisy = {**TINY_GRID, "scale": "small", "envs": ["Hopper-v5"], "settings": ["noisy"], "seeds": [0, 1, 2]}
    small_tasks = {task.path: task for task in grid.plan(grid.GridSpec.from_dict(small_noisy))}
    for task in tasks:
        if task.kind in planning.DATA_KINDS:
            assert task.config_hash == small_tasks[task.path].config_hash, task.path


def test_the_wall_clock_estimate_plays_the_scheduler_out() -> None:
    def task(path: str, seconds: float, deps: tuple[str, ...] = (), kind: str = "train") -> grid.Task:
        return grid.Task(path, kind, {}, list(deps), estimate_s=seconds)

    # Data first, then the longest first: d (10) and a (30) start; b (20) waits on d, c (5) after it.
    tasks = [task("d", 10, kind="random_data"), task("a", 30), task("b", 20, ("d",)), task("c", 5)]
    assert planning.estimate_wall_seconds(tasks, 2) == 35.0  # d 0-10, a 0-30, b 10-30, c 30-35
    assert planning.estimate_wall_seconds(tasks, 1) == 65.0
    assert planning.estimate_wall_seconds(tasks, 4) == 30.0 == planning.critical_path_seconds(tasks)
    assert planning.estimate_wall_seconds(tasks[2:3], 2) == 20.0  # a dependency outside the tasks is finished
    with pytest.raises(grid.GridError, match="workers"):
        planning.estimate_wall_seconds(tasks, 0)


@pytest.mark.parametrize("path", sorted(GRIDS.glob("*.yml")), ids=lambda path: path.name)
def test_every_shipped_grid_plans(path: pathlib.Path, author_code_variable: pathlib.Path) -> None:
    """Each grid file loads and plans (nothing runs); the author's code is planned where listed, never concurrent."""
    spec = grid.GridSpec.from_yaml(path)
    tasks = grid.plan(spec)
    assert tasks and all(dep in {task.path for task in tasks} for task in tasks for dep in task.deps)
    runs = {(task.path.split("/")[2], task.path.split("/")[3]) for task in tasks if task.path.startswith("runs/")}
    expected = {
        (setting, algo)
        for setting in spec.settings
        for algo in spec.algorithms
        if not (algo == planning.AUTHOR_ALGO and setting == "concurrent")
    }
    assert runs == expected
    if planning.AUTHOR_ALGO in spec.algorithms:
        assert spec.author_code == str(author_code_variable)
        assert all(task.kind == "author_train" for task in tasks if "/author_bcq/" in task.path)


def test_a_missing_copy_of_the_authors_code_says_how_to_get_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: pathlib.Path, fake_author_code: pathlib.Path, capsys
) -> None:
    monkeypatch.delenv(planning.AUTHOR_CODE_VARIABLE, raising=False)
    clone = "git clone https://github.com/sfujim/BCQ && git -C BCQ checkout 115f77d"
    for name in ("hopper_small.yml", "random_small.yml", "noisy_medium_author.yml"):
        with pytest.raises(grid.GridError, match=r"\$SB3_BCQ_AUTHOR_CODE, which is not set") as error:
            grid.GridSpec.from_yaml(GRIDS / name)
        assert clone in str(error.value) and "--author-code DIR" in str(error.value)
    with pytest.raises(grid.GridError, match=r"holds no BCQ\.py or utils\.py") as error:
        grid.GridSpec.from_yaml(GRIDS / "hopper_small.yml", author_code=str(tmp_path / "nowhere"))
    assert clone in str(error.value)
    with pytest.raises(grid.GridError, match="needs author_code") as error:
        grid.GridSpec.from_dict({**TINY_GRID, "algorithms": ["author_bcq"]})
    assert clone in str(error.value)
    # The command line: --author-code replaces the file's author_code; without a copy, the error and status 2.
    out = str(tmp_path / "grid")
    with pytest.raises(SystemExit) as exit_:
        cli(["grid", str(GRIDS / "random_small.yml"), "--out", out, "--dry-run"])
    assert exit_.value.code == 2 and clone in capsys.readouterr().err
    assert cli(["grid", str(GRIDS / "random_small.yml"), "--out", out, "--dry-run", "--author-code",
                str(fake_author_code), "--workers", "2"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "author_train 6" in printed and "h on 2 workers" in printed and not (tmp_path / "grid").exists()
    # ~ and environment variables in a grid's author_code are expanded.
    monkeypatch.setenv("HOME", str(fake_author_code.parent))
    spec = grid.GridSpec.from_dict({**TINY_GRID, "algorithms": ["author_bcq"], "author_code": "~/author"})
    assert spec.author_code == str(fake_author_code)


def test_grid_spec_errors_name_the_problem() -> None:
    with pytest.raises(grid.GridError, match="did you mean 'algorithms'"):
        grid.GridSpec.from_dict({**TINY_GRID, "algorithm": ["bcq"]})
    with pytest.raises(grid.GridError, match="not an offline algorithm"):
        grid.GridSpec.from_dict({**TINY_GRID, "algorithms": ["ddpg"]})
    with pytest.raises(grid.GridError, match="settings must be among"):
        grid.GridSpec.from_dict({**TINY_GRID, "settings": ["batch1"]})


# --------------------------------------------------------------------------------------------------------------------
# The scheduler, with stand-in task processes


FAKE_TASK = """
import json, pathlib, sys
folder = pathlib.Path(sys.argv[1])
mode = json.loads((folder / "task.json").read_text())["params"]["mode"]
attempts = len(json.loads((folder / "attempts.json").read_text())["attempts"])
(folder / "scratch.txt").write_text("partial output")
if mode == "fail" or (mode == "flaky" and attempts < 2):
    sys.exit(3)
(folder / "dataset").mkdir(exist_ok=True)
(folder / "dataset" / "provenance.json").write_text("{}")
(folder / "dataset" / "replay_buffer.npz").write_text("stand-in")
"""


@pytest.fixture
def fake_tasks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(grid, "task_command", lambda folder: [sys.executable, "-c", FAKE_TASK, str(folder)])


def _fake(path: str, mode: str, deps: tuple[str, ...] = ()) -> grid.Task:
    return grid.Task(path, "random_data", {"mode": mode, "env_id": "Pendulum-v1", "seed": 0}, list(deps))


def _local(workers: int = 2):
    return lambda: grid.LocalBackend(workers)


def test_scheduler_retries_crashes_and_resumes(tmp_path: pathlib.Path, fake_tasks: None) -> None:
    tasks = [
        _fake("a", "ok"),
        _fake("b", "flaky"),
        _fake("c", "fail"),
        _fake("d", "ok", ("c",)),
        _fake("e", "ok", ("a",)),
    ]
    report = grid.run_tasks(tasks, tmp_path, _local(), max_retries=1, log=lambda _: None)
    assert sorted(report.completed) == ["a", "b", "e"]
    assert list(report.failed) == ["c"] and report.blocked == ["d"]
    assert json.loads((tmp_path / "b" / "done.json").read_text())["attempt"] == 2  # retried once, then finished
    assert not (tmp_path / "c" / "done.json").exists() and (tmp_path / "c" / "scratch.txt").exists()
    statuses = grid.grid_status(tmp_path)
    assert {item.task.path: item.state for item in statuses} == {
        "a": "done",
        "b": "done",
        "c": "incomplete",
        "d": "pending",
        "e": "done",
    }
    assert all((item.record is not None) == (item.state == "done") for item in statuses)
    summary = grid.format_status(statuses, verbose=True)
    assert "incomplete c (attempts: 2)" in summary and "finished: " in summary
    assert f"done       a (attempts: 1, {statuses[0].record['wall_time_s']:.0f} s)" in summary

    # Started again: finished tasks are skipped, the incomplete one is cleared and run again.
    (tmp_path / "c" / "junk.bin").write_bytes(b"left by a crash")
    done_before = (tmp_path / "a" / "done.json").stat().st_mtime_ns
    tasks[2] = _fake("c", "ok")
    report = grid.run_tasks(tasks, tmp_path, _local(), max_retries=0, log=lambda _: None)
    assert sorted(report.skipped) == ["a", "b", "e"] and sorted(report.completed) == ["c", "d"]
    assert (tmp_path / "a" / "done.json").stat().st_mtime_ns == done_before
    assert not (tmp_path / "c" / "junk.bin").exists()
    assert len(json.loads((tmp_path / "c" / "attempts.json").read_text())["attempts"]) == 3

    tasks[0] = _fake("a", "other settings")
    with pytest.raises(grid.GridError, match="other settings"):
        grid.run_tasks(tasks, tmp_path, _local(), log=lambda _: None)


def test_retry_keeps_checkpoints_of_the_same_settings_only(tmp_path: pathlib.Path) -> None:
    task = grid.Task("f", "fixed_data", {"seed": 0, "steps": 10})
    folder = tmp_path / "f"
    for name in ("dataset.partial", "behavioral", "dataset"):
        (folder / name).mkdir(parents=True)
    grid.write_json(folder / "task.json", task.to_json())
    grid.clear_folder(task, folder)
    assert sorted(item.name for item in folder.iterdir()) == ["behavioral", "dataset.partial"]
    grid.clear_folder(grid.Task("f", "fixed_data", {"seed": 0, "steps": 20}), folder)
    assert list(folder.iterdir()) == []


@pytest.mark.skipif(not pathlib.Path("/proc/self/status").exists(), reason="reads process states from Linux's /proc")
def test_a_task_process_exits_when_its_parent_is_killed(tmp_path: pathlib.Path) -> None:
    child = (
        "from sb3_bcq.experiments.lifetime import exit_with_parent as _exit_with_parent; "
        "import time; _exit_with_parent(); print('watching', flush=True); time.sleep(60)"
    )
    parent = (
        "import subprocess, sys, time; "
        f"p = subprocess.Popen([sys.executable, '-c', {child!r}]); print(p.pid, flush=True); time.sleep(60)"
    )
    process = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    pid = int(process.stdout.readline())
    # The parent is killed once the child watches it, however long a loaded machine takes to start the child.
    assert process.stdout.readline().strip() == "watching"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        status = pathlib.Path(f"/proc/{pid}/status")
        if not status.exists() or "State:\tZ" in status.read_text():
            break
        time.sleep(0.2)
    else:
        os.kill(pid, signal.SIGKILL)
        pytest.fail("the task process outlived its killed parent")


# --------------------------------------------------------------------------------------------------------------------
# A real two-run grid: local, Ray, figures, resuming


@pytest.fixture(scope="module")
def finished_grid(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("grid")
    report = grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), root, workers=2, log=lambda _: None)
    assert report.ok, report.summary()
    return root


def test_two_run_grid_on_the_local_backend(finished_grid: pathlib.Path) -> None:
    run = finished_grid / "runs/Pendulum-v1/random/bcq/seed_0"
    done = json.loads((run / "done.json").read_text())
    assert {"command", "wall_time_s", "commit", "config_hash", "zoo_command"} <= set(done)
    assert done["zoo_command"][1:3] == ["-m", "sb3_bcq.train"] and done["wall_time_s"] > 0
    data = finished_grid / "data/Pendulum-v1/random/seed_0/dataset"
    recorded = json.loads((data / "provenance.json").read_text())["files"]
    assert done["inputs"] == {"data/Pendulum-v1/random/seed_0": {k: v["sha256"] for k, v in recorded.items()}}
    assert done["inputs"]["data/Pendulum-v1/random/seed_0"]["replay_buffer.npz"] == file_sha256(
        data / "replay_buffer.npz"
    )
    evaluations = np.load(run / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [100, 200])
    assert evaluations["results"].shape == (2, 2)  # tiny: 2 episodes per evaluation
    values = np.load(run / "values.npz")
    np.testing.assert_array_equal(values["timesteps"], [50, 100, 150, 200])
    np.testing.assert_array_equal(values["true_timesteps"], [100, 200])
    assert str(values["true_kind"]) == true_values.RESTORED and np.all(values["true_replay_error"] < 1e-4)
    assert list((run / "zoo" / "bcq").glob("Pendulum-v1_1/Pendulum-v1.zip"))  # rl_zoo3's own layout
    assert (finished_grid / "runs/Pendulum-v1/random/offline_ddpg/seed_0/done.json").is_file()


def test_plotting_a_finished_grid_writes_the_figures(finished_grid: pathlib.Path, tmp_path: pathlib.Path) -> None:
    written = figures.plot_figure(finished_grid, "figure5", out=tmp_path)
    assert sorted(path.name for path in written) == ["figure5.pdf", "figure5.png"]
    assert (tmp_path / "figure5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "figure5.pdf").read_bytes()[:5] == b"%PDF-"
    _, text = tables.write_table(finished_grid, "figure5", out=tmp_path / "table.md")
    returns_table = text.split("Final value estimate")[0]
    rows = {line.split("|")[1].strip(): line for line in returns_table.splitlines() if line.startswith("| ")}
    assert "(1)" in rows["BCQ"] and "(1)" in rows["DDPG"] and "(1)" in rows["Behavioral (batch; concurrent: agent)"]
    # One seed: its return, with neither a std nor an interval.
    final = float(np.load(finished_grid / "runs/Pendulum-v1/random/bcq/seed_0/evaluations.npz")["results"][-1].mean())
    assert rows["BCQ"].endswith(f"| {final:.1f} ± – (1) |")
    # Pendulum has no D4RL scores, and the random setting's own random and behavioural returns are the same batch's.
    assert "D4RL" not in text and "dataset's own reference scores" not in text
    # Each trial apart: its every evaluation, its batch's return, its final value against its final true value.
    run = finished_grid / "runs/Pendulum-v1/random/bcq/seed_0"
    evaluations = np.load(run / "evaluations.npz")["results"].mean(axis=1)
    values = np.load(run / "values.npz")
    per_seed, final = text.split("Every evaluation per seed")[1].split("final true value per seed.")
    seeds = {line.split("|")[1].strip(): line for line in per_seed.splitlines() if line.startswith("| ")}
    assert "seed 0: " + " ".join(f"{r:.0f}" for r in evaluations) in seeds["BCQ"]
    batch = json.loads((finished_grid / "data/Pendulum-v1/random/seed_0/dataset/provenance.json").read_text())
    assert f"seed 0: {batch['episodes']['mean_return']:.1f}" in seeds["Batch's average return"]
    assert f"seed 0: {values['q_mean'][-1]:.1f} / {values['true_value'][-1]:.1f}" in final

    # A run without done.json is never read, whatever it holds.
    copy = tmp_path / "copy"
    shutil.copytree(finished_grid, copy)
    (copy / "runs/Pendulum-v1/random/bcq/seed_0/done.json").unlink()
    panel = figure_data.load_panel(copy, "Pendulum-v1", "random", ["bcq", "offline_ddpg"])
    assert "bcq" not in panel.returns and len(panel.returns["offline_ddpg"]) == 1 and len(panel.batch_returns) == 1

    assert cli(["figure5", "--scale", "tiny", "--env", "Pendulum-v1", "--out", str(finished_grid), "--plot-only"]) == 0
    assert (finished_grid / "figures" / "figure5.png").is_file() and (finished_grid / "tables" / "figure5.md").is_file()


def test_value_axes_turn_logarithmic_when_values_diverge() -> None:
    assert figures.value_scale([np.array([300.0, 320.0, 310.0])]) == "linear"
    assert figures.value_scale([np.array([300.0, 320.0]), np.array([1e3, 1e5, 1e8])]) == "log"
    assert figures.value_scale([np.array([-5.0, -8.0, -3e4, -2e6])]) == "symlog"


# Eight seeds whose mean (19.875), median (4.0) and IQM (4.5, the mean of the middle four: 2, 3, 5, 8) all differ;
# with four seeds the IQM is the median, so four would not tell the two apart.
EIGHT_SEEDS = [40.0, 2.0, 100.0, 5.0, 0.0, 8.0, 3.0, 1.0]


def _interval(text: str) -> tuple[float, float, float]:
    iqm, interval = text.removeprefix("IQM ").split(" [")
    low, high = interval.removesuffix("]").split(", ")
    return float(iqm), float(low), float(high)


def test_the_iqm_of_a_cell_is_the_mean_of_its_middle_half_with_a_reproducible_interval() -> None:
    middle = sorted(EIGHT_SEEDS)[2:6]
    assert np.mean(middle) not in (np.mean(EIGHT_SEEDS), np.median(EIGHT_SEEDS))
    state = np.random.get_state()
    text = tables._iqm_interval(EIGHT_SEEDS)
    iqm, low, high = _interval(text)
    assert iqm == pytest.approx(np.mean(middle), abs=0.05)
    assert low < iqm < high
    assert tables._iqm_interval(EIGHT_SEEDS) == text  # the same results, the same text
    assert np.array_equal(np.random.get_state()[1], state[1])  # NumPy's global random state is put back
    # One seed: the IQM is that value, and no interval; no seeds: a dash, as for mean ± std.
    assert tables._iqm_interval([-391.84]) == "IQM -391.8 [–]"
    assert tables._iqm_interval([]) == "–" and tables._cell([]) == "–"


def test_the_tables_show_the_iqm_beside_mean_and_std() -> None:
    """Eight seeds: the sample std and the IQM with its interval, in the returns and the normalised returns."""
    scores = ReferenceScores(0.0, 200.0)
    steps = np.array([100, 200])
    panel = figure_data.PanelResults("Pendulum-v1", "random", batch_returns=[-1200.0], batch_seeds=[0])
    panel.returns = {
        "bcq": [figure_data.Curve(k, steps, np.array([0.0, r]), scores) for k, r in enumerate(EIGHT_SEEDS)],
        "offline_ddpg": [figure_data.Curve(0, steps, np.array([0.0, -500.0]))],
    }
    text = tables.summary_table([panel], ["bcq", "offline_ddpg", "bc"])
    returns, normalized = text.split("Final value estimate")[0].split("Final return normalised by each dataset's own")
    assert f"95% stratified bootstrap CI, rliable, {tables.IQM_REPS} repetitions" in returns.splitlines()[0]
    assert "sample standard deviation over seeds (ddof=1" in returns.splitlines()[0]
    assert "ddof=1" in normalized.splitlines()[0] and "D4RL" not in text  # Pendulum has no D4RL scores
    rows = _rows(returns)
    mean_std, iqm = rows["BCQ"].split("; ")
    assert mean_std == f"{np.mean(EIGHT_SEEDS):.1f} ± {np.std(EIGHT_SEEDS, ddof=1):.1f} (8)"
    assert iqm == tables._iqm_interval(EIGHT_SEEDS) and _interval(iqm)[0] == pytest.approx(4.5, abs=0.05)
    assert rows["DDPG"] == "-500.0 ± – (1)" and rows["BC"] == "–"  # one seed: no std, no interval
    assert rows["Behavioral (batch; concurrent: agent)"] == "-1200.0 ± – (1)"
    # The normalised table: the same cells on 100 x R / 200 (the scores evaluations.npz records).
    rows = _rows(normalized)
    mean_std, iqm = rows["BCQ"].split("; ")
    assert mean_std == f"{np.mean(EIGHT_SEEDS) / 2:.1f} ± {np.std(EIGHT_SEEDS, ddof=1) / 2:.1f} (8)"
    iqm, low, high = _interval(iqm)
    assert iqm == pytest.approx(2.25, abs=0.05) and low < iqm < high
    # DDPG's run records none, but it learnt from seed 0's dataset, whose scores BCQ's seed 0 run records.
    assert rows["DDPG"] == "-250.0 ± – (1)" and rows["Behavioral (batch; concurrent: agent)"] == "-600.0 ± – (1)"


def _rows(table: str) -> dict[str, str]:
    """A markdown table's first cell of each row, by its row label."""
    return {line.split("|")[1].strip(): line.split("|")[2].strip() for line in table.splitlines() if "| " in line}


def _curves(finals: list[float], scores: ReferenceScores | None = None) -> list[figure_data.Curve]:
    return [figure_data.Curve(seed, np.array([100, 200]), np.array([0.0, r]), scores) for seed, r in enumerate(finals)]


def test_table_std_over_seeds_is_the_sample_std() -> None:
    # [1, 2, 6]: squared deviations 4, 1, 9, so the sample std is sqrt(14 / 2) = 2.65, the population's 2.16.
    assert tables._mean_std([1.0, 2.0, 6.0]) == "3.0 ± 2.6 (3)"
    assert tables._mean_std([-3.0, 3.0]) == "0.0 ± 4.2 (2)"  # sqrt(18), not 3.0
    assert tables._mean_std([7.0]) == "7.0 ± – (1)"  # one seed has no sample std
    panel = figure_data.PanelResults("Pendulum-v1", "random")
    panel.returns = {"bcq": _curves([1.0, 2.0, 6.0])}
    text = tables.summary_table([panel], ["bcq"])
    assert _rows(text.split("Final value estimate")[0])["BCQ"].startswith("3.0 ± 2.6 (3); ")
    assert "ddof=1" in text.splitlines()[0]


def test_table_under_five_seeds_shows_each_seed_not_an_interval() -> None:
    # Three seeds: rliable's "interval" would be about their range and the IQM their mean; the values are shown.
    cell = tables._cell([40.0, 2.0, 100.0])
    assert cell == "47.3 ± 49.4 (3); per seed 40.0, 2.0, 100.0"
    assert "IQM" not in cell and "[" not in cell
    assert tables._cell([4.0, 3.0, 2.0, 1.0]) == "2.5 ± 1.3 (4); per seed 4.0, 3.0, 2.0, 1.0"
    # Five: the IQM (the mean of the middle three, 25% trimmed each side) and its interval.
    five = tables._cell([10.0, 0.0, 1.0, 2.0, 3.0])
    assert "per seed" not in five
    iqm, low, high = _interval(five.split("; ")[1])
    assert iqm == pytest.approx(2.0) and low <= iqm <= high
    # In the table, seeds are listed in seed order, whatever order the curves were read in.
    panel = figure_data.PanelResults("Pendulum-v1", "random")
    panel.returns = {"bcq": list(reversed(_curves([40.0, 2.0, 100.0])))}
    returns = tables.summary_table([panel], ["bcq"]).split("Final value estimate")[0]
    assert _rows(returns)["BCQ"].endswith("per seed 40.0, 2.0, 100.0")


def test_table_d4rl_reference_scores_normalise_the_mujoco_returns() -> None:
    from sb3_bcq.common.evaluation import d4rl_reference_scores

    hopper = d4rl_reference_scores("Hopper-v5")
    assert (hopper.min, hopper.max) == (-20.272305, 3234.3)
    assert (d4rl_reference_scores("HalfCheetah-v5").min, d4rl_reference_scores("HalfCheetah-v5").max) == (
        -280.178953,
        12135.0,
    )
    assert (d4rl_reference_scores("Walker2d-v5").min, d4rl_reference_scores("Walker2d-v5").max) == (1.629008, 4592.3)
    assert d4rl_reference_scores("Pendulum-v1") is None and d4rl_reference_scores("Walker2d") is not None
    # A return at D4RL's random score is 0, at its expert score 100 (swapped, they would read 100 and 0).
    panel = figure_data.PanelResults("Hopper-v5", "fixed", batch_returns=[1607.0], batch_seeds=[0])
    panel.returns = {"bcq": _curves([-20.272305, 3234.3, 1607.014])}
    pendulum = figure_data.PanelResults("Pendulum-v1", "fixed")
    pendulum.returns = {"bcq": _curves([-150.0])}
    text = tables.summary_table([panel, pendulum], ["bcq", "bc"])
    d4rl = text.split("Final D4RL-normalised return")[1].split("Final value estimate")[0]
    assert "random / expert: Hopper -20.27 / 3234.3, HalfCheetah -280.18 / 12135.0, Walker2d 1.63 / 4592.3" in d4rl
    assert "D4RL's -v2 tasks" in d4rl and "Hopper-v5" in d4rl
    rows = {line.split("|")[1].strip(): line.split("|")[2:4] for line in d4rl.splitlines() if "| " in line}
    assert rows["BCQ"][0].strip() == "50.0 ± 50.0 (3); per seed 0.0, 100.0, 50.0"
    assert rows["BCQ"][1].strip() == "–"  # Pendulum: no D4RL scores
    assert rows["Behavioral (batch; concurrent: agent)"][0].strip() == "50.0 ± – (1)"
    assert "BC" not in rows  # no results, no row


def test_table_normalises_by_each_datasets_own_random_and_behavioural_returns() -> None:
    # Seed 0: the random-setting batch's return (-300) is 0, the fixed batch's (900) 100; seed 1 records its scores
    # in evaluations.npz (they win); seed 2 has no random batch and no recorded scores: left out.
    panel = figure_data.PanelResults(
        "Pendulum-v1", "fixed", batch_returns=[900.0, 500.0, 700.0], batch_seeds=[0, 1, 2], random_returns={0: -300.0}
    )
    recorded = ReferenceScores(0.0, 1000.0)
    steps = np.array([200])
    panel.returns = {
        "bcq": [
            *_curves([300.0]),
            figure_data.Curve(1, steps, np.array([250.0]), recorded),
            figure_data.Curve(2, steps, np.array([123.0])),
        ]
    }
    scores = figure_data.dataset_scores(panel)
    assert sorted(scores) == [0, 1] and scores[1] == recorded
    assert (scores[0].min, scores[0].max) == (-300.0, 900.0)
    own = tables.summary_table([panel], ["bcq"]).split("dataset's own reference scores")[1].split("Final value")[0]
    assert "100 x (R - random) / (behavioural - random)" in own
    rows = _rows(own)
    assert rows["BCQ"] == "37.5 ± 17.7 (2); per seed 50.0, 25.0"  # (300 + 300) / 1200 and 250 / 1000
    assert rows["Behavioral (batch; concurrent: agent)"] == "75.0 ± 35.4 (2); per seed 100.0, 50.0"
    # The random setting: its own batch is the random policy's, nothing to normalise by.
    random = figure_data.PanelResults("Pendulum-v1", "random", batch_returns=[-300.0], batch_seeds=[0])
    random.returns = {"bcq": _curves([-200.0])}
    assert figure_data.dataset_scores(random) == {}


def test_figure_data_reads_the_random_settings_batch_as_the_random_score(tmp_path: pathlib.Path) -> None:
    spec = planning.GridSpec.from_dict({**_spec_dict(), "settings": ["fixed", "random"]})
    tasks = planning.plan(spec)
    planning.record_plan(tmp_path, tasks, spec)
    by_path = {task.path: task for task in tasks}
    for setting, mean_return in (("fixed", 900.0), ("random", -300.0)):
        folder = tmp_path / planning.data_path("Pendulum-v1", setting, 0)
        (folder / "dataset").mkdir(parents=True)
        (folder / "dataset" / "provenance.json").write_text(json.dumps({"episodes": {"mean_return": mean_return}}))
        task = by_path[planning.data_path("Pendulum-v1", setting, 0)]
        (folder / "done.json").write_text(json.dumps({"config_hash": task.config_hash}))
    fixed = figure_data.load_panel(tmp_path, "Pendulum-v1", "fixed", ["bcq"])
    assert fixed.batch_returns == [900.0] and fixed.random_returns == {0: -300.0}
    assert figure_data.load_panel(tmp_path, "Pendulum-v1", "random", ["bcq"]).random_returns == {}
    # A random batch of other settings than the plan's (a stale result) is not read.
    done = tmp_path / planning.data_path("Pendulum-v1", "random", 0) / "done.json"
    done.write_text(json.dumps({"config_hash": "stale"}))
    assert figure_data.load_panel(tmp_path, "Pendulum-v1", "fixed", ["bcq"]).random_returns == {}


def test_behavioural_curves_are_cut_to_the_learners_range() -> None:
    steps = np.arange(5_000, 100_001, 5_000)
    panel = figure_data.PanelResults("Hopper-v5", "fixed")
    panel.returns = {
        "bcq": [figure_data.Curve(0, np.arange(5_000, 25_001, 5_000), np.ones(5))],
        figure_data.BEHAVIORAL: [figure_data.Curve(0, steps, steps / 100.0)],
    }
    empty = np.zeros(0)
    panel.values = {
        figure_data.BEHAVIORAL: [figure_data.ValueCurve(0, steps, steps / 10.0, empty, empty, empty, "restored")]
    }
    last = figure_data.last_iteration(panel, ["bcq"])
    clipped = figure_data.cut_behavioral(panel, last)
    assert last == 25_000
    assert clipped.returns[figure_data.BEHAVIORAL][0].returns.max() == 250.0  # not 1000: the y-range is the plotted one
    assert clipped.values[figure_data.BEHAVIORAL][0].timesteps.max() == 25_000
    assert panel.returns[figure_data.BEHAVIORAL][0].timesteps.max() == 100_000  # the loaded results are not changed


def test_resumed_grid_skips_finished_runs(finished_grid: pathlib.Path) -> None:
    before = {path: path.stat().st_mtime_ns for path in finished_grid.glob("**/done.json")}
    lines: list[str] = []
    report = grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), finished_grid, workers=2, log=lines.append)
    assert len(report.skipped) == 3 and report.completed == [] and report.ok
    assert "all 3 tasks finished before" in lines[0]
    assert {path: path.stat().st_mtime_ns for path in finished_grid.glob("**/done.json")} == before


@pytest.mark.expensive  # ~30 s: a Ray instance takes ~10 s to start and stop, then the two runs
def test_two_run_grid_on_a_local_ray_instance(finished_grid: pathlib.Path, tmp_path: pathlib.Path) -> None:
    ray = pytest.importorskip("ray", reason="ray is not installed: the Ray backend cannot be tested")
    # The dataset is copied finished, so that Ray runs the two training runs (each asking for half the one CPU).
    dataset = "data/Pendulum-v1/random/seed_0"
    shutil.copytree(finished_grid / dataset, tmp_path / dataset)
    spec = grid.GridSpec.from_dict({**TINY_GRID, "resources": {"num_cpus": 0.5}})
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        report = grid.run_grid(spec, tmp_path, backend="ray", log=lambda _: None)
    finally:
        ray.shutdown()
    assert report.ok, report.summary()
    assert report.skipped == [dataset] and len(report.completed) == 2
    for algo in ("bcq", "offline_ddpg"):
        run = tmp_path / f"runs/Pendulum-v1/random/{algo}/seed_0"
        assert (run / "done.json").is_file() and np.load(run / "evaluations.npz")["timesteps"].tolist() == [100, 200]


# --------------------------------------------------------------------------------------------------------------------
# The author's code beside ours, and grid variants

# A stand-in with the author's early API (sfujim/BCQ at 115f77d: BCQ(state_dim, action_dim, max_action),
# train(replay_buffer, iterations, batch_size), select_action(state), a critic(state, action), utils.ReplayBuffer
# storing (s, s', a, r, d) tuples). The real code is not part of this repository; this checks our side of it.
FAKE_AUTHOR_BCQ = """
import numpy as np
import torch

class Critic(torch.nn.Module):
    def __init__(self, state_dim, action_dim):
        super().__init__()
        self.l1 = torch.nn.Linear(state_dim + action_dim, 1)

    def forward(self, state, action):
        return self.l1(torch.cat([state, action], 1))


class BCQ:
    def __init__(self, state_dim, action_dim, max_action):
        self.max_action = max_action
        self.critic = Critic(state_dim, action_dim)
        self.seen = []

    def train(self, replay_buffer, iterations, batch_size=100, discount=0.99, tau=0.005):
        state, next_state, action, reward, done = replay_buffer.sample(batch_size)
        self.seen.append(iterations)

    def select_action(self, state):
        return np.full(1, 0.5 * self.max_action, dtype=np.float32)
"""
FAKE_AUTHOR_UTILS = """
import numpy as np

class ReplayBuffer:
    def __init__(self):
        self.storage = []

    def add(self, data):
        self.storage.append(data)

    def sample(self, batch_size):
        ind = np.random.randint(0, len(self.storage), size=batch_size)
        cols = list(zip(*[self.storage[i] for i in ind]))
        return tuple(np.array([np.array(x, copy=False) for x in col]) for col in cols)
"""


@pytest.fixture
def fake_author_code(tmp_path: pathlib.Path) -> pathlib.Path:
    folder = tmp_path / "author"
    folder.mkdir()
    (folder / "BCQ.py").write_text(FAKE_AUTHOR_BCQ)
    (folder / "utils.py").write_text(FAKE_AUTHOR_UTILS)
    return folder


def test_the_authors_code_gets_our_batch_in_its_units(pendulum_buffer: ReplayBuffer, fake_author_code) -> None:
    from sb3_bcq.experiments.author_code import AuthorBCQ

    pendulum_buffer.dones[5, 0], pendulum_buffer.timeouts[5, 0] = 1.0, 0.0  # one real terminal state
    model = AuthorBCQ(fake_author_code, pendulum_buffer, seed=0)
    storage = model.author_buffer.storage
    assert model.version == "early" and len(storage) == 450 and model.max_action == 2.0
    s, s2, a, r, d = storage[7]
    np.testing.assert_array_equal(s, pendulum_buffer.observations[7, 0])
    np.testing.assert_array_equal(s2, pendulum_buffer.next_observations[7, 0])
    np.testing.assert_allclose(a, 2.0 * pendulum_buffer.actions[7, 0])  # env units, as the author's buffers hold
    assert float(r) == pendulum_buffer.rewards[7, 0] and np.ndim(r) == np.ndim(d) == 0
    # Time-limit ends are not done (the author's generate_buffer.py); real terminal states are.
    ends = np.flatnonzero(pendulum_buffer.timeouts[:450, 0])
    assert len(ends) == 2 and all(float(storage[i][4]) == 0.0 for i in ends) and float(storage[5][4]) == 1.0
    actions, _ = model.predict(np.zeros((3, 3), dtype=np.float32))
    assert actions.shape == (3, 1) and np.all(actions == 1.0)  # select_action, row by row, in env units
    q = model.policy.q_value(th.zeros(2, 3), th.ones(2, 1))  # scaled actions go in as env units
    expected = model.agent.critic(th.zeros(2, 3), 2.0 * th.ones(2, 1))
    assert th.allclose(q, expected)


def test_a_grid_plans_variants_and_the_authors_code(tmp_path: pathlib.Path, fake_author_code) -> None:
    spec = planning.GridSpec.from_dict(
        {
            "name": "side-by-side",
            "scale": "tiny",
            "envs": ["Pendulum-v1"],
            "settings": ["random"],
            "algorithms": ["bcq", "bcq_summed", "author_bcq"],
            "variants": {"bcq_summed": {"algo": "bcq", "hyperparams": {"vae_reconstruction": "sum"}}},
            "author_code": str(fake_author_code),
        }
    )
    tasks = {task.path: task for task in planning.plan(spec)}
    plain, variant = tasks["runs/Pendulum-v1/random/bcq/seed_0"], tasks["runs/Pendulum-v1/random/bcq_summed/seed_0"]
    assert variant.kind == "train" and variant.params["algo"] == "bcq"
    assert variant.params["zoo"] == {**plain.params["zoo"], "vae_reconstruction": "sum"}
    author = tasks["runs/Pendulum-v1/random/author_bcq/seed_0"]
    assert author.kind == "author_train" and author.deps == plain.deps
    assert set(author.params["code_sha256"]) == {"BCQ.py", "utils.py"}
    assert author.params["protocol"] == plain.params["protocol"] and author.params["iterations"] == 200
    bad = {**spec.__dict__, "author_code": None}
    with pytest.raises(planning.GridError, match="needs author_code"):
        planning.GridSpec(**{key: value for key, value in bad.items() if not key.startswith("_")})
    with pytest.raises(planning.GridError, match="not an offline algorithm"):
        planning.GridSpec.from_dict({**_spec_dict(), "variants": {"x": {"algo": "td9"}}, "algorithms": ["x"]})
    with pytest.raises(planning.GridError, match="concurrent"):
        planning.GridSpec.from_dict(
            {
                **_spec_dict(),
                "settings": ["concurrent"],
                "algorithms": ["author_bcq"],
                "author_code": str(fake_author_code),
            }
        )
    # Beside other settings, the concurrent cells run without the author's code (it has no concurrent mode).
    mixed = planning.GridSpec.from_dict(
        {
            **_spec_dict(),
            "settings": ["concurrent", "random"],
            "algorithms": ["bcq", "author_bcq"],
            "author_code": str(fake_author_code),
        }
    )
    assert sorted(task.path for task in planning.plan(mixed) if task.path.startswith("runs/")) == [
        "runs/Pendulum-v1/concurrent/bcq/seed_0",
        "runs/Pendulum-v1/random/author_bcq/seed_0",
        "runs/Pendulum-v1/random/bcq/seed_0",
    ]


def _spec_dict() -> dict:
    return {"name": "g", "scale": "tiny", "envs": ["Pendulum-v1"], "settings": ["random"], "algorithms": ["bcq"]}


def test_the_authors_code_runs_as_a_grid_task_under_the_protocol(tmp_path: pathlib.Path, fake_author_code) -> None:
    spec = planning.GridSpec.from_dict(
        {**_spec_dict(), "algorithms": ["author_bcq"], "author_code": str(fake_author_code)}
    )
    report = grid.run_grid(spec, tmp_path / "grid", workers=1, log=lambda _: None)
    assert report.ok, report.summary()
    run = tmp_path / "grid/runs/Pendulum-v1/random/author_bcq/seed_0"
    record = json.loads((run / "author.json").read_text())
    assert record["version"] == "early" and record["iterations"] == 200
    with np.load(run / "evaluations.npz") as data:  # the protocol's records, as for our own runs
        assert list(data["timesteps"]) == [100, 200] and not bool(data["deterministic"])
    with np.load(run / "values.npz") as data:
        assert list(data["timesteps"]) == [50, 100, 150, 200] and str(data["true_kind"]) == true_values.RESTORED
    _, text = tables.write_table(tmp_path / "grid", "figure5", ["Pendulum-v1"], out=tmp_path / "table.md")
    assert "BCQ (author's code)" in text
    # Code that differs from what the grid planned with is refused, not run.
    (fake_author_code / "BCQ.py").write_text(FAKE_AUTHOR_BCQ + "\n# edited\n")
    task = next(task for task in planning.planned_tasks(tmp_path / "grid") if task.kind == "author_train")
    with pytest.raises(planning.GridError, match="not the code this grid planned with"):
        from sb3_bcq.experiments.task import _run_author_code

        _run_author_code(run, task.params, tmp_path / "grid")


def test_a_variant_keeps_one_colour_in_every_panel():
    """Agents outside the named colours (a grid's variants) get a spare colour once, then keep it."""
    from sb3_bcq.experiments.figures import _NAMED, COLORS, agent_color

    first, second = agent_color("test_variant_a"), agent_color("test_variant_b")
    assert first != second and {first, second}.isdisjoint(COLORS[name] for name in _NAMED)
    assert agent_color("test_variant_a") == first and agent_color("bcq") == COLORS["bcq"]


def test_a_grid_resumes_from_a_copy_holding_only_the_small_files(finished_grid, tmp_path):
    """A git copy of a grid folder (results/.gitignore) has its finished runs' records, not their datasets or
    models: finished runs stay finished, a dataset is remade only for a run that needs it again."""
    copy = tmp_path / "clone"
    shutil.copytree(finished_grid, copy)
    for path in copy.glob("**/*"):
        if path.is_file() and not fnmatch.fnmatch(path.name, "*.json") and path.suffix != ".npz":
            path.unlink()
    for path in copy.glob("data/**/replay_buffer.npz"):
        path.unlink()
    shutil.rmtree(copy / "runs/Pendulum-v1/random/bcq/seed_0")  # one cell's run deleted: it reruns
    lines: list[str] = []
    report = grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), copy, workers=1, log=lines.append)
    assert report.ok, report.summary()
    assert sorted(report.completed) == ["data/Pendulum-v1/random/seed_0", "runs/Pendulum-v1/random/bcq/seed_0"]
    assert report.skipped == ["runs/Pendulum-v1/random/offline_ddpg/seed_0"]
    assert any("remake  data/Pendulum-v1/random/seed_0" in line and "replay_buffer.npz" in line for line in lines)
    before = np.load(finished_grid / "data/Pendulum-v1/random/seed_0/dataset/replay_buffer.npz")
    after = np.load(copy / "data/Pendulum-v1/random/seed_0/dataset/replay_buffer.npz")
    np.testing.assert_array_equal(before["observations"], after["observations"])  # the same data, remade
    again = grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), copy, workers=1, log=lambda _: None)
    assert again.completed == [] and len(again.skipped) == 3


def test_a_dataset_remade_with_other_contents_is_not_mixed_with_the_runs_on_the_first(finished_grid, tmp_path):
    """A dataset remade on another machine can differ (an expert's float32 products round differently on another
    CPU): the finished runs on the first one are named, and nothing trains on the new one beside them."""
    copy = tmp_path / "clone"
    shutil.copytree(finished_grid, copy)
    data = "data/Pendulum-v1/random/seed_0"
    (copy / data / "dataset/replay_buffer.npz").unlink()
    shutil.rmtree(copy / "runs/Pendulum-v1/random/bcq/seed_0")
    # The records of a copy made before done.json listed its inputs, whose dataset was another machine's.
    provenance_file = copy / data / "dataset/provenance.json"
    provenance = json.loads(provenance_file.read_text())
    provenance["files"]["replay_buffer.npz"]["sha256"] = "0" * 64
    provenance_file.write_text(json.dumps(provenance))
    finished_run = copy / "runs/Pendulum-v1/random/offline_ddpg/seed_0"
    record = json.loads((finished_run / "done.json").read_text())
    del record["inputs"]
    (finished_run / "done.json").write_text(json.dumps(record))
    lines: list[str] = []
    report = grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), copy, workers=1, log=lines.append)
    assert not report.ok and list(report.failed) == [data]
    assert "1 finished task(s) ran on (runs/Pendulum-v1/random/offline_ddpg/seed_0 ran on" in report.failed[data]
    assert "SHA-256 000000000000 when it ran" in report.failed[data]
    assert report.blocked == ["runs/Pendulum-v1/random/bcq/seed_0"]  # not trained on the new data
    assert any(line.startswith(f"  DIFFERS {data}") for line in lines)
    # The finished run's record now names the dataset it ran on, so the next invocation refuses from the start.
    assert json.loads((finished_run / "done.json").read_text())["inputs"][data]["replay_buffer.npz"] == "0" * 64
    with pytest.raises(planning.GridError, match=r"replaced by others.*offline_ddpg/seed_0"):
        grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), copy, workers=1, log=lambda _: None)
    # Status and the figures read it as a stale result, not as a finished run on the data the folder holds.
    states = {status.task.path: status.state for status in grid.grid_status(copy)}
    assert states["runs/Pendulum-v1/random/offline_ddpg/seed_0"] == "stale" and states[data] == "done"
    panel = figure_data.load_panel(copy, "Pendulum-v1", "random", ["offline_ddpg"])
    assert not panel.returns.get("offline_ddpg")
    shutil.rmtree(finished_run)  # the remedy the error names: both runs then train on the new data
    report = grid.run_grid(grid.GridSpec.from_dict(TINY_GRID), copy, workers=1, log=lambda _: None)
    assert report.ok and sorted(report.completed) == [
        "runs/Pendulum-v1/random/bcq/seed_0",
        "runs/Pendulum-v1/random/offline_ddpg/seed_0",
    ]
