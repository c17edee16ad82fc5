"""The paper's offline baselines: offline DDPG (and TD3, SAC), discretized DQN (Eq. 17-18), BC and VAE-BC."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from stable_baselines3 import TD3
from stable_baselines3.common import utils as sb3_utils
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_bcq.baselines import BC, VAEBC, DiscretizedDQN, OfflineDDPG, OfflineOffPolicyAlgorithm, OfflineSAC, OfflineTD3
from sb3_bcq.baselines.dqn_discretized.policies import QNetwork
from sb3_bcq.baselines.paper_ddpg import LateActionCritic
from sb3_bcq.common.buffers import DatasetError, save_npz
from sb3_bcq.common.vae import vae_loss
from tests.conftest import SMALL_NET, DumpedRows, copy_rows, fill_random_buffer, make_loss_diverge, vae_terms_by_hand

ALGORITHMS = [OfflineDDPG, OfflineTD3, OfflineSAC, DiscretizedDQN, BC, VAEBC]
SB3_ALGORITHMS = [OfflineDDPG, OfflineTD3, OfflineSAC]

# The losses each algorithm logs under train/.
LOGGED = {
    OfflineDDPG: ("critic_loss", "actor_loss"),
    OfflineTD3: ("critic_loss", "actor_loss"),
    OfflineSAC: ("critic_loss", "actor_loss", "ent_coef", "ent_coef_loss"),
    DiscretizedDQN: ("critic_loss", "q_mean"),
    BC: ("actor_loss",),
    VAEBC: ("vae_loss", "reconstruction_loss", "kl_loss"),
}

# Every optimizer each algorithm saves, by attribute path.
OPTIMIZERS = {
    OfflineDDPG: ("actor.optimizer", "critic.optimizer"),
    OfflineTD3: ("actor.optimizer", "critic.optimizer"),
    OfflineSAC: ("actor.optimizer", "critic.optimizer", "ent_coef_optimizer"),
    DiscretizedDQN: ("policy.optimizer",),
    BC: ("actor.optimizer",),
    VAEBC: ("vae.optimizer",),
}


def make(cls, buffer, env="Pendulum-v1", **kwargs):
    kwargs.setdefault("policy_kwargs", SMALL_NET)
    kwargs.setdefault("seed", 0)
    kwargs.setdefault("device", "cpu")  # the hand computations below build their tensors on the CPU
    return cls("MlpPolicy", env, replay_buffer=buffer, **kwargs)


def optimizer(model, path: str) -> th.optim.Optimizer:
    target = model
    for name in path.split("."):
        target = getattr(target, name)
    return target


class NoStepWrapper(gym.Wrapper):
    """An env that fails the test if training steps it, and counts resets."""

    resets = 0

    def step(self, action):
        raise AssertionError("offline training stepped the env")

    def reset(self, **kwargs):
        self.resets += 1
        return super().reset(**kwargs)


# --- paper defaults ------------------------------------------------------------------------------------------------


def _linear_sizes(module: th.nn.Module) -> list[int]:
    return [m.out_features for m in module.modules() if isinstance(m, th.nn.Linear)]


def test_paper_defaults(pendulum_buffer):
    for cls in ALGORITHMS:
        model = cls("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
        assert (model.learning_rate, model.batch_size) == (1e-3, 100), cls.__name__
        if cls not in (BC, VAEBC):
            assert (model.gamma, model.tau) == (0.99, 0.005), cls.__name__
    ddpg = OfflineDDPG("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
    assert _linear_sizes(ddpg.actor) == [400, 300, 1] and _linear_sizes(ddpg.critic) == [400, 300, 1]
    assert ddpg.policy_delay == 1 and ddpg.target_noise_clip == 0.0  # SB3's DDPG: no TD3 tricks, one critic
    # The paper's DDPG (Appendix D, Figure 7): the action joins the critic at its second layer (3 state inputs,
    # 400 + 1 inputs to the second), critic L2 1e-2, actor at 1e-4, critic at 1e-3.
    q_net = ddpg.critic.q_networks[0]
    assert isinstance(ddpg.critic, LateActionCritic) and ddpg.critic.n_critics == 1
    assert (q_net.state_layer[0].in_features, q_net.head[0].in_features) == (3, 401)
    assert ddpg.critic.optimizer.param_groups[0]["weight_decay"] == 1e-2
    assert ddpg.actor.optimizer.param_groups[0].get("weight_decay", 0.0) == 0.0
    ddpg.learn(1)
    lrs = ddpg.actor.optimizer.param_groups[0]["lr"], ddpg.critic.optimizer.param_groups[0]["lr"]
    assert lrs == (1e-4, 1e-3)
    stock = OfflineDDPG(
        "SB3MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer
    )  # SB3's network, one argument away
    assert not isinstance(stock.critic, LateActionCritic) and stock.critic.q_networks[0][0].in_features == 3 + 1
    assert _linear_sizes(OfflineSAC("MlpPolicy", "Pendulum-v1").actor.latent_pi) == [400, 300]
    dqn = DiscretizedDQN("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
    assert _linear_sizes(dqn.q_net) == [400, 300, 10 * 1]  # Figure 8: 10 · J outputs
    assert th.allclose(dqn.policy.bins, th.linspace(-1, 1, 10))
    bc = BC("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
    assert _linear_sizes(bc.actor) == [400, 300, 1] and isinstance(bc.actor.mu[-1], th.nn.Tanh)  # Figure 6
    vae_bc = VAEBC("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)
    assert vae_bc.policy.latent_dim == 2 and vae_bc.kl_weight == pytest.approx(1 / 2)
    assert vae_bc.policy.latent_clip == 0.5 and _linear_sizes(vae_bc.vae.decoder) == [400, 300, 1]
    assert vae_bc.vae.optimizer.param_groups[0]["weight_decay"] == 0.0


# --- offline semantics shared by every algorithm -------------------------------------------------------------------


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_learn_save_load_round_trip(cls, pendulum_buffer, tmp_path):
    env = NoStepWrapper(gym.make("Pendulum-v1"))
    before = {name: getattr(pendulum_buffer, name).copy() for name in ("observations", "actions", "rewards", "dones")}
    model = make(cls, pendulum_buffer, env=env, batch_size=32)
    model.learn(50)
    assert env.resets == 0 and model.num_timesteps == 50 and model._n_updates == 50
    assert model.replay_buffer is pendulum_buffer
    for name, values in before.items():
        assert np.array_equal(getattr(pendulum_buffer, name), values), name

    model.save(tmp_path / "model.zip")
    loaded = cls.load(tmp_path / "model.zip")  # no env, no dataset
    assert loaded.replay_buffer is None
    original, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert set(original) == set(restored) and all(th.equal(original[k], restored[k]) for k in original)
    for path in OPTIMIZERS[cls]:
        a, b = optimizer(model, path).state_dict()["state"], optimizer(loaded, path).state_dict()["state"]
        assert a and all(th.equal(a[i]["exp_avg"], b[i]["exp_avg"]) for i in a), path
    obs = np.stack([model.observation_space.sample() for _ in range(6)])
    actions = model.predict(obs, deterministic=True)[0]
    assert actions.shape == (6, 1) and np.all(np.abs(actions) <= 2.0)  # env units of Pendulum
    assert np.array_equal(actions, loaded.predict(obs, deterministic=True)[0])

    resumed = cls.load(tmp_path / "model.zip", replay_buffer=pendulum_buffer)
    resumed.learn(3, reset_num_timesteps=False)
    assert resumed.num_timesteps == 53 and resumed._n_updates == 53


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_callbacks_logger_and_progress_bar(cls, pendulum_buffer, tmp_path):
    model = make(cls, pendulum_buffer)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    calls = []

    class Recorder(BaseCallback):
        def _on_step(self):
            calls.append(self.model.num_timesteps)
            return self.model.num_timesteps < 15  # stop early: learn() must honour it

    evaluation = EvalCallback(gym.make("Pendulum-v1"), eval_freq=10, n_eval_episodes=1, log_path=str(tmp_path))
    model.learn(30, callback=[Recorder(), evaluation], log_interval=5, progress_bar=True)
    assert calls == list(range(1, 16))
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [10]
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in LOGGED[cls]:
        assert f"train/{key}" in header, key


def test_tensorboard_run_is_named_after_the_algorithm(pendulum_buffer, monkeypatch):
    names = []
    configure_logger = sb3_utils.configure_logger

    def recording(verbose=0, tensorboard_log=None, tb_log_name="", reset_num_timesteps=True):
        names.append(tb_log_name)
        return configure_logger(verbose, tensorboard_log, tb_log_name, reset_num_timesteps)

    monkeypatch.setattr(sb3_utils, "configure_logger", recording)
    for cls in ALGORITHMS:
        model = make(cls, pendulum_buffer, batch_size=16)
        model.learn(1)
        model.learn(1, tb_log_name="mine", reset_num_timesteps=False)
    assert names == [name for cls in ALGORITHMS for name in (cls.__name__, "mine")]


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_train_from_outside_on_a_growing_buffer(cls, pendulum_buffer):
    growing = ReplayBuffer(200, pendulum_buffer.observation_space, pendulum_buffer.action_space, device="cpu")
    copy_rows(pendulum_buffer, growing, range(20))
    model = make(cls, growing, batch_size=16)
    model.train(gradient_steps=2, batch_size=16)  # no learn(), no logger set
    # another agent adds to the buffer: the next train() sees the new rows
    copy_rows(pendulum_buffer, growing, range(20, 60))
    model.train(gradient_steps=1, batch_size=40)  # larger than the first 20 rows
    assert len(model._training_data(40)) == 60 and model._n_updates == 3


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_bad_input_rejected_as_bcq_does(cls, pendulum_buffer, pendulum_env):
    with pytest.raises(ValueError, match=r"continuous \(Box\) action space"):
        cls("MlpPolicy", "CartPole-v1")
    wide = ReplayBuffer(10, pendulum_env.observation_space, gym.spaces.Box(-1, 1, (2,)), device="cpu")
    with pytest.raises(DatasetError, match=r"actions have shape \(2,\) but the env's action space has shape \(1,\)"):
        cls("MlpPolicy", pendulum_env, replay_buffer=wide)
    with pytest.raises(ValueError, match="needs an env or a replay_buffer"):
        cls("MlpPolicy", None)
    with pytest.raises(ValueError, match="mean nothing offline"):
        make(cls, pendulum_buffer, learning_starts=10)
    with pytest.raises(ValueError, match="mean nothing offline"):
        make(cls, pendulum_buffer, action_noise=NormalActionNoise(np.zeros(1), np.ones(1)))

    empty = ReplayBuffer(10, pendulum_env.observation_space, pendulum_env.action_space, device="cpu")
    model = make(cls, empty, env=pendulum_env)  # may be filled later
    with pytest.raises(DatasetError, match="empty"):
        model.learn(1)
    with pytest.raises(DatasetError, match="no dataset"):
        make(cls, None).learn(1)
    with pytest.raises(DatasetError, match=r"batch_size=451 is larger than the dataset \(450 transitions\)"):
        make(cls, pendulum_buffer, batch_size=451).learn(1)
    broken = copy.deepcopy(pendulum_buffer)
    broken.rewards[3] = np.nan
    with pytest.raises(DatasetError, match="rewards hold 1 non-finite"):
        make(cls, broken)


@pytest.mark.parametrize("cls", ALGORITHMS)
def test_no_env_takes_spaces_from_a_dataset_folder(cls, pendulum_buffer, tmp_path):
    save_npz(pendulum_buffer, tmp_path / "data" / "replay_buffer.npz")
    model = make(cls, tmp_path / "data", env=None, batch_size=16)
    assert model.observation_space == pendulum_buffer.observation_space and model.env is None
    assert model.dataset_path == str(tmp_path / "data")
    model.learn(2)
    assert model.num_timesteps == 2


@pytest.mark.parametrize("cls", [OfflineDDPG, DiscretizedDQN])
def test_non_finite_loss_stops_training(cls, pendulum_buffer):
    pendulum_buffer.rewards[:] = 3e38  # finite, but its square is not
    model = make(cls, pendulum_buffer)
    with pytest.raises(FloatingPointError, match=rf"^{cls.__name__}: .*critic_loss.*non-finite.* gradient step 1\b"):
        model.learn(5)


@pytest.mark.parametrize(
    ("cls", "loss_method", "name"),
    [(BC, "bc_loss", "actor_loss"), (VAEBC, "vae_loss", "vae_loss"), (DiscretizedDQN, "dqn_loss", "critic_loss")],
)
def test_a_non_finite_loss_is_named_by_its_logger_key(cls, loss_method, name, pendulum_buffer):
    """The error names the algorithm and the loss as train/ logs it, so that the user knows which update diverged."""
    model = make(cls, pendulum_buffer)
    make_loss_diverge(model, loss_method)
    with pytest.raises(
        FloatingPointError, match=rf"^{cls.__name__}: {name} became non-finite \(nan\) at gradient step 1;"
    ):
        model.learn(3)


# --- offline DDPG, TD3, SAC: SB3's own update on the dataset ---------------------------------------------------------


def with_terminals(buffer: ReplayBuffer) -> ReplayBuffer:
    """Pendulum never terminates: mark every third row as a real terminal so that Eq. 12's cut is exercised."""
    buffer.dones[::3] = 1.0
    buffer.timeouts[::3] = 0.0
    return buffer


def replayed_batch(model, batch_size: int) -> ReplayBufferSamples:
    """The mini-batch the next train() call will draw (the sampler's generator is rewound)."""
    dataset = model._training_data(batch_size)
    state = model._dataset_generator.get_state()
    data = dataset.sample(batch_size)
    model._dataset_generator.set_state(state)
    return data


def test_offline_ddpg_losses_match_hand_computation(pendulum_buffer):
    model = make(OfflineDDPG, with_terminals(pendulum_buffer))
    data = replayed_batch(model, 64)
    assert 0 < data.dones.sum() < 64
    with th.no_grad():
        next_q = model.critic_target(data.next_observations, model.actor_target(data.next_observations))[0]
        target = data.rewards + (1 - data.dones) * 0.99 * next_q  # Eq. 12
        expected_critic = F.mse_loss(model.critic(data.observations, data.actions)[0], target).item()
    actor_before = copy.deepcopy(model.actor)
    model.train(1, 64)
    with th.no_grad():  # SB3 scores the actor with the critic it has just updated
        expected_actor = -model.critic.q1_forward(data.observations, actor_before(data.observations)).mean().item()
    logged = model.logger.name_to_value
    assert logged["train/critic_loss"] == pytest.approx(expected_critic, rel=1e-5)
    assert logged["train/actor_loss"] == pytest.approx(expected_actor, rel=1e-5)


def test_offline_td3_critic_loss_matches_hand_computation(pendulum_buffer):
    model = make(OfflineTD3, with_terminals(pendulum_buffer))
    data = replayed_batch(model, 64)
    th.manual_seed(11)
    with th.no_grad():
        noise = data.actions.clone().normal_(0, 0.2).clamp(-0.5, 0.5)
        next_actions = (model.actor_target(data.next_observations) + noise).clamp(-1, 1)
        next_q = th.min(*model.critic_target(data.next_observations, next_actions))
        target = data.rewards + (1 - data.dones) * 0.99 * next_q
        expected = sum(F.mse_loss(q, target) for q in model.critic(data.observations, data.actions)).item()
    th.manual_seed(11)
    model.train(1, 64)
    assert model.logger.name_to_value["train/critic_loss"] == pytest.approx(expected, rel=1e-5)
    assert "train/actor_loss" not in model.logger.name_to_value  # policy_delay=2: no actor step yet


def test_sb3_train_restores_the_buffer_when_it_raises(pendulum_buffer, monkeypatch):
    model = make(OfflineTD3, pendulum_buffer)

    def failing_train(self, gradient_steps, batch_size=100):
        assert not isinstance(self.replay_buffer, ReplayBuffer)  # SB3 samples the tensor dataset, not the buffer
        raise RuntimeError("boom")

    monkeypatch.setattr(TD3, "train", failing_train)
    with pytest.raises(RuntimeError, match="boom"):
        model.learn(1)
    assert model.replay_buffer is pendulum_buffer


def test_non_finite_parameters_stop_sb3_training(pendulum_buffer, monkeypatch):
    model = make(OfflineTD3, pendulum_buffer)
    original = TD3.train

    def corrupting_train(self, gradient_steps, batch_size=100):
        original(self, gradient_steps, batch_size)  # finite losses are logged ...
        with th.no_grad():
            self.actor.mu[0].weight[0, 0] = np.nan  # ... but a parameter is left non-finite

    monkeypatch.setattr(TD3, "train", corrupting_train)
    bad = r"parameters actor\.mu\.0\.weight became non-finite in gradient step 1;"
    with pytest.raises(FloatingPointError, match=bad):
        model.learn(3)


def test_actor_learning_rate_of_the_papers_ddpg(pendulum_buffer):
    model = make(OfflineDDPG, pendulum_buffer, actor_learning_rate=3e-4)  # replaces the paper policy's 1e-4
    dumps = DumpedRows()
    model.set_logger(Logger(folder=None, output_formats=[dumps]))
    model.learn(2)
    assert model.actor.optimizer.param_groups[0]["lr"] == 3e-4
    assert model.critic.optimizer.param_groups[0]["lr"] == 1e-3
    assert dumps.rows[-1]["train/actor_learning_rate"] == 3e-4
    with pytest.raises(ValueError, match="given twice"):
        make(OfflineDDPG, pendulum_buffer, actor_learning_rate=3e-4, policy_kwargs={"actor_learning_rate": 1e-4})


def test_offline_sac_without_env_and_vec_normalize_refused(pendulum_buffer):
    model = make(OfflineSAC, pendulum_buffer, env=None)
    assert model.target_entropy == -1.0  # "auto": minus the action dimension, read from the dataset's space
    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    with pytest.raises(ValueError, match="VecNormalize"):
        make(OfflineDDPG, pendulum_buffer, env=env).learn(1)


def test_any_sb3_off_policy_algorithm_through_the_mixin(pendulum_buffer):
    class OfflineTD3ByHand(OfflineOffPolicyAlgorithm, TD3):
        pass

    env = NoStepWrapper(gym.make("Pendulum-v1"))
    model = OfflineTD3ByHand("MlpPolicy", env, policy_kwargs=SMALL_NET, batch_size=32, seed=0, device="cpu")
    assert model.replay_buffer is None  # no 1M-row buffer allocated
    model.set_dataset(pendulum_buffer)
    model.learn(4)
    assert model.num_timesteps == 4 and env.resets == 0


# --- discretized DQN: the bins, Eq. 17-18, acting ---------------------------------------------------------------------

DQN_ACTION_SPACE = gym.spaces.Box(np.array([-1.0, -2.0, 0.0]), np.array([1.0, 2.0, 4.0]), dtype=np.float32)


@pytest.fixture
def dqn() -> DiscretizedDQN:
    """A DQN on a 3-dimensional action space (J = 3, so that 1/J differs from 1/n_bins), built from a dataset."""
    obs_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
    buffer = ReplayBuffer(40, obs_space, DQN_ACTION_SPACE, device="cpu")
    rng = np.random.default_rng(0)
    for _ in range(40):
        obs, next_obs = rng.uniform(-1, 1, (2, 1, 4)).astype(np.float32)
        action = rng.uniform(-1, 1, (1, 3)).astype(np.float32)
        buffer.add(obs, next_obs, action, rng.normal(size=1), np.zeros(1), [{"TimeLimit.truncated": False}])
    return DiscretizedDQN(
        "MlpPolicy", None, replay_buffer=buffer, policy_kwargs=SMALL_NET, batch_size=8, seed=0, device="cpu"
    )


def set_constant(net: QNetwork, values: list[list[float]]) -> None:
    """Make Q(s, ·) the same (J, n_bins) table for every state: zero last-layer weights, the table as bias."""
    last = net.net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.tensor(values).flatten())


def test_bins_and_nearest_bin_mapping(dqn):
    bins = dqn.policy.bins
    assert bins[0] == -1.0 and bins[-1] == 1.0 and bins[5] == pytest.approx(1 / 9)
    actions = th.tensor([[-1.0, 1.0, 0.05], [-0.05, 0.9, 0.88], [-0.95, 0.3, -0.45]])
    expected = [[0, 9, 5], [4, 9, 8], [0, 6, 2]]  # e.g. 0.88: 0.102 from 7/9, 0.12 from 1
    assert dqn.policy.bin_index(actions).tolist() == expected


def test_eq17_target_and_eq18_loss_by_hand(dqn):
    gamma = 0.99
    online = [[10.0 * j + k for k in range(10)] for j in range(3)]  # Q_θ(s, b_k)_j = 10 j + k
    target_table = [
        [0.1 * k for k in range(10)],  # max 0.9
        [-1.0 * k for k in range(10)],  # max 0
        [2.0] * 9 + [5.0],  # max 5
    ]
    set_constant(dqn.q_net, online)
    set_constant(dqn.q_net_target, target_table)
    data = ReplayBufferSamples(
        observations=th.randn(4, 4),
        actions=th.tensor([[-1.0, 1.0, 0.05], [-0.05, 0.9, 0.88], [-0.95, 0.3, -0.45], [1.0, -1.0, 0.0]]),
        next_observations=th.randn(4, 4),
        dones=th.tensor([[0.0], [1.0], [0.0], [0.0]]),
        rewards=th.tensor([[1.0], [-1.0], [0.5], [2.0]]),
    )
    greedy_mean = (0.9 + 0.0 + 5.0) / 3  # (1/J) Σ_j max_b Q_θ'(s', b)_j, J = 3 (not n_bins = 10)
    y = [1.0 + gamma * greedy_mean, -1.0, 0.5 + gamma * greedy_mean, 2.0 + gamma * greedy_mean]
    assert dqn.target(data).squeeze(1).tolist() == pytest.approx(y, rel=1e-6)
    # Values that differ between states: each row bootstraps from its own next state, one row at a time by hand.
    table_net = copy.deepcopy(dqn.q_net_target)
    with th.no_grad():
        dqn.q_net_target.net[-1].weight.normal_()
        rows = [dqn.q_net_target(data.next_observations[i : i + 1])[0].max(dim=-1).values.mean() for i in range(4)]
    per_row = th.stack(rows)
    assert per_row.std() > 0.1
    expected_y = data.rewards[:, 0] + (1 - data.dones[:, 0]) * gamma * per_row
    assert th.allclose(dqn.target(data).squeeze(1), expected_y, atol=1e-6)
    dqn.q_net_target.load_state_dict(table_net.state_dict())
    # the nearest bins of each row (first three from the mapping test; 0.0 maps to 4, the lower of the two nearest)
    taken = [[0, 19, 25], [4, 19, 28], [0, 16, 22], [9, 10, 24]]
    expected = sum(sum((y[i] - q) ** 2 for q in taken[i]) for i in range(4)) / 4  # Σ over sub-actions, batch mean
    loss, values = dqn.dqn_loss(data)
    assert values.tolist() == taken
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    q = dqn.policy.q_value(data.observations, data.actions).squeeze(1)
    assert q.tolist() == pytest.approx([np.mean(row) for row in taken])


def test_dqn_acts_by_argmax_per_dimension_in_env_units(dqn):
    table = [[0.0] * 10 for _ in range(3)]
    table[0][3], table[1][9], table[2][0] = 1.0, 1.0, 1.0  # greedy bins -1/3, 1, -1
    set_constant(dqn.q_net, table)
    actions, _ = dqn.predict(np.zeros((2, 4), dtype=np.float32), deterministic=True)
    # unscaled: low + (b + 1) / 2 · (high - low)
    assert actions.ravel().tolist() == pytest.approx([-1 / 3, 2.0, 0.0] * 2, abs=1e-6)
    assert np.array_equal(actions, dqn.predict(np.zeros((2, 4), dtype=np.float32), deterministic=False)[0])


def test_dqn_target_network_soft_update(dqn):
    before = [p.clone() for p in dqn.q_net_target.parameters()]
    dqn.train(1, 8)
    for old, new, online in zip(before, dqn.q_net_target.parameters(), dqn.q_net.parameters(), strict=True):
        assert th.allclose(new, 0.995 * old + 0.005 * online, atol=1e-7)
    assert not all(th.equal(old, new) for old, new in zip(before, dqn.q_net_target.parameters(), strict=True))


# --- BC and VAE-BC ---------------------------------------------------------------------------------------------------


def test_bc_loss_is_mse_of_the_actor(pendulum_buffer):
    model = make(BC, pendulum_buffer)
    data = replayed_batch(model, 16)
    expected = ((model.actor.mu(data.observations) - data.actions) ** 2).mean()
    assert model.bc_loss(data.observations, data.actions).item() == pytest.approx(expected.item(), rel=1e-6)
    model.train(1, 16)
    assert model.logger.name_to_value["train/actor_loss"] == pytest.approx(expected.item(), rel=1e-6)


def test_vae_bc_takes_the_vae_reconstruction_argument(pendulum_buffer):
    """VAE-BC's loss is BCQ's with the same reduction (3 action dimensions: the two reductions differ 3x)."""
    buffer = fill_random_buffer("Hopper-v5", 64)
    losses = {}
    for reduction in ("mean", "sum"):
        model = make(VAEBC, buffer, env="Hopper-v5", vae_reconstruction=reduction)
        data = replayed_batch(model, 16)
        th.manual_seed(3)
        _, losses[reduction], _ = model.vae_loss(data.observations, data.actions)
    assert losses["sum"].item() == pytest.approx(3 * losses["mean"].item(), rel=1e-5)


def test_vae_bc_loss_is_bcqs(pendulum_buffer):
    model = make(VAEBC, pendulum_buffer)
    data = replayed_batch(model, 16)
    th.manual_seed(3)
    loss, reconstruction_loss, kl = model.vae_loss(data.observations, data.actions)
    th.manual_seed(3)
    shared = vae_loss(model.vae, data.observations, data.actions, 0.5, weights=th.tensor([4.0]))
    th.manual_seed(3)
    # Pendulum's torque lies in [-2, 2]: the default measures the error in env units, as the author's code
    expected_rec, expected_kl = vae_terms_by_hand(model.vae, data.observations, data.actions, max_action=2.0)
    assert reconstruction_loss.item() == pytest.approx(expected_rec.item(), rel=1e-5)
    assert kl.item() == pytest.approx(expected_kl.item(), rel=1e-5)
    assert loss.item() == pytest.approx((expected_rec + expected_kl / 2).item(), rel=1e-5)  # λ = 1/J, J = 2
    assert th.equal(loss, shared[0])


def test_vae_bc_acts_with_the_decoder_at_a_clipped_latent(pendulum_buffer):
    model = make(VAEBC, pendulum_buffer, policy_kwargs={**SMALL_NET, "vae_weight_decay": 1e-3})
    assert model.vae.optimizer.param_groups[0]["weight_decay"] == 1e-3
    obs = np.stack([model.observation_space.sample() for _ in range(5)])
    states = th.as_tensor(obs)
    with th.no_grad():
        mode = model.vae.decoder(th.cat([states, th.zeros(5, 2)], dim=1))
    assert model.predict(obs, deterministic=True)[0] == pytest.approx(2.0 * mode.numpy(), abs=1e-6)  # Pendulum: ±2
    th.manual_seed(4)
    sampled = model.predict(obs, deterministic=False)[0]
    th.manual_seed(4)
    with th.no_grad():
        latent = th.randn(5, 2).clamp(-0.5, 0.5)
        expected = model.vae.decoder(th.cat([states, latent], dim=1))
    assert sampled == pytest.approx(2.0 * expected.numpy(), abs=1e-6)
    assert not np.allclose(sampled, 2.0 * mode.numpy())


def test_multi_dimensional_actions_for_every_algorithm():
    data = fill_random_buffer("Reacher-v5", 60)  # 10-dim observations, 2-dim actions
    for cls in ALGORITHMS:
        model = make(cls, data, env=None, batch_size=16)
        model.learn(2)
        assert model.predict(data.observations[:3, 0], deterministic=True)[0].shape == (3, 2)
