"""The true value of a policy: Monte Carlo returns from a dataset's restored simulator states (Appendix C).

- **Restored** (``kind = "restored"``): state-action pairs sampled from the buffer; the simulator is put back into
  each state (the datasets' stored simulator states, :mod:`sb3_bcq.datasets.simstate`), the stored action taken,
  then the policy followed to the end of the episode, the time limit counted from the stored elapsed steps; the
  discounted return with the algorithm's γ. The envs step in lockstep with one batched ``predict`` per step
  (:func:`rollout_returns`). Beside it, Q at the same pairs, so that the two are directly comparable.
- **Fallback** for envs that cannot be restored (``kind = "start_state"``): the discounted return of the policy
  from fresh env resets, next to Q(s₀, π(s₀)) at those start states: the true value of the start-state
  distribution, not of buffer pairs. (The discounted return of the rest of a dataset episode would estimate the
  behaviour policy's value, not the learned policy's, so it is not used.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.buffers import n_transitions
from sb3_bcq.common.envs import box_action_space, scale_action, unscale_action
from sb3_bcq.common.evaluation import paper_deterministic
from sb3_bcq.evaluation.q_estimates import VALUE_STREAM, buffer_pairs, q_estimate, sample_indices

if TYPE_CHECKING:
    # For the annotations only: importing sb3_bcq.evaluation should not load every dataset module.
    from sb3_bcq.datasets.simstate import SimStates

PAPER_TRUE_VALUE_PAIRS = 100  # "sampling 100 state-action pairs from the buffer replay"
DEFAULT_GAMMA = 0.99  # Table 1, for policies without a γ of their own

RESTORED = "restored"
START_STATE = "start_state"


def _has_time_limit(env: gym.Env) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit):
            return True
        env = env.env
    return False


def rollout_returns(
    act: Callable[[np.ndarray], np.ndarray],
    envs: Sequence[gym.Env],
    first_actions: np.ndarray,
    gamma: float,
    max_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Discounted returns of envs stepped in lockstep: each takes its first action, then the policy's, until it
    terminates, is truncated by its time limit, or has taken ``max_steps`` steps. One call of ``act`` per step serves
    every env still running.

    :param act: batched policy, observations ``(k, *obs_shape)`` -> actions ``(k, *action_shape)`` in the env's units
    :param envs: the envs, each already in its start state
    :param first_actions: ``(n, *action_shape)`` the first action of each env, in the env's units
    :param gamma: discount factor
    :param max_steps: cut each rollout after this many steps (None: to the episode's end)
    :return: discounted returns (n,), steps taken (n,), first rewards (n,)
    """
    n = len(envs)
    if max_steps is None and not all(_has_time_limit(env) for env in envs):
        raise ValueError("an env without a TimeLimit wrapper needs max_steps, or its rollout may never end")
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    first_rewards = np.zeros(n)
    discount = np.ones(n)
    active = np.ones(n, dtype=bool)
    actions = np.array(first_actions, copy=True)
    last_obs: list[Any] = [None] * n
    step = 0
    while active.any():
        running = np.flatnonzero(active)
        for j in running.tolist():
            obs, reward, terminated, truncated, _ = envs[j].step(actions[j])
            returns[j] += discount[j] * float(reward)
            if step == 0:
                first_rewards[j] = float(reward)
            lengths[j] += 1
            last_obs[j] = obs
            if terminated or truncated or (max_steps is not None and lengths[j] >= max_steps):
                active[j] = False
        discount[running] *= gamma
        step += 1
        running = np.flatnonzero(active)
        if running.size:
            actions[running] = act(np.stack([last_obs[j] for j in running]))
    return returns, lengths, first_rewards


@dataclass
class TrueValue:
    r"""
    One true-value estimate.

    :param kind: ``"restored"`` (buffer pairs, restored simulator) or ``"start_state"`` (the fallback)
    :param returns: discounted return of each rollout
    :param lengths: steps of each rollout
    :param q: Q at the same pairs (restored) or at (s₀, π(s₀)) (start_state); None without a value function
    :param indices: the buffer pairs (restored), empty for the fallback
    :param replay_error: :math:`\max |r_{replayed} - r_{stored}|` of the first steps (restored; NaN for the
        fallback): how faithfully the restored simulator reproduces the dataset
    """

    kind: str
    returns: np.ndarray
    lengths: np.ndarray
    q: np.ndarray | None
    indices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    replay_error: float = float("nan")

    @property
    def mean(self) -> float:
        """The true value: the mean discounted return."""
        return float(np.mean(self.returns))

    @property
    def q_mean(self) -> float:
        """The mean value estimate at the same pairs (NaN without a value function)."""
        return float("nan") if self.q is None else float(np.mean(self.q))


def model_policy(model: BaseAlgorithm, deterministic: bool | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """
    :param deterministic: ``predict``'s flag (None: the paper's acting,
        :func:`~sb3_bcq.common.evaluation.paper_deterministic`)
    :return: the model's policy as a batched function, observations -> actions in env units
    """
    flag = paper_deterministic(model) if deterministic is None else deterministic

    def act(obs: np.ndarray) -> np.ndarray:
        actions, _ = model.predict(obs, deterministic=flag)
        return np.asarray(actions)

    return act


class TrueValueEstimator:
    """
    Appendix C's true value of the current policy, vectorised over the sampled pairs.

    :param env_factory: makes one env (with its time limit); ``n_pairs`` of them are made once and reused
    :param states: the simulator state before each transition of the buffer (None: not restorable, the
        start-state fallback is used)
    :param n_pairs: pairs per estimate (100)
    :param max_steps: cut rollouts after this many steps (None: to the episode's end, respecting the time left)
    :param seed: seeds the pair sampler and, for the fallback, the resets
    :param restore: puts an env into the state before transition ``index`` (default: ``states.restore``); for envs
        :mod:`sb3_bcq.datasets.simstate` does not know
    """

    def __init__(
        self,
        env_factory: Callable[[], gym.Env],
        states: SimStates | None,
        n_pairs: int = PAPER_TRUE_VALUE_PAIRS,
        max_steps: int | None = None,
        seed: int = 0,
        restore: Callable[[gym.Env, int], None] | None = None,
    ) -> None:
        if n_pairs <= 0:
            raise ValueError(f"n_pairs must be positive, got {n_pairs}")
        self.env_factory = env_factory
        self.states = states
        self.n_pairs = n_pairs
        self.max_steps = max_steps
        self.seed = seed
        self.rng = np.random.default_rng([seed, VALUE_STREAM, 1])
        self.n_estimates = 0
        if restore is None and states is not None:
            restore = states.restore
        self.restore = restore
        self._envs: list[gym.Env] = []

    @property
    def kind(self) -> str:
        """``"restored"`` or ``"start_state"``."""
        return RESTORED if self.restore is not None else START_STATE

    @property
    def envs(self) -> list[gym.Env]:
        if not self._envs:
            self._envs = [self.env_factory() for _ in range(self.n_pairs)]
            for i, env in enumerate(self._envs):
                env.reset(seed=self.seed + i)  # gymnasium steps only envs reset at least once
        return self._envs

    def estimate(
        self,
        model: BaseAlgorithm,
        buffer: ReplayBuffer | None,
        gamma: float | None = None,
        available: int | None = None,
        act: Callable[[np.ndarray], np.ndarray] | None = None,
        deterministic: bool | None = None,
    ) -> TrueValue:
        """
        :param model: the algorithm (its policy is followed; its Q is recorded beside the returns)
        :param buffer: the buffer the pairs come from (restored kind)
        :param gamma: discount (None: the model's γ, else 0.99)
        :param available: transitions to draw from (None: all the buffer holds; the concurrent setting's growing
            buffer passes its current size)
        :param act: the policy to follow (None: the model's ``predict``)
        :param deterministic: ``predict``'s flag when ``act`` is None (None: the paper's acting)
        :return: the estimate
        """
        gamma = float(getattr(model, "gamma", DEFAULT_GAMMA) if gamma is None else gamma)
        act = model_policy(model, deterministic) if act is None else act
        self.n_estimates += 1
        if self.kind == START_STATE:
            return self._from_start_states(model, gamma, act)
        assert buffer is not None and self.restore is not None
        available = n_transitions(buffer) if available is None else available
        if self.states is not None and available > len(self.states):
            raise ValueError(f"the buffer has {available} transitions but only {len(self.states)} simulator states")
        indices = sample_indices(self.rng, available, self.n_pairs)
        obs, scaled, rewards = buffer_pairs(buffer, indices)
        envs = self.envs
        for env, index in zip(envs, indices, strict=True):
            self.restore(env, int(index))
        first = np.stack(
            [unscale_action(box_action_space(env), action) for env, action in zip(envs, scaled, strict=True)]
        )
        returns, lengths, first_rewards = rollout_returns(act, envs, first, gamma, self.max_steps)
        replay_error = float(np.max(np.abs(first_rewards - rewards.astype(np.float64))))
        return TrueValue(RESTORED, returns, lengths, q_estimate(model, obs, scaled), indices, replay_error)

    def _from_start_states(
        self, model: BaseAlgorithm, gamma: float, act: Callable[[np.ndarray], np.ndarray]
    ) -> TrueValue:
        envs = self.envs
        base = self.seed + 10_000 * self.n_estimates
        obs = np.stack([env.reset(seed=base + i)[0] for i, env in enumerate(envs)])
        first = act(obs)
        scaled = np.stack(
            [scale_action(box_action_space(env), action) for env, action in zip(envs, first, strict=True)]
        )
        returns, lengths, _ = rollout_returns(act, envs, first, gamma, self.max_steps)
        return TrueValue(START_STATE, returns, lengths, q_estimate(model, obs, scaled))

    def close(self) -> None:
        for env in self._envs:
            env.close()
        self._envs = []


__all__ = [
    "DEFAULT_GAMMA",
    "PAPER_TRUE_VALUE_PAIRS",
    "RESTORED",
    "START_STATE",
    "TrueValue",
    "TrueValueEstimator",
    "model_policy",
    "rollout_returns",
]
