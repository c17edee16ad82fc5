"""Fitted Q Evaluation (sb3_bcq.evaluation): values computed by hand on a chain, the targets' ingredients (π's
action at s', terminal flags, the sign), caching, stochastic policies, save/load, the command line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger

from sb3_bcq import BC, BCQ
from sb3_bcq.datasets import make_random
from sb3_bcq.evaluate import main as evaluate_main
from sb3_bcq.evaluate import report
from sb3_bcq.evaluation import FQE, EvaluatedPolicy, episode_starts
from tests.conftest import DumpedRows, fill_random_buffer

GAMMA = 0.9
N_STATES = 3  # s0 -> s1 -> s2 -> terminal; observations one-hot over the 3 states and the terminal one
OBS_SPACE = spaces.Box(0.0, 1.0, (N_STATES + 1,), dtype=np.float32)
BOX = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
DISCRETE = spaces.Discrete(2)
# Small and fast to fit: each test trains for seconds.
FAST = {
    "learning_rate": 5e-3,
    "batch_size": 64,
    "target_update_interval": 25,
    "gamma": GAMMA,
    "policy_kwargs": {"net_arch": [32, 32]},
    "seed": 0,
    "device": "cpu",
}


def one_hot(state: int) -> np.ndarray:
    obs = np.zeros(N_STATES + 1, dtype=np.float32)
    obs[state] = 1.0
    return obs


def chain_buffer(action_space: spaces.Space, copies: int = 3) -> ReplayBuffer:
    """
    Every 3-step episode of the chain, ``copies`` times: from s_k either action leads to s_{k+1}, the reward is the
    action's sign (+1 or -1; Discrete: index 1 is +1), and the step from s2 ends the episode in a real terminal.
    """
    sequences = [[(code >> k) & 1 for k in range(N_STATES)] for code in range(2**N_STATES)]
    buffer = ReplayBuffer(copies * len(sequences) * N_STATES, OBS_SPACE, action_space, device="cpu")
    for _ in range(copies):
        for sequence in sequences:
            for k, bit in enumerate(sequence):
                stored = float(bit) if isinstance(action_space, spaces.Discrete) else 2.0 * bit - 1.0
                buffer.add(
                    one_hot(k),
                    one_hot(k + 1),
                    np.array([stored]),
                    np.array([2.0 * bit - 1.0]),
                    np.array([k == N_STATES - 1]),
                    [{"TimeLimit.truncated": False}],
                )
    return buffer


def chain_q(sign: float) -> np.ndarray:
    """Q^π by hand for π always taking the action of ``sign``: Q(s_k, a) = a + γ V(s_{k+1}), V = 0 after s2."""
    values = np.zeros(N_STATES + 1)
    for k in reversed(range(N_STATES)):
        values[k] = sign + GAMMA * values[k + 1]
    return np.array([[a + GAMMA * values[k + 1] for a in (-1.0, 1.0)] for k in range(N_STATES)])


class ConstantPolicy:
    """Acts the same everywhere (env units, or an index); counts the observations it is asked about."""

    def __init__(self, action: float | int, action_space: spaces.Space) -> None:
        self.action, self.action_space, self.observation_space = action, action_space, OBS_SPACE
        self.calls = 0
        self.rows = 0

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        self.calls += 1
        self.rows += len(obs)
        if isinstance(self.action_space, spaces.Discrete):
            return np.full(len(obs), self.action, dtype=np.int64), None
        return np.full((len(obs), 1), self.action, dtype=np.float32), None


class CoinPolicy:
    """+1 with probability ``p``, else -1, whatever ``deterministic`` says: a stochastic policy."""

    def __init__(self, p: float, seed: int = 0) -> None:
        self.p, self.rng = p, np.random.default_rng(seed)
        self.action_space, self.observation_space = BOX, OBS_SPACE

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        return np.where(self.rng.random((len(obs), 1)) < self.p, 1.0, -1.0).astype(np.float32), None


def q_table(fqe: FQE, action_space: spaces.Space) -> np.ndarray:
    """FQE's Q at every (s_k, a), a = -1 then +1 (indices 0 then 1)."""
    obs = np.stack([one_hot(k) for k in range(N_STATES) for _ in range(2)])
    actions = np.array(
        [[0.0], [1.0]] * N_STATES if isinstance(action_space, spaces.Discrete) else [[-1.0], [1.0]] * N_STATES
    )
    return fqe.q_values(obs, actions).reshape(N_STATES, 2)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_chain_values_by_hand(sign: float) -> None:
    """
    FQE converges to Q^π computed by hand. π's action at s' decides the answer: a target built with the dataset's
    action at s (the behaviour's) would give Q(s0, -1) = -2.71 for π = +1 instead of 0.71, a sign error
    (r - γ Q') a fixed point near 0.5, and ignoring the terminal flag an unconstrained value after s2.
    """
    buffer = chain_buffer(BOX)
    fqe = FQE(ConstantPolicy(sign, BOX), buffer, **FAST)
    dumps = DumpedRows()
    fqe.set_logger(Logger(folder=None, output_formats=[dumps]))
    fqe.learn(400)
    np.testing.assert_allclose(q_table(fqe, BOX), chain_q(sign), atol=0.05)
    estimate = fqe.estimate()
    assert estimate.n_initial_states == 2**N_STATES * 3
    assert estimate.initial_state_value == pytest.approx(chain_q(sign)[0, int(sign > 0)], abs=0.05)
    assert estimate.state_action_value == pytest.approx(chain_q(sign).mean(), abs=0.05)
    assert estimate.n_pairs == buffer.buffer_size
    # rewards ±1 with γ = 0.9: no return made of them leaves [-10, 10]
    assert estimate.value_bounds == pytest.approx((-10.0, 10.0)) and not estimate.out_of_bounds
    logged = dumps.rows[-1]  # learn() dumps its last values: 400 steps, shorter than log_interval
    assert len(dumps.rows) == 1 and logged["train/n_updates"] == 400
    assert {"train/critic_loss", "train/q_mean", "train/target_mean"} <= set(logged)


def test_chain_values_discrete() -> None:
    """The same chain with a Discrete action space: Q(s, ·) has one output per action, π gives indices."""
    fqe = FQE(ConstantPolicy(1, DISCRETE), chain_buffer(DISCRETE), **FAST)
    fqe.learn(400)
    np.testing.assert_allclose(q_table(fqe, DISCRETE), chain_q(1.0), atol=0.05)


def test_stochastic_policy_samples_fresh_actions() -> None:
    """
    deterministic=False: one fresh a' ~ π(·|s') per target, whose mean is the stochastic policy's target. π = +1
    with probability 0.75 has E[r] = 0.5 per step: V(s2) = 0.5, V(s1) = 0.95, Q(s0, +1) = 1 + γ 0.95.
    """
    # A smaller step than FAST's: the targets are noisy now, and the regression averages them.
    fqe = FQE(CoinPolicy(0.75), chain_buffer(BOX), deterministic=False, **{**FAST, "learning_rate": 2e-3})
    fqe.learn(600)
    expected = np.array([[a + GAMMA * v for a in (-1.0, 1.0)] for v in (0.95, 0.5, 0.0)])
    np.testing.assert_allclose(q_table(fqe, BOX), expected, atol=0.1)


def test_deterministic_policy_is_cached() -> None:
    """A deterministic π is asked once about every next state of the dataset; a stochastic one at every step."""
    buffer = chain_buffer(BOX)
    cached, fresh = ConstantPolicy(1.0, BOX), ConstantPolicy(1.0, BOX)
    FQE(cached, buffer, **FAST).learn(30)
    FQE(fresh, buffer, deterministic=False, **FAST).learn(30)
    assert cached.rows == buffer.buffer_size
    assert fresh.calls == 30 and fresh.rows == 30 * FAST["batch_size"]


def test_episode_starts() -> None:
    """Starts: the first row of each env column, and every row after a done (time-limit ends included)."""
    buffer = ReplayBuffer(10, OBS_SPACE, BOX, device="cpu", n_envs=2)  # 5 rows of 2 columns
    dones = [[0, 0], [1, 0], [0, 1], [0, 0], [1, 0]]
    for row, done in enumerate(dones):
        timeout = [{"TimeLimit.truncated": bool(d and row == 2)} for d in done]
        buffer.add(np.zeros((2, 4)), np.zeros((2, 4)), np.zeros((2, 1)), np.zeros(2), np.array(done), timeout)
    # flattened order: row * 2 + column; starts at rows 0 (both), row 2 column 0, row 3 column 1
    np.testing.assert_array_equal(episode_starts(buffer), [0, 1, 4, 7])
    # a wrapped buffer starts at its oldest row, pos
    buffer.add(np.zeros((2, 4)), np.zeros((2, 4)), np.zeros((2, 1)), np.zeros(2), np.array([0, 0]), [{}, {}])
    assert buffer.full and buffer.pos == 1
    np.testing.assert_array_equal(episode_starts(buffer), [0, 2, 3, 4, 7])


def test_evaluated_policy_tensor_path_matches_predict() -> None:
    """π's batched tensor call gives predict's actions, scaled: a squashing policy (BCQ with its fixed latents)
    and a policy acting in env units that predict clips (PPO's Gaussian mean on Pendulum, bounds ±2)."""
    buffer = fill_random_buffer("Pendulum-v1", 64)
    obs = buffer.observations[:64, 0]
    low, high = buffer.action_space.low, buffer.action_space.high
    bcq = BCQ("MlpPolicy", None, replay_buffer=buffer, policy_kwargs={"net_arch": [16]}, seed=0)
    ppo = PPO("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [16]}, seed=0)
    with th.no_grad():  # push PPO's mean outside the bounds, so that predict's clipping matters
        ppo.policy.action_net.bias.fill_(3.0)
    for model in (bcq, ppo):
        evaluated = EvaluatedPolicy(model, buffer.observation_space, buffer.action_space)
        assert evaluated._torch_policy is model.policy
        actions, _ = model.predict(obs, deterministic=True)
        expected = 2.0 * (np.clip(actions, low, high) - low) / (high - low) - 1.0
        np.testing.assert_allclose(evaluated(th.as_tensor(obs)).numpy(), expected, atol=1e-6)
    assert EvaluatedPolicy(ppo, buffer.observation_space, buffer.action_space)(th.as_tensor(obs)).max() == 1.0


def test_save_load_and_bad_input(tmp_path) -> None:
    buffer = chain_buffer(BOX)
    policy = ConstantPolicy(1.0, BOX)
    fqe = FQE(policy, buffer, **FAST)
    fqe.learn(50)
    fqe.save(tmp_path / "fqe.zip")
    loaded = FQE.load(tmp_path / "fqe.zip", policy=policy, replay_buffer=buffer)
    assert loaded.estimate() == fqe.estimate()
    np.testing.assert_array_equal(q_table(loaded, BOX), q_table(fqe, BOX))
    with pytest.raises(ValueError, match="no policy to evaluate"):
        FQE.load(tmp_path / "fqe.zip", replay_buffer=buffer).estimate()
    with pytest.raises(ValueError, match="acts in Discrete"):
        FQE(ConstantPolicy(1, DISCRETE), buffer, **FAST)
    with pytest.raises(TypeError, match="predict"):
        FQE(object(), buffer, **FAST)


def test_estimates_outside_the_rewards_bounds_are_flagged() -> None:
    """
    A diverged FQE (seen on Hopper-v5 for a policy far from the data: 1e5 against a true 34) is flagged: the
    bounds are the dataset's rewards summed at γ, with 0 inside (an episode may end at once), and either estimate
    outside them raises the warning, which the report prints.
    """
    buffer = chain_buffer(BOX)
    buffer.rewards[: buffer.buffer_size] = np.abs(buffer.rewards[: buffer.buffer_size]) + 1.0  # all 2: bounds [0, 20]
    fqe = FQE(ConstantPolicy(1.0, BOX), buffer, **FAST)
    fqe.learn(1)
    estimate = fqe.estimate()
    assert estimate.value_bounds == pytest.approx((0.0, 20.0))
    inside = dataclasses.replace(estimate, initial_state_value=19.0, state_action_value=0.5)
    assert not inside.out_of_bounds and "WARNING" not in report(inside)
    for field, value in (("initial_state_value", 20.5), ("state_action_value", -0.5)):
        outside = dataclasses.replace(inside, **{field: value})
        assert outside.out_of_bounds
        assert "WARNING: outside [0.000, 20.000]" in report(outside)


def test_fqe_of_a_saved_model_and_the_command_line(tmp_path, capsys) -> None:
    """FQE of a saved BC from its .zip, through the command line, with the Monte Carlo value and the gap."""
    data = tmp_path / "pendulum"
    make_random("Pendulum-v1", 400, data, seed=0, progress_bar=False)
    bc = BC("MlpPolicy", None, replay_buffer=data, policy_kwargs={"net_arch": [16]}, seed=0)
    bc.learn(20)
    bc.save(tmp_path / "bc.zip")
    fqe = FQE(str(tmp_path / "bc.zip"), str(data), **{**FAST, "gamma": 0.99})
    assert fqe.evaluated_name == "BC" and fqe.dataset_path == str(data)
    args = ["fqe", "--model", str(tmp_path / "bc.zip"), "--dataset", str(data), "--steps", "40"]
    args += [
        "--net-arch",
        "16",
        "--true-value",
        "--samples",
        "4",
        "--mc-steps",
        "30",
        "--save",
        str(tmp_path / "f.zip"),
    ]
    assert evaluate_main(args) == 0
    out = capsys.readouterr().out
    assert "FQE of BC" in out and "2 initial states" in out
    lines = {line.split()[0]: line.split() for line in out.splitlines() if "gap" in line}
    for words in lines.values():
        fqe_value, true_value = float(words[words.index("FQE") + 1]), float(words[words.index("true") + 1])
        gap = float(words[words.index("gap") + 1])
        assert gap == pytest.approx(fqe_value - true_value, abs=2e-3)
    assert set(lines) == {"initial", "state-action"}
    assert FQE.load(tmp_path / "f.zip").num_timesteps == 40
    with pytest.raises(SystemExit):  # the saved FQE exists: refused without --overwrite
        evaluate_main(args)
    assert "exists" in capsys.readouterr().err
