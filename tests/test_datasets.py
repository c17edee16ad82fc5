"""The datasets module: the paper's DDPG, the five kinds, provenance, formats, simulator states, the CLI."""

from __future__ import annotations

import json
import pathlib
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from scipy import stats
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.td3.policies import TD3Policy

from sb3_bcq import BCQ
from sb3_bcq.algorithms import offline_algorithms
from sb3_bcq.common.buffers import NPZ_NAME, PICKLE_NAME, DatasetError, load_buffer, load_npz
from sb3_bcq.common.envs import make_eval_env
from sb3_bcq.common.evaluation import evaluate
from sb3_bcq.common.utils import denormals_flushed
from sb3_bcq.datasets import (
    LateActionCritic,
    OfflineLearner,
    PaperDDPGPolicy,
    convert,
    load_dataset,
    load_expert,
    load_provenance,
    load_sim_states,
    make_behavioral_ddpg,
    make_expert_td3,
    make_fixed,
    make_imitation,
    make_noisy_expert,
    make_random,
    paper_learning_starts,
    restore,
    run_concurrent,
    train_behavioral,
    train_experts,
    training,
)
from sb3_bcq.datasets.__main__ import build_parser, main
from sb3_bcq.datasets.collected import _ExpertActions
from sb3_bcq.datasets.io import building, episode_statistics
from sb3_bcq.datasets.training import BehavioralResult

SMALL = [32, 32]
FIXED = {"env_id": "InvertedPendulum-v5", "steps": 400, "learning_starts": 100, "net_arch": SMALL, "seed": 3}


def _arrays(buffer: ReplayBuffer) -> dict[str, np.ndarray]:
    rows = buffer.buffer_size if buffer.full else buffer.pos
    names = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
    return {name: getattr(buffer, name)[:rows] for name in names}


def _assert_same_buffer(a: ReplayBuffer, b: ReplayBuffer) -> None:
    assert (a.buffer_size, a.n_envs, a.pos, a.full) == (b.buffer_size, b.n_envs, b.pos, b.full)
    assert a.handle_timeout_termination == b.handle_timeout_termination
    assert a.observation_space == b.observation_space and a.action_space == b.action_space
    for name, values in _arrays(a).items():
        other = _arrays(b)[name]
        assert values.dtype == other.dtype, name
        np.testing.assert_array_equal(values, other, err_msg=name)


class _Recorder(BaseCallback):
    """Logs what the DDPG experiences at every env step, as SB3 is about to store it."""

    def __init__(self) -> None:
        super().__init__()
        self.obs, self.actions, self.rewards, self.next_obs, self.dones, self.returns = [], [], [], [], [], []
        self.flushed: list[bool] = []

    def _on_step(self) -> bool:
        self.flushed.append(denormals_flushed())
        infos, dones = self.locals["infos"], self.locals["dones"]
        next_obs = self.locals["new_obs"][0].copy()
        if dones[0]:
            next_obs = infos[0]["terminal_observation"]
        self.obs.append(self.model._last_obs[0].copy())
        self.actions.append(self.locals["buffer_actions"][0].copy())
        self.rewards.append(float(self.locals["rewards"][0]))
        self.next_obs.append(next_obs)
        self.dones.append(bool(dones[0]))
        if "episode" in infos[0]:
            self.returns.append((len(self.rewards), infos[0]["episode"]["r"]))
        return True


class _Interrupt(BaseCallback):
    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt("simulated kill")
        return True


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    return tmp_path_factory.mktemp("datasets")


@pytest.fixture(scope="module")
def fixed_run(workdir: pathlib.Path) -> tuple[pathlib.Path, _Recorder]:
    th.set_num_threads(1)
    recorder = _Recorder()
    config = dict(FIXED)
    result = make_fixed(
        config.pop("env_id"), config.pop("steps"), workdir / "fixed", progress_bar=False, callback=recorder, **config
    )
    return result.path, recorder


@pytest.fixture(scope="module")
def pendulum_expert(workdir: pathlib.Path) -> pathlib.Path:
    th.set_num_threads(1)
    out = workdir / "experts" / "pendulum.zip"
    train_behavioral(
        "Pendulum-v1", 400, out, seed=1, learning_starts=200, net_arch=SMALL, n_eval_episodes=1, progress_bar=False
    )
    return out


# ----------------------------------------------------------------------------------------------------------------
# The behavioural DDPG


def test_paper_ddpg_is_sb3_ddpg_with_appendix_d_settings() -> None:
    model = make_behavioral_ddpg("Hopper-v5", seed=0, buffer_size=10)
    assert type(model) is DDPG and isinstance(model.policy, PaperDDPGPolicy)
    assert model.batch_size == 100 and model.tau == 0.005 and model.gamma == 0.99
    assert model.train_freq.frequency == 1 and model.train_freq.unit.value == "episode"
    assert model.gradient_steps == -1 and model.learning_starts == 1000
    # Figure 7: the state alone enters the 400 layer, the action joins at the 300 layer.
    critic = model.policy.critic
    assert isinstance(critic, LateActionCritic) and critic.n_critics == 1
    first, head = critic.q_networks[0].state_layer[0], critic.q_networks[0].head[0]
    assert (first.in_features, first.out_features) == (11, 400)
    assert (head.in_features, head.out_features) == (400 + 3, 300)
    actor_layers = [m for m in model.policy.actor.mu if isinstance(m, th.nn.Linear)]
    assert [layer.out_features for layer in actor_layers] == [400, 300, 3]
    assert model.policy.actor.optimizer.param_groups[0]["lr"] == 1e-4
    assert model.policy.critic.optimizer.param_groups[0]["lr"] == 1e-3
    assert model.policy.critic.optimizer.param_groups[0]["weight_decay"] == 1e-2
    assert model.policy.actor.optimizer.param_groups[0]["weight_decay"] == 0
    assert paper_learning_starts("HalfCheetah-v5") == 10_000 and paper_learning_starts("Walker2d-v4") == 1_000


def test_stock_ddpg_is_one_option_away() -> None:
    model = make_behavioral_ddpg("Pendulum-v1", seed=0, paper=False, buffer_size=10)
    assert type(model.policy) is TD3Policy
    assert (model.batch_size, model.learning_starts, model.gradient_steps) == (256, 100, 1)
    assert model.train_freq.unit.value == "step"


def test_behavioural_ddpg_trains_with_subnormals_flushed(fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    # SB3's own DDPG.learn() runs inside the dataset kinds' flush scope; the mode found before is back after.
    flushed = fixed_run[1].flushed
    assert len(flushed) >= FIXED["steps"] and all(flushed)  # SB3 also counts the refused step past the last
    assert not denormals_flushed()


def test_separate_learning_rates_survive_sb3_training(fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    # SB3's train() writes its one learning rate into every optimizer; the actor must stay at 1e-4.
    model = DDPG.load(fixed_run[0] / "behavioral_model.zip", buffer_size=1)
    assert isinstance(model.policy, PaperDDPGPolicy) and model._n_updates > 0
    model.set_env(make_behavioral_ddpg("InvertedPendulum-v5", buffer_size=10).env)
    model.replay_buffer = load_buffer(fixed_run[0])
    model.set_logger(configure(None, []))
    model.train(gradient_steps=2, batch_size=100)
    assert model.policy.actor.optimizer.param_groups[0]["lr"] == 1e-4
    assert model.policy.critic.optimizer.param_groups[0]["lr"] == 1e-3


# ----------------------------------------------------------------------------------------------------------------
# fixed


def test_fixed_holds_exactly_what_the_ddpg_experienced(fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    folder, recorder = fixed_run
    data = load_dataset(folder)
    buffer, n = data.buffer, FIXED["steps"]
    assert data.provenance["size"] == n and buffer.buffer_size == n and buffer.full
    # The recorder also saw the one step past n that was refused; the buffer holds the first n.
    assert len(recorder.rewards) == n + 1
    flat = {name: values.reshape(n, -1) for name, values in _arrays(buffer).items()}
    np.testing.assert_array_equal(flat["observations"], np.asarray(recorder.obs[:n]))
    np.testing.assert_array_equal(flat["actions"], np.asarray(recorder.actions[:n], dtype=np.float32))
    np.testing.assert_array_equal(flat["next_observations"], np.asarray(recorder.next_obs[:n]))
    np.testing.assert_array_equal(flat["rewards"][:, 0], np.asarray(recorder.rewards[:n], dtype=np.float32))
    np.testing.assert_array_equal(flat["dones"][:, 0] > 0, np.asarray(recorder.dones[:n]))
    # The warm-up is uniform (SB3 alone would add the noise and clip, piling actions at ±1); then N(0, 0.5) noise.
    warmup = flat["actions"][: FIXED["learning_starts"], 0]
    assert np.all(np.abs(warmup) < 1.0) and stats.kstest(warmup, stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
    assert np.abs(flat["actions"]).max() <= 1.0 and flat["actions"][100:].std() > 0.3
    provenance = data.provenance
    assert provenance["kind"] == "fixed" and provenance["noise"]["std"] == 0.5
    assert provenance["behavioral"]["algo"] == "stable_baselines3.ddpg.ddpg.DDPG"
    assert {"stable_baselines3", "torch", "gymnasium", "mujoco", "numpy", "python", "sb3_bcq"} <= set(
        provenance["versions"]
    )


def test_provenance_returns_are_the_episodes_in_the_data(fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    folder, recorder = fixed_run
    episodes = load_provenance(folder)["episodes"]
    # Monitor's episodes that ended within the stored transitions.
    monitor = [value for end, value in recorder.returns if end <= FIXED["steps"]]
    assert episodes["count"] == len(monitor) > 5
    np.testing.assert_allclose(episodes["returns"], monitor, rtol=1e-5)
    assert episodes["mean_return"] == pytest.approx(np.mean(monitor), rel=1e-5)
    assert episodes["std_return"] == pytest.approx(np.std(monitor), rel=1e-5)
    assert episodes["excluded_transitions"] == FIXED["steps"] - sum(episodes["lengths"])


def test_restored_sim_state_reproduces_next_observation(fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    data = load_dataset(fixed_run[0])
    states = load_sim_states(fixed_run[0])
    assert states is not None and states.kind == "mujoco" and len(states) == FIXED["steps"]
    env = gym.make(FIXED["env_id"])
    env.reset(seed=123)
    low, high = env.action_space.low, env.action_space.high
    obs, actions = data.buffer.observations[:, 0], data.buffer.actions[:, 0]
    next_obs, dones = data.buffer.next_observations[:, 0], data.buffer.dones[:, 0]
    for index in range(0, FIXED["steps"], 7):
        states.restore(env, index)
        # The state is the one *before* the action: the env's observation now is the stored observation.
        np.testing.assert_allclose(env.unwrapped._get_obs(), obs[index], atol=1e-6)
        reproduced, _, terminated, truncated, _ = env.step(low + 0.5 * (actions[index] + 1.0) * (high - low))
        np.testing.assert_allclose(reproduced, next_obs[index], atol=1e-6)
        assert (terminated or truncated) == bool(dones[index])
    # Elapsed steps restart at 0 after every episode end.
    starts = np.flatnonzero(dones[:-1] > 0.5) + 1
    assert np.all(states.elapsed_steps[starts] == 0) and states.elapsed_steps[0] == 0


def test_interrupted_fixed_run_resumes(workdir: pathlib.Path, fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    config = dict(FIXED)
    env_id, steps = config.pop("env_id"), config.pop("steps")
    out = workdir / "fixed-resumed"
    with pytest.raises(KeyboardInterrupt):
        make_fixed(env_id, steps, out, checkpoint_freq=50, progress_bar=False, callback=_Interrupt(250), **config)
    assert not out.exists()  # nothing that looks complete
    partial = out.with_name(out.name + ".partial")
    saved = json.loads((partial / "checkpoint" / "state.json").read_text())["num_timesteps"]
    assert 50 <= saved < 250
    with pytest.raises(ValueError, match="exploration_std"):
        make_fixed(env_id, steps, out, exploration_std=0.3, progress_bar=False, **config)
    result = make_fixed(env_id, steps, out, checkpoint_freq=50, progress_bar=False, **config)
    assert not partial.exists()
    resumed = load_dataset(result.path)
    assert resumed.provenance["size"] == steps and resumed.provenance["behavioral"]["resumed_at"] == [saved]
    assert resumed.buffer.full and resumed.buffer.buffer_size == steps
    # Up to the checkpoint, the resumed run is the uninterrupted one (same seed, same code path).
    uninterrupted = load_dataset(fixed_run[0]).buffer
    for name, values in _arrays(resumed.buffer).items():
        np.testing.assert_array_equal(values[:saved], _arrays(uninterrupted)[name][:saved], err_msg=name)
    assert resumed.sim_states is not None and np.all(np.isfinite(resumed.sim_states.qpos))


# ----------------------------------------------------------------------------------------------------------------
# behavioral, imitation, noisy-expert, random


def test_behavioral_zip_records_its_env_and_evaluation(pendulum_expert: pathlib.Path) -> None:
    model = DDPG.load(pendulum_expert, buffer_size=1)
    assert isinstance(model.policy, PaperDDPGPolicy)
    assert model.behavioral_provenance["env_id"] == "Pendulum-v1"
    sidecar = json.loads(pendulum_expert.with_suffix(".json").read_text())
    assert sidecar["steps"] == 400 and len(sidecar["evaluation"]["returns"]) == 1
    assert not pendulum_expert.with_name(pendulum_expert.name + ".partial").exists()
    # The paper's selection: the final model, and no setting of the best-checkpoint option in its settings.
    assert sidecar["selection"] == {"kind": "final", "step": 400}
    assert not {"keep_best", "eval_freq", "n_eval_episodes", "algo"} & set(sidecar["settings"])


def test_imitation_actions_are_the_experts_deterministic_actions(
    workdir: pathlib.Path, pendulum_expert: pathlib.Path
) -> None:
    result = make_imitation(pendulum_expert, 450, workdir / "imitation", seed=5, progress_bar=False)
    data = load_dataset(result.path)
    expert = DDPG.load(pendulum_expert, buffer_size=1)
    obs, actions = data.buffer.observations[:, 0], data.buffer.actions[:, 0]
    expected = expert.policy.scale_action(expert.predict(obs, deterministic=True)[0])
    np.testing.assert_allclose(actions, expected, atol=1e-6)
    provenance = data.provenance
    assert provenance["env_id"] == "Pendulum-v1" and provenance["kind"] == "imitation"
    assert provenance["behavioral"]["sha256"] == provenance["files"]["behavioral_model.zip"]["sha256"]
    assert provenance["behavioral"]["actions"] == "float64, rounded to float32"
    # Pendulum's episodes are 200 steps, cut by the time limit: two complete, 50 transitions left out.
    rewards = data.buffer.rewards[:, 0].astype(np.float64)
    episodes = provenance["episodes"]
    assert episodes["count"] == 2 and episodes["excluded_transitions"] == 50
    np.testing.assert_allclose(episodes["returns"], [rewards[:200].sum(), rewards[200:400].sum()], rtol=1e-6)
    assert data.buffer.timeouts[199, 0] == 1 and data.buffer.dones[199, 0] == 1
    # Pendulum's state (angle, velocity) restores too.
    states = data.sim_states
    assert states is not None and states.kind == "classic_control"
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    for index in (0, 17, 199, 200, 333):
        states.restore(env, index)
        reproduced, *_ = env.step(2.0 * actions[index])
        np.testing.assert_allclose(reproduced, data.buffer.next_observations[index, 0], atol=1e-6)


def test_expert_actions_are_computed_in_float64_and_rounded_once() -> None:
    """Float32 products round differently on another CPU, and a MuJoCo episode turns that into another dataset: the
    collected action is the float64 forward pass of the observation the policy sees (float32), rounded to float32
    once, which an independent float64 computation reproduces bit for bit (SB3's float32 ``predict`` does not)."""
    expert = make_behavioral_ddpg("Pendulum-v1", seed=0, net_arch=[64, 64], buffer_size=10)
    act = _ExpertActions(expert)
    obs = np.random.default_rng(0).normal(size=(500, 3)) * [1.0, 1.0, 4.0]
    x = obs.astype(np.float32).astype(np.float64)
    layers = [layer for layer in expert.policy.actor.mu if isinstance(layer, th.nn.Linear)]
    for index, layer in enumerate(layers):
        x = x @ layer.weight.detach().double().numpy().T + layer.bias.detach().double().numpy()
        x = np.maximum(x, 0.0) if index < len(layers) - 1 else np.tanh(x)
    actions = np.stack([act(row) for row in obs])
    assert actions.dtype == np.float32 and act.precision == "float64, rounded to float32"
    np.testing.assert_array_equal(actions, x.astype(np.float32))
    # The same actions as SB3's own, to float32's rounding.
    np.testing.assert_allclose(
        actions, expert.policy.scale_action(expert.predict(obs, deterministic=True)[0]), atol=1e-6
    )


def test_noisy_expert_mixes_uniform_and_gaussian_actions_in_the_papers_proportions(workdir: pathlib.Path) -> None:
    # An expert whose actions stay well inside [-1, 1], so that the noise is rarely clipped.
    expert = make_behavioral_ddpg("Pendulum-v1", seed=0, net_arch=[16], buffer_size=10)
    with th.no_grad():
        expert.policy.actor.mu[-2].weight.mul_(0.05)
        expert.policy.actor.mu[-2].bias.zero_()
    n, prob, std = 3000, 0.3, 0.3
    result = make_noisy_expert(expert, n, workdir / "noisy", env_id="Pendulum-v1", seed=2, progress_bar=False)
    data = load_dataset(result.path)
    actions = data.buffer.actions[:, 0, 0].astype(np.float64)
    obs = data.buffer.observations[:, 0]
    expert_actions = expert.policy.scale_action(expert.predict(obs, deterministic=True)[0])[:, 0]
    assert np.abs(expert_actions).max() < 0.3 and expert_actions.std() > 1e-3
    flags = data.extras["random_action"].astype(bool)
    # Binomial(n, 0.3): four standard deviations.
    assert abs(flags.mean() - prob) < 4 * np.sqrt(prob * (1 - prob) / n)
    assert data.provenance["noise"]["random_actions_taken"] == int(flags.sum())
    # Random actions: uniform over [-1, 1], unrelated to the expert's action.
    assert stats.kstest(actions[flags], stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(actions[flags], expert_actions[flags])[0, 1]) < 4 / np.sqrt(flags.sum())
    # The others: the expert's action plus N(0, 0.3), clipped.
    residual = actions[~flags] - expert_actions[~flags]
    inside = np.abs(actions[~flags]) < 1.0
    assert inside.mean() > 0.99
    assert stats.kstest(residual[inside], stats.norm(scale=std).cdf).pvalue > 1e-3
    assert residual[inside].std() == pytest.approx(std, rel=4 / np.sqrt(2 * inside.sum()))


def test_random_dataset(workdir: pathlib.Path) -> None:
    result = make_random("Pendulum-v1", 500, workdir / "random", seed=4, progress_bar=False)
    data = load_dataset(result.path)
    actions = data.buffer.actions[:500, 0, 0]
    assert data.buffer.pos == 500 or data.buffer.full
    assert stats.kstest(actions, stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
    assert data.provenance["kind"] == "random" and data.provenance["episodes"]["count"] == 2
    assert data.provenance["sim_state"]["restorable"]
    again = make_random("Pendulum-v1", 500, workdir / "random-again", seed=4, progress_bar=False)
    _assert_same_buffer(data.buffer, load_dataset(again.path).buffer)  # seeded


class _Line(gym.Env):
    """A point on a line: a Box env with no simulator state to restore."""

    observation_space = gym.spaces.Box(-100.0, 100.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x = np.zeros(1, dtype=np.float32)
        return self.x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.x = (self.x + action).astype(np.float32)
        return self.x.copy(), -float(abs(self.x[0])), False, False, {}


LINE_ID = "sb3_bcq_tests/Line-v0"
if LINE_ID not in gym.registry:
    gym.register(LINE_ID, entry_point=_Line, max_episode_steps=20)


def test_env_without_restorable_state_is_recorded_as_such(tmp_path: pathlib.Path) -> None:
    result = make_random(LINE_ID, 50, tmp_path / "line", progress_bar=False)
    record = result.provenance["sim_state"]
    assert record["restorable"] is False and "_Line" in record["reason"] and record["fields"] == []
    assert load_sim_states(result.path) is None and "qpos" not in load_dataset(result.path).extras
    env = gym.make(LINE_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="cannot be restored"):
        restore(env, np.zeros(1), np.zeros(1), 0)


# ----------------------------------------------------------------------------------------------------------------
# Formats


def test_pickle_and_npz_are_lossless_twins(workdir: pathlib.Path, fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    folder = fixed_run[0]
    from_pickle = load_buffer(folder / PICKLE_NAME)
    from_npz, extras = load_npz(folder / NPZ_NAME, with_extras=True)
    _assert_same_buffer(from_pickle, from_npz)
    assert set(extras) == {"qpos", "qvel", "elapsed_steps"}
    # pkl -> npz -> pkl
    npz = convert(folder / PICKLE_NAME, workdir / "round" / "buffer.npz")
    pkl = convert(npz, workdir / "round" / "buffer.pkl")
    _assert_same_buffer(from_pickle, load_buffer(npz))
    _assert_same_buffer(from_pickle, load_buffer(pkl))
    with pytest.raises(FileExistsError):
        convert(npz, pkl)
    # A folder with only one of the two gains the other.
    lone = workdir / "lone"
    lone.mkdir()
    (lone / NPZ_NAME).write_bytes((folder / NPZ_NAME).read_bytes())
    convert(lone)
    _assert_same_buffer(from_pickle, load_buffer(lone / PICKLE_NAME))


def test_sb3_and_bcq_read_the_dataset_folder(fixed_run: tuple[pathlib.Path, _Recorder]) -> None:
    folder = fixed_run[0]
    env = gym.make(FIXED["env_id"])
    model = BCQ("MlpPolicy", env, replay_buffer=folder, policy_kwargs={"net_arch": SMALL}, seed=0)
    model.learn(3)
    ddpg = DDPG("MlpPolicy", env, buffer_size=1)
    ddpg.load_replay_buffer(folder / PICKLE_NAME)
    assert ddpg.replay_buffer.buffer_size == FIXED["steps"]


def test_atomic_folder_leaves_nothing_on_failure(tmp_path: pathlib.Path) -> None:
    with pytest.raises(RuntimeError), building(tmp_path / "out") as tmp:
        (tmp / "half").write_text("written")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_episode_statistics_leave_out_cut_episodes() -> None:
    rewards = np.array([1, 1, 1, 2, 2, 5, 5, 5], dtype=np.float32)
    dones = np.array([0, 0, 1, 0, 1, 0, 0, 0])
    result = episode_statistics(rewards, dones)
    assert result["returns"] == [3.0, 4.0] and result["lengths"] == [3, 2]
    assert result["excluded_transitions"] == 3 and result["std_return"] == pytest.approx(0.5)
    wrapped = episode_statistics(rewards, dones, first_episode_complete=False)
    assert wrapped["returns"] == [4.0] and wrapped["excluded_transitions"] == 6


# ----------------------------------------------------------------------------------------------------------------
# concurrent


def test_concurrent_learners_take_the_ddpgs_gradient_steps(workdir: pathlib.Path) -> None:
    assert "bcq" in offline_algorithms()
    out = workdir / "concurrent"
    result = run_concurrent(
        "Pendulum-v1",
        600,
        out,
        learners={"bcq": OfflineLearner(BCQ, "Pendulum-v1", seed=0, kwargs={"policy_kwargs": {"net_arch": SMALL}})},
        seed=0,
        eval_freq=200,
        n_eval_episodes=1,
        learning_starts=200,
        net_arch=SMALL,
        progress_bar=False,
    )
    assert result.model is not None
    # Episodes end at 200, 400, 600; training after the 2nd and 3rd (SB3: none until learning_starts).
    assert result.model._n_updates == result.learners["bcq"]._n_updates == 400
    for agent in ("behavioral", "bcq"):
        with np.load(out / agent / "evaluations.npz") as evaluations:
            np.testing.assert_array_equal(evaluations["timesteps"], [200, 400, 600])
            assert evaluations["results"].shape == (3, 1)
        assert (out / agent / "model.zip").is_file()
    data = load_dataset(out / "dataset")
    assert data.provenance["size"] == 600 and data.provenance["kind"] == "concurrent"
    assert data.provenance["noise"]["std"] == 0.1 and data.sim_states is not None
    assert json.loads((out / "run.json").read_text())["agents"] == ["behavioral", "bcq"]
    assert not out.with_name(out.name + ".partial").exists()


def test_interrupted_concurrent_run_resumes_with_its_learners(workdir: pathlib.Path) -> None:
    out = workdir / "concurrent-resumed"
    settings = {
        "learners": {"bcq": OfflineLearner(BCQ, "Pendulum-v1", seed=0, kwargs={"policy_kwargs": {"net_arch": SMALL}})},
        "eval_freq": 200,
        "n_eval_episodes": 1,
        "learning_starts": 200,
        "net_arch": SMALL,
        "checkpoint_freq": 200,
        "progress_bar": False,
    }
    with pytest.raises(KeyboardInterrupt):
        run_concurrent("Pendulum-v1", 600, out, callback=_Interrupt(450), **settings)
    checkpoint = out.with_name(out.name + ".partial") / "checkpoint"
    assert json.loads((checkpoint / "state.json").read_text())["num_timesteps"] == 400
    assert (checkpoint / "learner_bcq.zip").is_file() and not out.exists()
    result = run_concurrent("Pendulum-v1", 600, out, **settings)
    # The learner came back from the checkpoint with its 200 updates and took the last episode's 200.
    assert result.learners["bcq"]._n_updates == result.model._n_updates == 400
    with np.load(out / "bcq" / "evaluations.npz") as evaluations:
        np.testing.assert_array_equal(evaluations["timesteps"], [200, 400, 600])
    assert load_provenance(out / "dataset")["behavioral"]["resumed_at"] == [400]


def test_experts_keep_the_best_seeds(workdir: pathlib.Path) -> None:
    out = workdir / "experts-pendulum"
    common = {"learning_starts": 100, "net_arch": [8], "n_eval_episodes": 1, "progress_bar": False}
    result = train_experts("Pendulum-v1", 200, out, n_seeds=3, keep=2, first_seed=7, **common)
    returns = [entry["mean_return"] for entry in result.ranking]
    assert returns == sorted(returns, reverse=True) and [p.name for p in result.kept] == [
        entry["path"] for entry in result.ranking[:2]
    ]
    index = json.loads((out / "experts.json").read_text())
    assert index["kept"] == [p.name for p in result.kept] and {e["seed"] for e in index["ranking"]} == {7, 8, 9}
    # The best kept expert is what a folder means to the collectors.
    data = make_imitation(out, 20, workdir / "imitation-best", progress_bar=False)
    assert data.provenance["behavioral"]["path"] == str(result.kept[0])
    with pytest.raises(FileExistsError):
        train_experts("Pendulum-v1", 200, out, n_seeds=3, keep=2, first_seed=7, **common)
    # An interrupted selection (no experts.json yet) reuses the seeds already trained.
    stamps = {path.name: path.stat().st_mtime_ns for path in out.glob("seed_*.zip")}
    (out / "experts.json").unlink()
    again = train_experts("Pendulum-v1", 200, out, n_seeds=3, keep=2, first_seed=7, **common)
    assert again.ranking == result.ranking
    assert stamps == {path.name: path.stat().st_mtime_ns for path in out.glob("seed_*.zip")}


# ----------------------------------------------------------------------------------------------------------------
# Keeping the best checkpoint (keep_best)

KEEP_BEST = {
    "seed": 1,
    "learning_starts": 100,
    "net_arch": SMALL,
    "n_eval_episodes": 2,
    "progress_bar": False,
    "keep_best": True,
    "eval_freq": 100,
}


class _Snapshots(BaseCallback):
    """The policy's parameters at every ``every`` env steps, as the evaluations see them, and at the end."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every
        self.params: dict[int, dict[str, th.Tensor]] = {}

    def _copy(self) -> dict[str, th.Tensor]:
        return {name: value.detach().clone() for name, value in self.model.policy.state_dict().items()}

    def _on_step(self) -> bool:
        if self.model.num_timesteps % self.every == 0:
            self.params[int(self.model.num_timesteps)] = self._copy()
        return True

    def _on_training_end(self) -> None:
        self.params[-1] = self._copy()


def _policy_params(path: pathlib.Path) -> dict[str, th.Tensor]:
    return DDPG.load(path, buffer_size=1).policy.state_dict()


def _same_params(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> bool:
    return a.keys() == b.keys() and all(th.equal(a[name], b[name]) for name in a)


def _without_file(record: dict) -> dict:
    return {key: value for key, value in record.items() if key not in ("file", "sha256")}


@pytest.fixture(scope="module")
def best_run(workdir: pathlib.Path) -> pathlib.Path:
    """An uninterrupted keep_best run, checkpointed: evaluations at 100, 200, 300 and the final model's at 400."""
    out = workdir / "best" / "uninterrupted.zip"
    train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, **KEEP_BEST)
    return out


# Scripted scores, so that the kept model is not the final one: 300 scores best, 200 ties 100 (the earlier stays),
# the final model scores below 300.
SCRIPTED_SCORES = {100: -900.0, 200: -900.0, 300: -500.0, 400: -700.0}


def _scripted(kill_at: int | None = None):
    """``evaluate`` with the mean return of ``SCRIPTED_SCORES``, killing the run at the evaluation of ``kill_at``."""

    def scripted(model, env, n_eval_episodes, seed):
        if kill_at is not None and model.num_timesteps >= kill_at:
            raise KeyboardInterrupt("simulated kill")
        result = evaluate(model, env, n_eval_episodes, seed)
        return {**result, "mean_return": SCRIPTED_SCORES[int(model.num_timesteps)]}

    return scripted


@pytest.fixture(scope="module")
def scripted_run(workdir: pathlib.Path) -> tuple[pathlib.Path, BehavioralResult, _Snapshots]:
    snapshots = _Snapshots(100)
    out = workdir / "best" / "scripted.zip"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(training, "evaluate", _scripted())
        result = train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, callback=snapshots, **KEEP_BEST)
    return out, result, snapshots


def test_keep_best_saves_the_best_evaluated_model(
    scripted_run: tuple[pathlib.Path, BehavioralResult, _Snapshots],
) -> None:
    out, result, snapshots = scripted_run
    record = json.loads(out.with_suffix(".json").read_text())
    selection = record["selection"]
    assert selection["kind"] == "best of periodic evaluations" and selection["eval_freq"] == 100
    assert selection["step"] == 300 and selection["mean_return"] == -500.0
    assert record["evaluation"]["mean_return"] == -500.0
    history = [(entry["step"], entry["mean_return"]) for entry in selection["evaluations"]]
    assert history == sorted(SCRIPTED_SCORES.items())
    assert selection["final"]["step"] == 400 and selection["final"]["mean_return"] == -700.0
    assert record["steps"] == 400 and record["settings"]["keep_best"] is True and record["settings"]["eval_freq"] == 100
    # The saved model is the model of step 300 (trained once more by the end), its provenance inside it too.
    saved = _policy_params(out)
    assert _same_params(saved, snapshots.params[300]) and not _same_params(saved, snapshots.params[-1])
    assert _same_params(result.model.policy.state_dict(), saved)
    assert DDPG.load(out, buffer_size=1).behavioral_provenance == _without_file(record)
    assert result.selection == selection and result.evaluation["mean_return"] == -500.0
    assert not out.with_name(out.name + ".partial").exists()
    # The returns recorded are step 300's real ones (only their mean is scripted): the saved model replays them.
    again = evaluate(DDPG.load(out, buffer_size=1), make_eval_env("Pendulum-v1"), 2, 1 + 100)
    assert again["returns"] == record["evaluation"]["returns"]


def test_keep_best_record_and_kept_model(best_run: pathlib.Path, pendulum_expert: pathlib.Path) -> None:
    record = json.loads(best_run.with_suffix(".json").read_text())
    selection = record["selection"]
    history = selection["evaluations"]
    assert [entry["step"] for entry in history] == [100, 200, 300, 400]
    best = max(history, key=lambda entry: entry["mean_return"])  # the first of equals, as the run keeps
    assert selection["step"] == best["step"] and selection["mean_return"] == best["mean_return"]
    assert history[-1]["mean_return"] == selection["final"]["mean_return"]
    # Scores compare: re-evaluating the saved model as the run did gives its recorded evaluation.
    again = evaluate(DDPG.load(best_run, buffer_size=1), make_eval_env("Pendulum-v1"), 2, 1 + 100)
    assert again == {key: record["evaluation"][key] for key in again}
    assert not best_run.with_name(best_run.name + ".partial").exists()


def test_keep_best_off_changes_nothing(workdir: pathlib.Path, best_run: pathlib.Path) -> None:
    settings = {key: value for key, value in KEEP_BEST.items() if key not in ("keep_best", "eval_freq")}
    out = workdir / "best" / "final.zip"
    result = train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, **settings)
    record = json.loads(out.with_suffix(".json").read_text())
    kept = json.loads(best_run.with_suffix(".json").read_text())
    assert record["selection"] == {"kind": "final", "step": 400} == result.selection
    assert set(kept) == set(record) and set(kept["settings"]) - set(record["settings"]) == {
        "keep_best",
        "eval_freq",
        "n_eval_episodes",
    }
    # The evaluations do not change the training: the final model is the keep_best run's final model.
    final = {key: value for key, value in kept["selection"]["final"].items() if key != "step"}
    assert record["evaluation"] == final
    assert sorted(path.name for path in out.parent.glob("final*")) == ["final.json", "final.zip"]


def test_keep_best_survives_an_interruption(workdir: pathlib.Path, best_run: pathlib.Path) -> None:
    out = workdir / "best" / "interrupted.zip"
    with pytest.raises(KeyboardInterrupt):
        train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, callback=_Interrupt(250), **KEEP_BEST)
    checkpoint = out.with_name(out.name + ".partial") / "checkpoint"
    state = json.loads((checkpoint / "state.json").read_text())
    assert state["num_timesteps"] == 200 and (checkpoint / "best_model.zip").is_file()
    assert [entry["step"] for entry in state["extra"]["history"]] == [100, 200]
    with pytest.raises(ValueError, match="eval_freq"):
        train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, **{**KEEP_BEST, "eval_freq": 50})
    train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, **KEEP_BEST)
    record = json.loads(out.with_suffix(".json").read_text())
    uninterrupted = json.loads(best_run.with_suffix(".json").read_text())
    history = record["selection"]["evaluations"]
    # The evaluations up to the checkpoint are the uninterrupted run's, the later ones made once, after resuming.
    assert history[:2] == uninterrupted["selection"]["evaluations"][:2] and record["resumed_at"] == [200]
    assert [entry["step"] for entry in history] == [100, 200, 300, 400]
    best = max(history, key=lambda entry: entry["mean_return"])
    assert record["selection"]["step"] == best["step"] and record["evaluation"]["mean_return"] == best["mean_return"]
    again = evaluate(DDPG.load(out, buffer_size=1), make_eval_env("Pendulum-v1"), 2, 1 + 100)
    assert again["mean_return"] == record["evaluation"]["mean_return"]


def test_keep_best_resumed_after_training_is_the_uninterrupted_run(
    workdir: pathlib.Path,
    scripted_run: tuple[pathlib.Path, BehavioralResult, _Snapshots],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Killed during the final evaluation: the resumed run trains no more, reads the kept model (step 300's) and
    # the evaluations from the last checkpoint, and saves what the uninterrupted run saved.
    out = workdir / "best" / "killed-at-the-end.zip"
    monkeypatch.setattr(training, "evaluate", _scripted(kill_at=400))
    with pytest.raises(KeyboardInterrupt):
        train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, **KEEP_BEST)
    checkpoint = out.with_name(out.name + ".partial") / "checkpoint"
    assert json.loads((checkpoint / "state.json").read_text())["extra"]["best_step"] == 300
    monkeypatch.setattr(training, "evaluate", _scripted())
    train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=100, **KEEP_BEST)
    record = json.loads(out.with_suffix(".json").read_text())
    uninterrupted = json.loads(scripted_run[0].with_suffix(".json").read_text())
    assert record["resumed_at"] == [400] and record["selection"] == uninterrupted["selection"]
    assert record["evaluation"] == uninterrupted["evaluation"]
    assert _same_params(_policy_params(out), scripted_run[2].params[300])


def test_experts_ranked_by_their_kept_models(workdir: pathlib.Path) -> None:
    out = workdir / "experts-kept"
    common = {"learning_starts": 100, "net_arch": [8], "n_eval_episodes": 1, "progress_bar": False}
    result = train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, keep_best=True, eval_freq=100, **common)
    index = json.loads((out / "experts.json").read_text())
    assert index["keep_best"] is True and index["eval_freq"] == 100 and "every 100 env steps" in index["selection"]
    for entry in result.ranking:
        record = json.loads((out / entry["path"]).with_suffix(".json").read_text())
        assert record["selection"]["kind"] == "best of periodic evaluations"
        assert entry["mean_return"] == record["selection"]["mean_return"] == record["evaluation"]["mean_return"]
        assert entry["step"] == record["selection"]["step"]
    # A folder of experts chosen otherwise is not mixed with these.
    (out / "experts.json").unlink()
    with pytest.raises(ValueError, match="another selection"):
        train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, **common)
    with pytest.raises(ValueError, match="every 100 steps, not the best of evaluations every 50"):
        train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, keep_best=True, eval_freq=50, **common)
    again = train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, keep_best=True, eval_freq=100, **common)
    assert again.ranking == result.ranking


# ----------------------------------------------------------------------------------------------------------------
# TD3 experts (algo="td3"): a stated deviation for scales whose DDPG experts stay weak


def test_expert_td3_has_the_td3_papers_settings() -> None:
    model = make_expert_td3("Hopper-v5", seed=3)
    assert type(model) is TD3
    assert (model.policy_delay, model.target_policy_noise, model.target_noise_clip) == (2, 0.2, 0.5)
    assert (model.learning_rate, model.batch_size, model.tau, model.gamma) == (1e-3, 100, 0.005, 0.99)
    assert model.train_freq.frequency == 1 and model.train_freq.unit.value == "episode" and model.gradient_steps == -1
    assert model.learning_starts == paper_learning_starts("Hopper-v5") == 1000
    sizes = [layer.out_features for layer in model.actor.mu if isinstance(layer, th.nn.Linear)]
    assert sizes == [400, 300, 3]
    assert [layer.out_features for layer in model.critic.qf0 if isinstance(layer, th.nn.Linear)] == [400, 300, 1]
    noise = model.action_noise
    assert noise.std == 0.1 and noise.warmup_steps == 1000
    assert make_expert_td3("Hopper-v5", learning_starts=50).learning_starts == 50


def test_a_td3_expert_is_saved_loaded_and_resumed_as_td3(workdir: pathlib.Path) -> None:
    settings = {"seed": 2, "learning_starts": 100, "net_arch": [8], "n_eval_episodes": 1, "progress_bar": False}
    out = workdir / "td3" / "expert.zip"
    with pytest.raises(KeyboardInterrupt):
        train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=200, callback=_Interrupt(250), algo="td3", **settings)
    state = json.loads((out.with_name(out.name + ".partial") / "checkpoint" / "state.json").read_text())
    assert state["config"]["algo"] == "td3" and "paper" not in state["config"]
    with pytest.raises(ValueError, match="algo"):  # a DDPG run does not resume the TD3's checkpoint
        train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=200, **settings)
    result = train_behavioral("Pendulum-v1", 400, out, checkpoint_freq=200, algo="td3", **settings)
    assert type(result.model) is TD3 and result.model.policy_delay == 2
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["algo"] == "stable_baselines3.td3.td3.TD3" and record["resumed_at"] == [200]
    model, env_id, provenance, _ = load_expert(out)
    assert type(model) is TD3 and env_id == "Pendulum-v1" and provenance["settings"]["algo"] == "td3"
    # The collectors act with it as with a DDPG expert.
    noisy = make_noisy_expert(out, 30, workdir / "td3" / "noisy", seed=0, progress_bar=False)
    assert noisy.provenance["behavioral"]["algo"] == record["algo"]
    with pytest.raises(ValueError, match="stock DDPG"):
        train_behavioral("Pendulum-v1", 400, workdir / "td3" / "stock.zip", paper=False, algo="td3", **settings)
    with pytest.raises(ValueError, match="unknown behavioural algorithm 'sac'"):
        train_behavioral("Pendulum-v1", 400, workdir / "td3" / "sac.zip", algo="sac", **settings)


def test_experts_of_another_algorithm_are_not_ranked_together(workdir: pathlib.Path) -> None:
    out = workdir / "experts-td3"
    common = {"learning_starts": 100, "net_arch": [8], "n_eval_episodes": 1, "progress_bar": False}
    result = train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, algo="td3", **common)
    index = json.loads((out / "experts.json").read_text())
    assert index["algo"] == "td3" and all(type(load_expert(path)[0]) is TD3 for path in result.kept)
    (out / "experts.json").unlink()
    with pytest.raises(ValueError, match="trained with td3, not ddpg"):
        train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, **common)
    assert train_experts("Pendulum-v1", 200, out, n_seeds=2, keep=1, algo="td3", **common).ranking == result.ranking


# ----------------------------------------------------------------------------------------------------------------
# Bad input


def test_bad_input_is_refused_before_anything_is_written(tmp_path: pathlib.Path, pendulum_expert: pathlib.Path) -> None:
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="unknown env id"):
        make_random("NoSuchEnv-v0", 10, out)
    with pytest.raises(ValueError, match="Box"):
        make_random("CartPole-v1", 10, out)
    for size in (0, -3, 2.5):
        with pytest.raises(ValueError, match="positive integer"):
            make_random("Pendulum-v1", size, out)
    for prob in (-0.1, 1.5):
        with pytest.raises(ValueError, match="probability"):
            make_noisy_expert(pendulum_expert, 10, out, random_action_prob=prob)
    with pytest.raises(ValueError, match="trained on Pendulum-v1"):
        make_imitation(pendulum_expert, 10, out, env_id="InvertedPendulum-v5")
    unrecorded = make_behavioral_ddpg("Pendulum-v1", buffer_size=10)
    with pytest.raises(ValueError, match="observation space"):
        make_imitation(unrecorded, 10, out, env_id="MountainCarContinuous-v0")
    with pytest.raises(ValueError, match="pass env_id"):
        make_imitation(unrecorded, 10, out)
    with pytest.raises(ValueError, match="learners"):
        run_concurrent("Pendulum-v1", 10, out, learners=["nope"])
    assert list(tmp_path.iterdir()) == []
    make_random("Pendulum-v1", 10, out, progress_bar=False)
    with pytest.raises(FileExistsError, match="overwrite"):
        make_random("Pendulum-v1", 20, out, progress_bar=False)
    make_random("Pendulum-v1", 20, out, overwrite=True, progress_bar=False)
    assert load_provenance(out)["size"] == 20
    assert sorted(path.name for path in tmp_path.iterdir()) == ["out"]


# ----------------------------------------------------------------------------------------------------------------
# Command line


def test_cli_random_info_and_convert(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pendulum-random"
    assert main(["random", "--env", "Pendulum-v1", "--size", "3e2", "--out", str(out), "--no-progress"]) == 0
    assert "300 transitions" in capsys.readouterr().out
    assert main(["info", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["size"] == 300
    assert main(["convert", str(out / NPZ_NAME), str(tmp_path / "copy.pkl")]) == 0
    _assert_same_buffer(load_buffer(out), load_buffer(tmp_path / "copy.pkl"))
    with pytest.raises(SystemExit) as exit_info:
        main(["random", "--env", "Pendulum-v1", "--size", "300", "--out", str(out), "--no-progress"])
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["random", "--env", "Pendulum-v1", "--size", "0", "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2


def test_cli_behavioral_then_noisy_expert(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    expert = tmp_path / "experts" / "pendulum.zip"
    common = ["--no-progress", "--num-threads", "1"]
    argv = ["behavioral", "--env", "Pendulum-v1", "--steps", "200", "--seed", "2", "--out", str(expert)]
    assert main([*argv, "--learning-starts", "100", "--net-arch", "8", "--n-eval-episodes", "1", *common]) == 0
    assert "evaluation return" in capsys.readouterr().out and expert.is_file()
    noisy = tmp_path / "noisy"
    argv = ["noisy-expert", "--expert", str(expert), "--size", "50", "--random-prob", "1", "--out", str(noisy)]
    assert main([*argv, *common]) == 0
    provenance = load_provenance(noisy)
    assert provenance["env_id"] == "Pendulum-v1" and provenance["noise"]["random_actions_taken"] == 50


def test_cli_behavioral_keeps_the_best_checkpoint(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    expert = tmp_path / "best.zip"
    argv = ["behavioral", "--env", "Pendulum-v1", "--steps", "200", "--out", str(expert), "--eval-freq", "100"]
    common = ["--learning-starts", "100", "--net-arch", "8", "--n-eval-episodes", "1", "--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, *common])
    assert exit_info.value.code == 2 and "pass --keep-best" in capsys.readouterr().err and not expert.exists()
    assert main([*argv, "--keep-best", *common, "--num-threads", "1"]) == 0
    assert "kept step" in capsys.readouterr().out
    selection = json.loads(expert.with_suffix(".json").read_text())["selection"]
    assert selection["eval_freq"] == 100 and [entry["step"] for entry in selection["evaluations"]] == [100, 200]


def test_cli_behavioral_trains_a_td3_expert(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "experts"
    argv = ["behavioral", "--env", "Pendulum-v1", "--steps", "200", "--n-seeds", "2", "--keep", "1", "--out", str(out)]
    common = ["--learning-starts", "100", "--net-arch", "8", "--n-eval-episodes", "1", "--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, *common, "--algo", "sac"])
    assert exit_info.value.code == 2 and "invalid choice: 'sac'" in capsys.readouterr().err
    assert main([*argv, *common, "--algo", "td3", "--num-threads", "1"]) == 0
    assert json.loads((out / "experts.json").read_text())["algo"] == "td3"
    assert all(type(load_expert(path)[0]) is TD3 for path in out.glob("seed_*.zip"))
    assert json.loads((out / "seed_0.json").read_text())["settings"]["algo"] == "td3"


def test_cli_fixed_and_concurrent(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fixed"
    argv = ["fixed", "--env", "InvertedPendulum-v5", "--steps", "150", "--learning-starts", "50", "--out", str(out)]
    assert main([*argv, "--net-arch", "8", "--no-progress", "--num-threads", "1"]) == 0
    assert "150 transitions" in capsys.readouterr().out
    assert load_provenance(out)["noise"]["std"] == 0.5 and (out / "behavioral_model.zip").is_file()
    for bad in (["--learners", "nope"], ["--steps", "-5"], ["--noise-std", "-1"]):
        argv = ["concurrent", "--env", "Pendulum-v1", "--steps", "100", "--out", str(tmp_path / "c"), *bad]
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
    assert not (tmp_path / "c").exists()
    with pytest.raises(SystemExit):
        main(
            ["behavioral", "--env", "Pendulum-v1", "--steps", "10", "--n-seeds", "2", "--out", str(tmp_path / "e.zip")]
        )
    assert "experts folder" in capsys.readouterr().err


def test_cli_help_explains_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    assert {"behavioral", "fixed", "imitation", "noisy-expert", "random", "concurrent", "convert"} <= set(commands)
    for name, sub in commands.items():
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings or action.dest} has no help"
        with pytest.raises(SystemExit) as exit_info:
            main([name, "--help"])
        assert exit_info.value.code == 0
    assert "Loading a .pkl executes code" in " ".join(capsys.readouterr().out.split())


def test_datasets_verify_themselves(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "data"
    make_random("Pendulum-v1", 300, out, progress_bar=False)
    assert main(["verify", str(out)]) == 0
    report = capsys.readouterr().out
    assert "ok  replay_buffer.npz" in report and "every recorded file has its recorded SHA-256" in report
    # One byte of the pickle changed: load_dataset reads the .npz, but checks every recorded file first.
    damaged = tmp_path / "damaged"
    shutil.copytree(out, damaged)
    data = bytearray((damaged / PICKLE_NAME).read_bytes())
    data[-2] ^= 0x01
    (damaged / PICKLE_NAME).write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"'.*damaged' fails verification .*: replay_buffer\.pkl differs"):
        load_dataset(damaged)
    assert load_dataset(damaged, verify=False).provenance["size"] == 300
    with pytest.raises(SystemExit) as exit_info:
        main(["verify", str(damaged)])
    error = capsys.readouterr().err
    assert exit_info.value.code == 2 and "differs  replay_buffer.pkl" in error and "ok  replay_buffer.npz" in error
    (damaged / NPZ_NAME).unlink()
    with pytest.raises(DatasetError, match=r"replay_buffer\.pkl differs, replay_buffer\.npz missing"):
        load_dataset(damaged, allow_pickle=True)  # nothing is unpickled from a folder that fails verification
