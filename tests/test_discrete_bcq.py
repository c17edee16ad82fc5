"""Discrete BCQ (Fujimoto, Conti, Ghavamzadeh & Pineau, 2019), its discrete baselines and its DQN datasets."""

from __future__ import annotations

import copy
import re

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_bcq.baselines import DiscreteBC, OfflineDQN
from sb3_bcq.common.buffers import DatasetError, load_npz, save_npz
from sb3_bcq.datasets.discrete import collect_discrete, make_discrete, make_discrete_env
from sb3_bcq.datasets.io import load_dataset
from sb3_bcq.discrete_bcq import DiscreteBCQ
from sb3_bcq.discrete_bcq.policies import allowed_actions, constrained_argmax

SMALL = {"net_arch": [32, 32]}
N_ACTIONS = 4


def synthetic_buffer(size: int = 300, seed: int = 0, n_actions: int = N_ACTIONS) -> ReplayBuffer:
    """
    Random 3-d states with a skewed behaviour (the action is mostly the argmax of a fixed linear score), random
    rewards, 10% real terminals and 5% time-limit ends, filled with ``add()`` as a collector would.
    """
    rng = np.random.default_rng(seed)
    obs_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    buffer = ReplayBuffer(size, obs_space, spaces.Discrete(n_actions), device="cpu")
    weights = rng.normal(size=(3, n_actions))
    for _ in range(size):
        obs = rng.uniform(-1, 1, (1, 3)).astype(np.float32)
        action = int(np.argmax(obs @ weights + rng.normal(0, 0.3, n_actions)))
        end = rng.random()
        buffer.add(
            obs,
            rng.uniform(-1, 1, (1, 3)).astype(np.float32),
            np.array([action]),
            rng.normal(size=1).astype(np.float32),
            np.array([end < 0.15]),
            [{"TimeLimit.truncated": bool(0.10 <= end < 0.15)}],
        )
    return buffer


@pytest.fixture
def buffer() -> ReplayBuffer:
    return synthetic_buffer()


def make(buffer, cls=DiscreteBCQ, **kwargs):
    kwargs.setdefault("policy_kwargs", SMALL)
    kwargs.setdefault("seed", 0)
    kwargs.setdefault("device", "cpu")
    return cls("MlpPolicy", None, replay_buffer=buffer, **kwargs)


def replayed_batch(model, batch_size: int) -> ReplayBufferSamples:
    """The mini-batch the next train() call will draw (the sampler's generator is rewound)."""
    dataset = model._training_data(batch_size)
    state = model._dataset_generator.get_state()
    data = dataset.sample(batch_size)
    model._dataset_generator.set_state(state)
    return data


def _last_linear(head: th.nn.Sequential) -> th.nn.Linear:
    return [m for m in head if isinstance(m, th.nn.Linear)][-1]


# --- Defaults ----------------------------------------------------------------------------------------------------


def test_authors_defaults(buffer):
    model = DiscreteBCQ("MlpPolicy", None, replay_buffer=buffer)
    assert (model.learning_rate, model.batch_size, model.gamma, model.tau) == (3e-4, 64, 0.99, 0.005)
    assert (model.threshold, model.target_update_interval, model.logit_weight) == (0.3, 1, 1e-2)
    for head in (model.q_net.q_head, model.q_net.imitation_head):  # separate 256-256 networks outside Atari
        assert [m.out_features for m in head if isinstance(m, th.nn.Linear)] == [256, 256, N_ACTIONS]
    assert model.policy.optimizer.defaults["fused"] and model.policy.threshold == 0.3
    assert not any(p.requires_grad for p in model.q_net_target.parameters())


# --- The action set, the target and the losses, by hand ------------------------------------------------------------


def test_threshold_masks_an_action_whatever_its_value():
    q = th.tensor([[1.0, 5.0, 2.0], [1.0, 5.0, 2.0]])
    probs = th.tensor([[0.5, 0.1, 0.4], [0.5, 0.1, 0.4]])  # G(a|s) / max G = 1, 0.2, 0.8
    logits = probs.log()
    assert allowed_actions(logits, 0.3).tolist() == [[True, False, True]] * 2
    assert constrained_argmax(q, logits, 0.3).squeeze(1).tolist() == [2, 2]  # a=1 has the largest Q, yet is out
    assert constrained_argmax(q, logits, 0.1).squeeze(1).tolist() == [1, 1]  # 0.2 > 0.1: now allowed
    assert constrained_argmax(q, logits, 0.0).squeeze(1).tolist() == [1, 1]  # τ = 0: plain argmax
    assert constrained_argmax(q, logits, 0.9).squeeze(1).tolist() == [0, 0]  # only the most likely action is left


def _bias_against_action_3(model):
    """Give action 3 by far the largest Q but a probability far below the threshold, online and target."""
    with th.no_grad():
        for network in (model.q_net, model.q_net_target):
            _last_linear(network.q_head).bias[3] += 100.0
            _last_linear(network.imitation_head).bias[3] -= 10.0


def test_target_is_the_constrained_double_q_target_by_hand(buffer):
    model = make(buffer, gamma=0.9)
    _bias_against_action_3(model)
    with th.no_grad():  # a target network that disagrees with the online one, so the double-Q choice shows
        for p in model.q_net_target.parameters():
            p.add_(0.5 * th.randn_like(p))
    data = replayed_batch(model, 64)
    assert 0 < data.dones.sum() < 64
    with th.no_grad():
        q_next, logits_next = model.q_net(data.next_observations)
        probs = logits_next.softmax(dim=1)
        mask = (probs / probs.max(dim=1, keepdim=True).values > 0.3).float()
        chosen = (mask * q_next + (1 - mask) * -1e8).argmax(dim=1, keepdim=True)  # the online network chooses...
        q_target_next, _ = model.q_net_target(data.next_observations)
        expected = data.rewards + (1 - data.dones) * 0.9 * q_target_next.gather(1, chosen)  # ...the target scores
        greedy_target = data.rewards + (1 - data.dones) * 0.9 * q_target_next[:, :3].max(dim=1, keepdim=True).values
    assert (chosen != 3).all() and (q_next.argmax(dim=1) == 3).all()  # action 3: largest Q, never chosen
    assert th.allclose(model.target(data), expected, atol=1e-6)
    assert not th.allclose(expected, greedy_target)  # the choice is the online network's, not the target's
    assert (model.predict(data.observations.numpy(), deterministic=True)[0] != 3).all()


def test_losses_and_logged_values_by_hand(buffer):
    model = make(buffer)
    model.set_logger(configure(folder=None, format_strings=[]))
    data = replayed_batch(model, 64)
    actions = data.actions.long()
    with th.no_grad():
        target = model.target(data)
        q, logits = model.q_net(data.observations)
        diff = q.gather(1, actions) - target
        huber = th.where(diff.abs() < 1, 0.5 * diff**2, diff.abs() - 0.5).mean()
        nll = -logits.log_softmax(dim=1).gather(1, actions).mean()
        imitation = nll + 1e-2 * (logits**2).mean()
        q_mean = q.gather(1, actions).mean()
    before = copy.deepcopy(model.q_net.state_dict())
    model.train(1, 64)
    logged = model.logger.name_to_value
    assert logged["train/q_loss"] == pytest.approx(huber.item(), rel=1e-5)
    assert logged["train/imitation_loss"] == pytest.approx(imitation.item(), rel=1e-5)
    assert logged["train/q_mean"] == pytest.approx(q_mean.item(), rel=1e-5)
    assert any(not th.equal(before[k], v) for k, v in model.q_net.state_dict().items())


# --- An independent implementation of the update -------------------------------------------------------------------


class ReferenceNetwork(th.nn.Module):
    """Two plain 3-layer ReLU MLPs, Q and imitation logits, with weights copied from the model's."""

    def __init__(self, source) -> None:
        super().__init__()
        self.q = th.nn.ModuleList(copy.deepcopy(m) for m in source.q_head if isinstance(m, th.nn.Linear))
        self.i = th.nn.ModuleList(copy.deepcopy(m) for m in source.imitation_head if isinstance(m, th.nn.Linear))

    @staticmethod
    def _mlp(layers, x):
        for layer in layers[:-1]:
            x = th.relu(layer(x))
        return layers[-1](x)

    def forward(self, x):
        return self._mlp(self.q, x), self._mlp(self.i, x)


def reference_training(model, buffer, n_steps, batch_size, lr, tau, interval, gamma=0.99, threshold=0.3):
    """Discrete BCQ written out from the description (the authors' masking with -1e8), on the same batches."""
    rows = buffer.buffer_size if buffer.full else buffer.pos
    obs = th.as_tensor(buffer.observations[:rows, 0])
    next_obs = th.as_tensor(buffer.next_observations[:rows, 0])
    actions = th.as_tensor(buffer.actions[:rows, 0]).long().view(-1, 1)
    rewards = th.as_tensor(buffer.rewards[:rows]).view(-1, 1)
    not_done = th.as_tensor(1 - buffer.dones[:rows] * (1 - buffer.timeouts[:rows])).view(-1, 1)
    online, target = ReferenceNetwork(model.q_net), ReferenceNetwork(model.q_net_target)
    optimizer = th.optim.Adam(online.parameters(), lr=lr)
    generator = th.Generator().manual_seed(model.seed)
    for step in range(1, n_steps + 1):
        i = th.randint(0, rows, (batch_size,), generator=generator)
        with th.no_grad():
            q_next, logits_next = online(next_obs[i])
            p = logits_next.softmax(dim=1)
            mask = (p / p.max(dim=1, keepdim=True).values > threshold).float()
            a_next = (mask * q_next + (1 - mask) * -1e8).argmax(dim=1, keepdim=True)
            y = rewards[i] + not_done[i] * gamma * target(next_obs[i])[0].gather(1, a_next)
        q, logits = online(obs[i])
        loss = (
            F.smooth_l1_loss(q.gather(1, actions[i]), y)
            + F.nll_loss(F.log_softmax(logits, dim=1), actions[i].view(-1))
            + 1e-2 * logits.pow(2).mean()
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % interval == 0:
            with th.no_grad():
                for p_online, p_target in zip(online.parameters(), target.parameters(), strict=True):
                    p_target.copy_(tau * p_online + (1 - tau) * p_target)
    return online, target


@pytest.mark.parametrize(("tau", "interval"), [(0.005, 1), (1.0, 5)])  # Polyak every step; a hard copy every 5
def test_matches_a_plain_pytorch_reference(buffer, tau, interval):
    model = make(buffer, seed=3, tau=tau, target_update_interval=interval, learning_rate=1e-3)
    with th.no_grad():  # start the target apart from the online network, so that the target update shows
        for p in model.q_net_target.parameters():
            p.add_(0.1 * th.randn_like(p))
    initial = [p.detach().clone() for p in model.q_net.parameters()]
    online, target = reference_training(model, buffer, 20, 32, lr=1e-3, tau=tau, interval=interval)
    model.train(20, 32)
    for network, reference in ((model.q_net, online), (model.q_net_target, target)):
        ours = [m for head in (network.q_head, network.imitation_head) for m in head if isinstance(m, th.nn.Linear)]
        theirs = [*reference.q, *reference.i]
        for mine, other in zip(ours, theirs, strict=True):
            assert th.allclose(mine.weight, other.weight, atol=1e-5)
            assert th.allclose(mine.bias, other.bias, atol=1e-5)
    moved = max((a - b).abs().max().item() for a, b in zip(model.q_net.parameters(), initial, strict=True))
    assert moved > 1e-3  # 20 steps moved the weights: the comparison is not of untrained copies


def test_hard_copy_only_every_interval(buffer):
    model = make(buffer, tau=1.0, target_update_interval=3)
    initial = copy.deepcopy(model.q_net_target.state_dict())
    model.train(2, 32)
    assert all(th.equal(initial[k], v) for k, v in model.q_net_target.state_dict().items())
    model.train(1, 32)
    online, target = model.q_net.state_dict(), model.q_net_target.state_dict()
    assert all(th.equal(online[k], target[k]) for k in online)


# --- The offline algorithm's contract ------------------------------------------------------------------------------


def test_save_load_round_trip_keeps_networks_and_optimizer(buffer, tmp_path):
    model = make(buffer, threshold=0.2, target_update_interval=2, logit_weight=0.05, batch_size=32)
    model.learn(30)
    model.save(tmp_path / "model.zip")
    loaded = DiscreteBCQ.load(tmp_path / "model.zip")  # no env, no dataset
    assert loaded.replay_buffer is None and loaded.policy.threshold == 0.2
    assert (loaded.threshold, loaded.target_update_interval, loaded.logit_weight) == (0.2, 2, 0.05)
    original, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert set(original) == set(restored) and all(th.equal(original[k], restored[k]) for k in original)
    assert any(key.startswith("q_net_target.") for key in restored)
    a, b = model.policy.optimizer.state_dict()["state"], loaded.policy.optimizer.state_dict()["state"]
    assert a and set(a) == set(b)
    for key in a:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert th.equal(a[key][name], b[key][name]), (key, name)
    obs = buffer.observations[:16, 0]
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    resumed = DiscreteBCQ.load(tmp_path / "model.zip", replay_buffer=buffer)
    resumed.learn(3, reset_num_timesteps=False)
    assert resumed.num_timesteps == 33 and resumed._n_updates == 33


def test_logger_keys_and_callbacks_count_gradient_steps(tmp_path):
    env = gym.make("CartPole-v1")
    buffer, _, _ = collect_discrete(Controller(), "CartPole-v1", 200, progress_bar=False)
    model = DiscreteBCQ("MlpPolicy", env, replay_buffer=buffer, policy_kwargs=SMALL, batch_size=32, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    evaluation = EvalCallback(Monitor(gym.make("CartPole-v1")), eval_freq=10, n_eval_episodes=1, log_path=str(tmp_path))
    model.learn(20, callback=evaluation, log_interval=10)
    assert list(np.load(tmp_path / "evaluations.npz")["timesteps"]) == [10, 20]
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("train/q_loss", "train/imitation_loss", "train/q_mean"):
        assert key in header, key


@pytest.mark.parametrize(
    ("bad", "span"), [([-1.0], "[-1, 3]"), ([4.0], "[0, 4]"), ([1.5], "[0, 3]"), ([-1.0, 4.0, 0.5], "[-1, 4]")]
)
def test_dataset_actions_must_be_indices_of_the_space(bad, span, buffer):
    """Below 0, at n or past it, or between two indices: each is counted, and the range found is named."""
    buffer.actions = np.zeros_like(buffer.actions, dtype=np.float32)  # logged arrays may hold any number
    buffer.actions[1] = N_ACTIONS - 1  # both ends of [0, n) are valid indices
    make(buffer)
    buffer.actions[2 : 2 + len(bad)] = np.reshape(bad, (-1, *buffer.actions.shape[1:]))
    message = f"{len(bad)} dataset actions are not whole numbers in [0, 4) (the action indices of Discrete(4)): "
    with pytest.raises(DatasetError, match=re.escape(message + f"they range over {span}")):
        make(buffer)


@pytest.mark.parametrize("cls", [DiscreteBCQ, OfflineDQN, DiscreteBC])
def test_bad_input_rejected(cls, buffer):
    with pytest.raises(ValueError, match=r"needs a discrete \(Discrete\) action space, got Box"):
        cls("MlpPolicy", "Pendulum-v1")
    with pytest.raises(DatasetError, match=r"dataset actions are of Discrete\(3\) but the env's action space is "):
        cls("MlpPolicy", make_env_with(n_actions=4), replay_buffer=synthetic_buffer(50, n_actions=3))
    box = ReplayBuffer(10, buffer.observation_space, spaces.Box(-1, 1, (1,)), device="cpu")
    with pytest.raises(DatasetError, match=r"dataset actions are of Box"):
        cls("MlpPolicy", make_env_with(n_actions=4), replay_buffer=box)
    wide = ReplayBuffer(10, spaces.Box(-1, 1, (5,)), spaces.Discrete(N_ACTIONS), device="cpu")
    with pytest.raises(DatasetError, match=r"observations have shape \(5,\)"):
        cls("MlpPolicy", make_env_with(n_actions=4), replay_buffer=wide)
    outside = copy.deepcopy(buffer)
    outside.actions[7] = 4
    with pytest.raises(DatasetError, match=r"1 dataset actions are not whole numbers in \[0, 4\)"):
        make(outside, cls)
    broken = copy.deepcopy(buffer)
    broken.rewards[3] = np.inf
    with pytest.raises(DatasetError, match="rewards hold 1 non-finite"):
        make(broken, cls)
    with pytest.raises(ValueError, match="mean nothing offline"):
        make(buffer, cls, learning_starts=10)
    with pytest.raises(DatasetError, match="no dataset"):
        cls("MlpPolicy", make_env_with(n_actions=4)).learn(1)


def test_discrete_bcq_arguments_checked(buffer):
    with pytest.raises(ValueError, match=r"threshold must lie in \[0, 1\)"):
        make(buffer, threshold=1.0)
    with pytest.raises(ValueError, match="contradicts threshold"):
        make(buffer, threshold=0.3, policy_kwargs={"threshold": 0.5})
    with pytest.raises(ValueError, match="target_update_interval must be positive"):
        make(buffer, target_update_interval=0)


def test_non_finite_loss_stops_training_before_the_step(buffer):
    buffer.rewards[:] = 3e38  # finite, but the Huber loss of the first step overflows
    model = make(buffer)
    before = copy.deepcopy(model.q_net.state_dict())
    with pytest.raises(FloatingPointError, match=r"q_loss \+ imitation_loss.*non-finite.*gradient step 1\b"):
        model.learn(3)
    assert all(th.equal(before[k], v) for k, v in model.q_net.state_dict().items())


def test_discrete_baselines_train_act_and_round_trip(buffer, tmp_path):
    for cls in (OfflineDQN, DiscreteBC):
        model = make(buffer, cls, batch_size=32)
        model.learn(20)
        assert model._n_updates == 20
        model.save(tmp_path / f"{cls.__name__}.zip")
        loaded = cls.load(tmp_path / f"{cls.__name__}.zip")
        obs = buffer.observations[:16, 0]
        actions = loaded.predict(obs, deterministic=True)[0]
        assert actions.shape == (16,) and np.array_equal(actions, model.predict(obs, deterministic=True)[0])
    # BC is the imitation head alone: it learns the behaviour's actions (themselves noisy; chance is about 0.3)
    bc = make(buffer, DiscreteBC, batch_size=64, learning_rate=3e-3)
    bc.learn(300)
    agreement = np.mean(bc.predict(buffer.observations[:300, 0], deterministic=True)[0] == buffer.actions[:300, 0, 0])
    assert agreement > 0.6


def test_offline_dqn_updates_its_target_per_gradient_step(buffer):
    model = make(buffer, OfflineDQN, tau=1.0, target_update_interval=2, batch_size=32)
    initial = copy.deepcopy(model.q_net_target.state_dict())
    model.train(1, 32)
    assert all(th.equal(initial[k], v) for k, v in model.q_net_target.state_dict().items())
    model.train(1, 32)
    assert all(th.equal(model.q_net.state_dict()[k], v) for k, v in model.q_net_target.state_dict().items())


def test_npz_round_trip_of_a_discrete_buffer(buffer, tmp_path):
    save_npz(buffer, tmp_path / "data.npz")
    loaded = load_npz(tmp_path / "data.npz")
    assert loaded.action_space == buffer.action_space and loaded.actions.dtype == buffer.actions.dtype
    for name in ("observations", "actions", "next_observations", "rewards", "dones", "timeouts"):
        assert np.array_equal(getattr(loaded, name), getattr(buffer, name)), name


def make_env_with(n_actions: int) -> gym.Env:
    """An env with the synthetic buffer's observations and ``n_actions`` actions (spaces only; never stepped)."""

    class Spaces(gym.Env):
        observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        action_space = spaces.Discrete(n_actions)

    return Spaces()


# --- Datasets from SB3's DQN ---------------------------------------------------------------------------------------


class Controller:
    """A scripted CartPole policy that balances for the whole episode (push towards where the pole falls)."""

    def predict(self, obs, deterministic=True):
        return (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64), None


def test_collection_noise_follows_the_authors_scheme():
    _, flags, _ = collect_discrete(Controller(), "CartPole-v1", 300, low_noise_prob=0.0, random_action_prob=1.0)
    assert flags["random_action"].all() and not flags["low_noise_episode"].any()
    _, flags, _ = collect_discrete(Controller(), "CartPole-v1", 300, low_noise_prob=1.0, progress_bar=False)
    assert not flags["random_action"].any() and flags["low_noise_episode"].all()
    buffer, flags, returns = collect_discrete(Controller(), "CartPole-v1", 4000, seed=1, progress_bar=False)
    noisy = ~flags["low_noise_episode"]
    assert 0 < noisy.sum() < 4000 and not flags["random_action"][~noisy].any()  # CartPole: ε_eval = 0
    assert 0.17 < flags["random_action"][noisy].mean() < 0.23  # 0.2 of the noisy episodes' actions
    assert set(np.unique(buffer.actions)) == {0, 1} and returns  # actions stored as indices


def test_make_discrete_trains_a_dqn_writes_the_folder_and_reloads_it(tmp_path):
    out, provenance = make_discrete(
        tmp_path / "cartpole", "CartPole-v1", steps=300, size=400, n_eval_episodes=2, progress_bar=False
    )
    assert {p.name for p in out.iterdir()} == {
        "replay_buffer.pkl",
        "replay_buffer.npz",
        "provenance.json",
        "behavioral_model.zip",
    }
    assert provenance["kind"] == "discrete" and provenance["size"] == 400 and provenance["env_id"] == "CartPole-v1"
    assert provenance["noise"]["low_noise_prob"] == 0.2 and provenance["noise"]["random_action_prob"] == 0.2
    assert provenance["behavioral"]["steps"] == 300 and provenance["behavioral"]["learning_rate"] == 3e-4
    assert provenance["behavioral"]["evaluation"]["n_episodes"] == 2
    data = load_dataset(out)
    assert data.buffer.action_space == spaces.Discrete(2)
    assert int(data.extras["random_action"].sum()) == provenance["noise"]["random_actions_taken"]
    with pytest.raises(FileExistsError):
        make_discrete(out, "CartPole-v1", steps=300, size=10)
    again, record = make_discrete(tmp_path / "again", expert=out / "behavioral_model.zip", size=50, n_eval_episodes=0)
    assert record["env_id"] == "CartPole-v1" and record["behavioral"]["sha256"]
    DiscreteBCQ("MlpPolicy", "CartPole-v1", replay_buffer=again, policy_kwargs=SMALL, batch_size=16).learn(2)
    with pytest.raises(ValueError, match="Discrete action space"):
        make_discrete_env("Pendulum-v1")


def test_atari_smoke(tmp_path):
    pytest.importorskip("ale_py")
    out, provenance = make_discrete(
        tmp_path / "pong",
        "PongNoFrameskip-v4",
        steps=40,
        size=48,
        n_eval_episodes=0,
        dqn_kwargs={"buffer_size": 100},
        progress_bar=False,
    )
    assert provenance["atari"]["wrapper"]["terminal_on_life_loss"] is False
    data = load_dataset(out)
    assert data.buffer.obs_shape == (4, 84, 84) and data.buffer.observations.dtype == np.uint8
    assert set(np.unique(data.buffer.rewards)) <= {-1.0, 0.0, 1.0}  # clipped
    env = make_discrete_env("PongNoFrameskip-v4", seed=0)
    model = DiscreteBCQ("CnnPolicy", env, replay_buffer=out, batch_size=8, tau=1.0, target_update_interval=2)
    assert model.q_net.features_extractor.features_dim == 3136  # the Nature trunk, shared by both heads
    model.learn(2)
    action = model.predict(env.reset(), deterministic=True)[0]
    assert action.shape == (1,) and 0 <= action[0] < env.action_space.n
    env.close()


# --- Learning --------------------------------------------------------------------------------------------------------


@pytest.mark.expensive
def test_learns_cartpole_from_a_noisy_batch_and_follows_its_values():
    """
    A batch from the scripted controller with 80% random actions in every episode (episodes of ~44 steps): both
    actions pass τ = 0.3 almost everywhere, so what Discrete BCQ does is what its Q-values say. Trained on it, it
    balances far longer than the batch's episodes; trained on the same batch with the rewards negated (the wrong
    sign), it drops the pole as fast as it can.
    """
    buffer, _, returns = collect_discrete(
        Controller(), "CartPole-v1", 5000, low_noise_prob=0.0, random_action_prob=0.8, progress_bar=False
    )
    assert np.mean(returns) < 60
    results = {}
    for sign in (1.0, -1.0):
        data = copy.deepcopy(buffer)
        data.rewards *= sign
        model = DiscreteBCQ(
            "MlpPolicy",
            "CartPole-v1",
            replay_buffer=data,
            learning_rate=1e-3,
            policy_kwargs={"net_arch": [64, 64]},
            seed=0,
            device="cpu",
        )
        model.learn(2500)
        env = Monitor(gym.make("CartPole-v1"))
        env.reset(seed=100)
        results[sign] = evaluate_policy(model, env, n_eval_episodes=5, deterministic=True)[0]
    assert results[1.0] >= 150, results
    assert results[-1.0] <= 30, results


def test_zoo_trains_discrete_bcq_on_a_discrete_dataset(tmp_path):
    from sb3_bcq.train import main as train

    folder, _ = make_discrete(tmp_path / "data", "CartPole-v1", steps=100, size=200, n_eval_episodes=0)
    train([
        "--algo", "discrete_bcq", "--env", "CartPole-v1", "--dataset", str(folder), "-n", "30", "--eval-freq", "10",
        "--eval-episodes", "1", "-f", str(tmp_path / "logs"), "--seed", "0", "--verbose", "0",
        "-params", "policy_kwargs:dict(net_arch=[32, 32])", "batch_size:16",
    ])  # fmt: skip
    (run,) = (tmp_path / "logs" / "discrete_bcq").glob("CartPole-v1_*")
    assert list(np.load(run / "evaluations.npz")["timesteps"]) == [10, 20, 30]
    model = DiscreteBCQ.load(run / "CartPole-v1.zip")
    assert model.num_timesteps == 30 and model.threshold == 0.3 and model.dataset_path == str(folder)


def test_command_line_makes_a_discrete_dataset(tmp_path, capsys):
    from sb3_bcq.datasets.__main__ import main

    out = tmp_path / "cartpole"
    assert main(["discrete", "--env", "CartPole-v1", "--steps", "100", "--size", "150", "--n-eval-episodes", "0",
                 "--random-prob", "0.5", "--out", str(out), "--no-progress"]) == 0  # fmt: skip
    assert "discrete dataset of 150 transitions on CartPole-v1" in capsys.readouterr().out
    assert load_dataset(out).provenance["noise"]["random_action_prob"] == 0.5
    with pytest.raises(SystemExit) as exit_info:
        main(["discrete", "--env", "Pendulum-v1", "--steps", "10", "--out", str(tmp_path / "pendulum")])
    assert exit_info.value.code == 2 and "needs a Discrete action space" in capsys.readouterr().err
    assert not (tmp_path / "pendulum").exists()
