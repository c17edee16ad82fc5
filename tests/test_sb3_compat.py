"""What an SB3 user expects of BCQ and DiscreteBCQ beyond our own API: extractors that train and targets that own
their copies, batch-normalisation statistics in target updates, VecEnvs of any size, policy kwargs stored as given,
SB3's ``load_replay_buffer``, SB3's forms of ``net_arch``, DQN's ``q_net``, and callbacks offline."""

from __future__ import annotations

import io

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
    EveryNTimesteps,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_bcq import BCQ, DiscreteBCQ
from sb3_bcq.discrete_bcq.policies import DiscreteBCQNetwork
from tests.conftest import fill_random_buffer

VARIANTS = ["value", "clipped_double_q"]


class BatchNormExtractor(BaseFeaturesExtractor):
    """A flattener followed by a linear layer and batch normalisation: parameters and running statistics."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 8) -> None:
        super().__init__(observation_space, features_dim)
        self.linear = nn.Linear(int(np.prod(observation_space.shape)), features_dim)
        self.norm = nn.BatchNorm1d(features_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.norm(self.linear(observations.flatten(1)))


@pytest.fixture(scope="module")
def pendulum_data():
    return fill_random_buffer("Pendulum-v1", 300)


@pytest.fixture(scope="module")
def cartpole_data():
    return fill_random_buffer_discrete("CartPole-v1", 300)


def fill_random_buffer_discrete(env_id: str, n_steps: int, seed: int = 0):
    from stable_baselines3.common.buffers import ReplayBuffer

    env = gym.make(env_id)
    buffer = ReplayBuffer(n_steps, env.observation_space, env.action_space, device="cpu")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(n_steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, next_obs, np.array([action]), np.array([reward]), np.array([terminated]), [{}])
        obs = env.reset()[0] if terminated or truncated else next_obs
    return buffer


def bcq(data, variant: str, **policy_kwargs) -> BCQ:
    kwargs = {"net_arch": [16], **policy_kwargs}
    return BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=data, variant=variant, policy_kwargs=kwargs, seed=0)


# --- Features extractors and target networks ------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_online_extractor_trains_and_targets_own_copies(pendulum_data, variant):
    model = bcq(pendulum_data, variant, features_extractor_class=BatchNormExtractor)
    policy = model.policy
    online = [policy.vae, policy.actor, policy.critic] + ([policy.value] if variant == "value" else [])
    targets = [policy.value_target] if variant == "value" else [policy.actor_target, policy.critic_target]
    extractors = [net.features_extractor for net in online + targets]
    assert len({id(extractor) for extractor in extractors}) == len(extractors)  # no two networks share one
    before = [[p.detach().clone() for p in e.parameters()] for e in extractors[: len(online)]]
    model.learn(20)
    for extractor, initial in zip(extractors[: len(online)], before, strict=True):
        assert all(p.requires_grad for p in extractor.parameters())
        assert any(not th.equal(p, q) for p, q in zip(extractor.parameters(), initial, strict=True))
    pairs = (
        [(policy.value, policy.value_target)] if variant == "value" else list(zip(online[1:3], targets, strict=True))
    )
    for net, target in pairs:
        # Batch-normalisation statistics are copied at each target update, the weights follow at rate τ.
        assert th.equal(net.features_extractor.norm.running_mean, target.features_extractor.norm.running_mean)
        assert not th.allclose(target.features_extractor.norm.running_mean, th.zeros(8))
        assert not th.equal(net.features_extractor.linear.weight, target.features_extractor.linear.weight)
        assert not target.training


@pytest.mark.parametrize("variant", VARIANTS)
def test_shared_extractor_is_trained_by_the_critic(pendulum_data, variant):
    model = bcq(pendulum_data, variant, features_extractor_class=BatchNormExtractor, share_features_extractor=True)
    policy = model.policy
    shared = policy.critic.features_extractor
    assert policy.vae.features_extractor is shared and policy.actor.features_extractor is shared
    target = policy.value_target if variant == "value" else policy.critic_target
    assert target.features_extractor is not shared
    # only the critic's optimizer steps it
    shared_ids = {id(p) for p in shared.parameters()}
    stepped = {
        net: {id(p) for group in net.optimizer.param_groups for p in group["params"]}
        for net in policy.children()
        if hasattr(net, "optimizer")
    }
    assert [net for net, ids in stepped.items() if ids & shared_ids] == [policy.critic]
    weight = shared.linear.weight.detach().clone()
    model.learn(10)
    assert not th.equal(weight, shared.linear.weight)


def test_shared_extractor_gets_gradient_from_the_critic_only(pendulum_data):
    model = bcq(pendulum_data, "value", features_extractor_class=BatchNormExtractor, share_features_extractor=True)
    obs = th.as_tensor(pendulum_data.observations[:16, 0])
    actions = th.as_tensor(pendulum_data.actions[:16, 0])
    loss, _, _ = model.vae_loss(obs, actions)
    loss.backward()
    assert model.policy.critic.features_extractor.linear.weight.grad is None
    assert model.vae.decoder[0].weight.grad is not None


def test_discrete_bcq_target_copies_batch_norm_statistics(cartpole_data):
    model = DiscreteBCQ(
        "MlpPolicy",
        "CartPole-v1",
        replay_buffer=cartpole_data,
        policy_kwargs={"net_arch": [16], "features_extractor_class": BatchNormExtractor},
        seed=0,
    )
    online, target = model.q_net.features_extractor.norm, model.q_net_target.features_extractor.norm
    assert online is not target
    model.learn(20)
    assert not th.allclose(target.running_mean, th.zeros(8))
    assert th.equal(online.running_mean, target.running_mean)
    assert th.equal(online.running_var, target.running_var)
    assert not model.q_net_target.training


# --- Envs, policy kwargs, buffers -----------------------------------------------------------------------------------


@pytest.mark.parametrize("n_envs", [2, 3])
def test_vec_env_of_any_size_is_accepted_and_evaluated(tmp_path, pendulum_data, n_envs):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = BCQ("MlpPolicy", env, replay_buffer=pendulum_data, policy_kwargs={"net_arch": [16]}, seed=0)
    assert model.n_envs == n_envs
    eval_env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=1)
    callback = EvalCallback(eval_env, eval_freq=5, n_eval_episodes=n_envs, log_path=str(tmp_path), verbose=0)
    model.learn(5, callback=callback)
    assert callback.evaluations_results and len(callback.evaluations_results[0]) == n_envs
    model.set_env(make_vec_env("Pendulum-v1", n_envs=n_envs))  # SB3's set_env keeps the number of envs
    model.save(tmp_path / "model.zip")
    assert BCQ.load(tmp_path / "model.zip", env=make_vec_env("Pendulum-v1", n_envs=4)).n_envs == 4


@pytest.mark.parametrize("variant", VARIANTS)
def test_stored_policy_kwargs_are_the_users(tmp_path, pendulum_data, variant):
    policy_kwargs = {"net_arch": [32]}
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_data, variant=variant, policy_kwargs=policy_kwargs)
    assert model.policy_kwargs == {"net_arch": [32]}
    assert model.policy.variant == variant
    model.save(tmp_path / "model.zip")
    loaded = BCQ.load(tmp_path / "model.zip", policy_kwargs={"net_arch": [32]})
    assert loaded.policy.variant == variant and loaded.policy_kwargs == {"net_arch": [32]}
    with pytest.raises(ValueError, match="policy kwargs"):
        BCQ.load(tmp_path / "model.zip", policy_kwargs={"net_arch": [64]})


def test_discrete_stored_policy_kwargs_are_the_users(tmp_path, cartpole_data):
    model = DiscreteBCQ(
        "MlpPolicy", "CartPole-v1", replay_buffer=cartpole_data, threshold=0.5, policy_kwargs={"net_arch": [16]}
    )
    assert model.policy_kwargs == {"net_arch": [16]} and model.policy.threshold == 0.5
    model.save(tmp_path / "model.zip")
    loaded = DiscreteBCQ.load(tmp_path / "model.zip", policy_kwargs={"net_arch": [16]})
    assert loaded.policy.threshold == 0.5 and loaded.q_net.threshold == 0.5


def test_load_replay_buffer_takes_file_objects_and_the_models_device(tmp_path, pendulum_data):
    model = bcq(pendulum_data, "value")
    pendulum_data.device = th.device("meta")  # as if saved from another device
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    pendulum_data.device = th.device("cpu")
    model.replay_buffer = None
    with open(tmp_path / "buffer.pkl", "rb") as file:
        model.load_replay_buffer(file)
    assert model.replay_buffer.device == model.device
    assert np.array_equal(model.replay_buffer.observations, pendulum_data.observations)
    model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer.device == model.device
    with pytest.raises(Exception, match="not an SB3 ReplayBuffer"):
        model.load_replay_buffer(io.BytesIO(__import__("pickle").dumps({"not": "a buffer"})))
    model.learn(5)


# --- net_arch ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
def test_empty_net_arch_is_linear_networks(pendulum_data, variant):
    model = bcq(pendulum_data, variant, net_arch=[], vae_net_arch=[])
    assert not [m for m in model.actor.net if isinstance(m, nn.ReLU)]
    assert next(m for m in model.critic.qf0 if isinstance(m, nn.Linear)).in_features == 3 + 1
    assert model.vae.mean.in_features == 3 + 1
    model.learn(5)
    assert model.predict(np.zeros(3, dtype=np.float32))[0].shape == (1,)


def test_dict_net_arch_names_each_network(pendulum_data):
    arch = {"pi": [8], "qf": [16, 16], "vae": [12], "vf": [4]}
    model = bcq(pendulum_data, "value", net_arch=arch)
    assert model.actor.net[0].out_features == 8
    assert [m.out_features for m in model.critic.qf0 if isinstance(m, nn.Linear)] == [16, 16, 1]
    assert model.vae.encoder[0].out_features == 12 and model.vae.decoder[0].out_features == 12
    assert model.value.net[0].out_features == 4
    assert model.policy._get_constructor_parameters()["net_arch"] == arch
    model.learn(5)
    partial = bcq(pendulum_data, "clipped_double_q", net_arch={"qf": [8]})
    assert partial.actor.net[0].out_features == 400 and partial.vae.encoder[0].out_features == 750
    with pytest.raises(ValueError, match=r"unknown net_arch key.*'critic'"):
        bcq(pendulum_data, "value", net_arch={"critic": [8]})
    with pytest.raises(ValueError, match="contradicts vae_net_arch"):
        bcq(pendulum_data, "value", net_arch={"vae": [8]}, vae_net_arch=[16])


# --- DiscreteBCQ's q_net and CnnPolicy ----------------------------------------------------------------------------


def test_q_net_predicts_saves_and_loads_as_dqns(tmp_path, cartpole_data):
    model = DiscreteBCQ("MlpPolicy", "CartPole-v1", replay_buffer=cartpole_data, policy_kwargs={"net_arch": [16]})
    model.learn(10)
    obs = cartpole_data.observations[:20, 0]
    actions, _ = model.q_net.predict(obs, deterministic=True)
    assert np.array_equal(actions, model.predict(obs, deterministic=True)[0])
    model.q_net.save(tmp_path / "q_net.pkl")
    q_net = DiscreteBCQNetwork.load(tmp_path / "q_net.pkl")
    assert np.array_equal(q_net.predict(obs, deterministic=True)[0], actions)
    for key, value in model.q_net.state_dict().items():
        assert th.equal(q_net.state_dict()[key], value)


def test_discrete_cnn_policy_takes_sb3s_extractor_kwargs():
    from stable_baselines3.common.buffers import ReplayBuffer

    obs_space = gym.spaces.Box(0, 255, (1, 36, 36), np.uint8)
    buffer = ReplayBuffer(40, obs_space, gym.spaces.Discrete(3), device="cpu")
    rng = np.random.default_rng(0)
    for _ in range(40):
        obs = rng.integers(0, 255, (1, 1, 36, 36), dtype=np.uint8)
        buffer.add(obs, obs, rng.integers(3, size=(1, 1)), np.ones(1), np.zeros(1), [{}])
    model = DiscreteBCQ(
        "CnnPolicy",
        None,
        replay_buffer=buffer,
        batch_size=8,
        policy_kwargs={"features_extractor_kwargs": {"features_dim": 32}, "net_arch": [8]},
    )
    assert model.q_net.features_extractor.features_dim == 32
    assert model.q_net.q_head[0].in_features == 32
    model.learn(3)


# --- Callbacks ----------------------------------------------------------------------------------------------------


def test_episode_callbacks_say_offline_training_has_no_episodes(pendulum_data):
    model = bcq(pendulum_data, "value")
    with pytest.raises(ValueError, match=r"StopTrainingOnMaxEpisodes counts the episodes.*never steps the env"):
        model.learn(5, callback=StopTrainingOnMaxEpisodes(max_episodes=2))
    nested = EveryNTimesteps(2, StopTrainingOnMaxEpisodes(max_episodes=2))
    with pytest.raises(ValueError, match="StopTrainingOnMaxEpisodes"):
        model.learn(5, callback=[CheckpointCallback(100, "unused"), nested])


class ReadsDones(BaseCallback):
    def _on_step(self) -> bool:
        return not self.locals["dones"].any()


class ReadsTimesteps(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.seen: list[int] = []

    def _on_step(self) -> bool:
        self.seen.append(self.locals["total_timesteps"])
        return True


def test_env_step_locals_say_why_they_are_missing(pendulum_data):
    model = bcq(pendulum_data, "value")
    with pytest.raises(KeyError, match=r"'dones'.*never steps the env"):
        model.learn(3, callback=ReadsDones())
    reader = ReadsTimesteps()
    model.learn(3, callback=EveryNTimesteps(1, reader))
    assert reader.seen == [3, 3, 3]


def test_every_n_timesteps_and_checkpoints_count_gradient_steps(tmp_path, pendulum_data):
    model = bcq(pendulum_data, "value")
    reader = ReadsTimesteps()
    checkpoints = CheckpointCallback(4, str(tmp_path), name_prefix="bcq")
    model.learn(8, callback=[EveryNTimesteps(4, reader), checkpoints])
    assert len(reader.seen) == 2
    assert sorted(p.name for p in tmp_path.glob("bcq_*.zip")) == ["bcq_4_steps.zip", "bcq_8_steps.zip"]


def test_discrete_net_arch_is_a_list(cartpole_data):
    with pytest.raises(ValueError, match="list of hidden layer sizes"):
        DiscreteBCQ("MlpPolicy", "CartPole-v1", replay_buffer=cartpole_data, policy_kwargs={"net_arch": {"qf": [8]}})
    model = DiscreteBCQ("MlpPolicy", "CartPole-v1", replay_buffer=cartpole_data, policy_kwargs={"net_arch": []})
    assert [type(m) for m in model.q_net.q_head] == [nn.Linear]
    model.learn(3)
