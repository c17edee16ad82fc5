"""Small seeded learning tests: the paper's claims that a small batch can show, each in seconds.

Two batches of hand-written controllers, with their simulator states for Appendix C's true values:

- *noisy*: InvertedPendulum-v5 driven by a linear controller that balances the pole for the full 1000 steps, with
  half of its actions replaced by uniformly random ones (Batch 4's noisy demonstrator, in the extreme): its
  episodes last 16 steps on average;
- *expert*: Pendulum-v1 driven by an energy-shaping swing-up with a PD balance at the top (about -160 per episode,
  a uniformly random policy about -1200), with no noise (Batch 3, imitation): one action per state.

γ = 0.9 gives values a horizon of tens of steps, so that they settle within a couple of thousand iterations. The
margins: what is asserted holds with a wide margin for the seeds here, and a wrong sign (the rewards negated), a
frozen target or a critic that extrapolates fails it.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_bcq import BC, BCQ, DiscretizedDQN, OfflineDDPG
from sb3_bcq.datasets.simstate import capture, describe, restore
from sb3_bcq.evaluation.true_values import TrueValueEstimator

pytestmark = pytest.mark.expensive

NOISY_ENV = "InvertedPendulum-v5"
EXPERT_ENV = "Pendulum-v1"
GAINS = np.array([1.0, 10.0, 1.0, 1.0])  # u = K·(x, θ, ẋ, θ̇): balances for 1000 steps from every reset
GAMMA = 0.9
NET = {"net_arch": [64, 64]}

Batch = tuple[ReplayBuffer, list, float]


class NoisyController:
    """The balancing controller, with a uniformly random action (in [-3, 3]) at half of the steps."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> float:
        if self.rng.random() < 0.5:
            return float(self.rng.uniform(-3.0, 3.0))
        return float(np.clip(GAINS @ obs, -3.0, 3.0))


def swing_up(obs: np.ndarray) -> float:
    """Pendulum-v1: pump energy toward the upright's (θ̈ = 15 sin θ + 3u), then a PD controller near the top."""
    angle, velocity = np.arctan2(obs[1], obs[0]), obs[2]
    if abs(angle) < 0.6:
        return float(np.clip(-(10.0 * angle + 2.0 * velocity), -2.0, 2.0))
    energy = 0.5 * velocity**2 + 15.0 * np.cos(angle)
    return float(np.clip(0.5 * (15.0 - energy) * (1.0 if velocity >= 0 else -1.0), -2.0, 2.0))


def collect(env_id: str, size: int, act: Callable[[np.ndarray], float], high: float) -> Batch:
    """
    ``size`` transitions of a controller, stored as SB3 stores them (actions scaled to [-1, 1], time-limit ends not
    terminal), the simulator state before each, and the average return of the batch's complete episodes.
    """
    env = gym.make(env_id)
    spec = describe(env)
    buffer = ReplayBuffer(size, env.observation_space, env.action_space, device="cpu")
    states, returns, total = [], [], 0.0
    obs, _ = env.reset(seed=0)
    for _ in range(size):
        states.append(capture(env, spec))
        action = act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(np.array([action]))
        total += reward
        buffer.add(
            obs[None], next_obs[None], np.array([[action / high]]), np.array([reward]),
            np.array([terminated or truncated]), [{"TimeLimit.truncated": truncated and not terminated}],
        )  # fmt: skip
        if terminated or truncated:
            returns.append(total)
            total, (obs, _) = 0.0, env.reset()
        else:
            obs = next_obs
    return buffer, states, float(np.mean(returns))


@pytest.fixture(scope="module")
def noisy_batch() -> Batch:
    return collect(NOISY_ENV, 5000, NoisyController(seed=0), high=3.0)


@pytest.fixture(scope="module")
def expert_batch() -> Batch:
    return collect(EXPERT_ENV, 2000, swing_up, high=2.0)


def trained(cls: type, buffer: ReplayBuffer, env_id: str, iterations: int, sign: float = 1.0):
    th.set_num_threads(1)
    data = copy.deepcopy(buffer)
    data.rewards *= sign
    kwargs = {} if cls is BC else {"gamma": GAMMA}
    model = cls("MlpPolicy", env_id, replay_buffer=data, policy_kwargs=NET, seed=0, device="cpu", **kwargs)
    return model.learn(iterations)


def average_return(model, env_id: str) -> float:
    """Five episodes from seeded resets, acting as the paper does (fresh latents for BCQ)."""
    env = Monitor(gym.make(env_id))
    env.reset(seed=100)
    return evaluate_policy(model, env, n_eval_episodes=5, deterministic=model.paper_deterministic)[0]


def true_value(model, batch: Batch, env_id: str) -> tuple[float, float]:
    """Appendix C's true value at 32 batch pairs (rollouts cut at 100 steps: γ^100 < 3e-5) and Q at the same pairs."""
    buffer, states, _ = batch

    def restore_pair(env: gym.Env, index: int) -> None:
        restore(env, *states[index])

    estimator = TrueValueEstimator(lambda: gym.make(env_id), None, n_pairs=32, max_steps=100, restore=restore_pair)
    estimate = estimator.estimate(model, buffer, GAMMA)
    estimator.close()
    return estimate.mean, estimate.q_mean


@pytest.fixture(scope="module")
def bcq(noisy_batch: Batch) -> BCQ:
    # 3000 iterations: with the VAE's error in env units (the author's, InvertedPendulum's ±3 weighing it 9x), BCQ
    # reached 93 at 1500 iterations and 1000 at 2250 and 3000 (seed 0); with the error in [-1, 1], 1000 at 1500.
    return trained(BCQ, noisy_batch[0], NOISY_ENV, 3000)


def test_bcq_outperforms_the_noisy_demonstrator_and_the_wrong_sign_does_not(noisy_batch: Batch, bcq: BCQ) -> None:
    """Figure 4: "BCQ ... is able to strongly outperform the performance of the noisy demonstrator"."""
    assert noisy_batch[2] < 30
    assert average_return(bcq, NOISY_ENV) >= 300  # 10x the batch; the controller itself reaches 1000
    wrong_sign = trained(BCQ, noisy_batch[0], NOISY_ENV, 3000, sign=-1.0)
    assert average_return(wrong_sign, NOISY_ENV) <= 100


def test_bcq_values_track_their_true_value(noisy_batch: Batch, bcq: BCQ) -> None:
    """Figure 3's value panels: BCQ's estimate stays near the true value of its policy (γ = 0.9: at most 10)."""
    true, q = true_value(bcq, noisy_batch, NOISY_ENV)
    assert true > 5 and 0.3 <= q / true <= 1.5


def test_ddpg_and_dqn_extrapolate_on_an_experts_batch_where_bc_imitates(expert_batch: Batch) -> None:
    """
    Section 3.2 and Figure 2's imitation panel: on an expert's batch, one action per state, DDPG's (and the
    discretized DQN's, Section 5) value estimates exceed the true values of their policies, which fail; BC imitates
    (Section 5: "behavioral cloning unsurprisingly performs the best"). Pendulum's rewards are never positive, so a
    positive estimate is extrapolation by construction.
    """
    buffer, _, batch_return = expert_batch
    assert batch_return > -200 and buffer.rewards.max() <= 0.0
    ddpg = trained(OfflineDDPG, buffer, EXPERT_ENV, 1000)
    ddpg_true, ddpg_q = true_value(ddpg, expert_batch, EXPERT_ENV)
    assert ddpg_q > ddpg_true + 10.0 and ddpg_q > -1.0
    assert average_return(ddpg, EXPERT_ENV) <= -900
    dqn = trained(DiscretizedDQN, buffer, EXPERT_ENV, 2000)
    dqn_true, dqn_q = true_value(dqn, expert_batch, EXPERT_ENV)
    assert dqn_q > dqn_true + 5.0
    bc = trained(BC, buffer, EXPERT_ENV, 2000)
    assert average_return(bc, EXPERT_ENV) >= -600  # the expert: about -160; random: about -1200
