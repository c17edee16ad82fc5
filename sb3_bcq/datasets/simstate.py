"""Simulator states stored with each transition, so that a buffer's state-action pairs can be replayed.

The paper's *true* value (Appendix C) is a Monte Carlo return from a state-action pair of the buffer: put the
simulator back into state s_i, take a_i, then follow the policy until the episode ends. That needs, per transition,
the simulator state *before* the action and how far into its episode it was (the time limit cuts the return):

- MuJoCo envs (gymnasium's ``MujocoEnv``): ``qpos``, ``qvel`` and the elapsed steps; ``set_state`` restores them.
- Classic-control envs whose whole state is ``env.unwrapped.state`` = (position, velocity) (Pendulum,
  continuous Mountain Car): the same three fields, with the state split into its position and velocity halves.
- Any other env (Box2D, envs with hidden dynamics state, MuJoCo models with actuator activations) is recorded as
  not restorable, with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit

INFO_KEY = "sim_state"
MUJOCO = "mujoco"
CLASSIC = "classic_control"
# Classic-control envs whose dynamics read nothing but ``state`` = (positions, velocities), by unwrapped class name.
_CLASSIC_STATE_ENVS = {"PendulumEnv", "Continuous_MountainCarEnv"}


@dataclass(frozen=True)
class SimStateSpec:
    """
    Whether an env's simulator state can be stored and restored, and in which shapes.

    :param restorable: True when :func:`restore` can put the env back into a stored state
    :param kind: ``"mujoco"``, ``"classic_control"`` or None
    :param nq: size of ``qpos`` (positions)
    :param nv: size of ``qvel`` (velocities)
    :param reason: why the env is not restorable (empty when it is)
    """

    restorable: bool
    kind: str | None
    nq: int = 0
    nv: int = 0
    reason: str = ""

    def to_json(self) -> dict[str, Any]:
        """:return: the spec as recorded in a dataset's provenance"""
        return {
            "restorable": self.restorable,
            "kind": self.kind,
            "nq": self.nq,
            "nv": self.nv,
            "fields": ["qpos", "qvel", "elapsed_steps"] if self.restorable else [],
            "reason": self.reason,
        }


def describe(env: gym.Env) -> SimStateSpec:
    """
    :param env: a (wrapped) gymnasium env
    :return: whether and how its simulator state can be stored
    """
    base = env.unwrapped
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:  # mujoco not installed: no env can be a MujocoEnv
        pass
    else:
        if isinstance(base, MujocoEnv):
            if base.model.na > 0:
                return SimStateSpec(
                    False,
                    None,
                    reason=f"the MuJoCo model has {base.model.na} actuator activations, which are not stored",
                )
            return SimStateSpec(True, MUJOCO, int(base.model.nq), int(base.model.nv))
    if type(base).__name__ in _CLASSIC_STATE_ENVS:
        # Both keep state = (position, velocity), one coordinate each.
        return SimStateSpec(True, CLASSIC, 1, 1)
    return SimStateSpec(
        False,
        None,
        reason=f"{type(base).__name__} is neither a MuJoCo env nor a classic-control env whose state is its attribute",
    )


def _time_limit(env: gym.Env) -> TimeLimit | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit):
            return env
        env = env.env
    return None


def capture(env: gym.Env, spec: SimStateSpec) -> tuple[np.ndarray, np.ndarray, int]:
    """
    Read the env's current simulator state.

    :param env: the (wrapped) env, after ``reset``
    :param spec: its :func:`describe` result (restorable)
    :return: ``(qpos, qvel, elapsed_steps)``; elapsed_steps counts the steps already taken in the episode
    """
    base: Any = env.unwrapped  # a MujocoEnv (data) or a classic-control env (state), as spec.kind says
    if spec.kind == MUJOCO:
        qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
    else:
        state = np.asarray(base.state, dtype=np.float64).ravel()
        qpos, qvel = state[: spec.nq].copy(), state[spec.nq :].copy()
    limit = _time_limit(env)
    elapsed = int(limit._elapsed_steps) if limit is not None and limit._elapsed_steps is not None else 0
    return qpos, qvel, elapsed


def restore(env: gym.Env, qpos: np.ndarray, qvel: np.ndarray, elapsed_steps: int) -> None:
    """
    Put an env back into a stored state: the next ``step(a_i)`` reproduces transition i, time limit included.

    :param env: the (wrapped) env, already ``reset`` once (gymnasium refuses to step an env that never was)
    :param qpos: stored positions
    :param qvel: stored velocities
    :param elapsed_steps: stored number of steps already taken in the episode
    """
    spec = describe(env)
    if not spec.restorable:
        raise ValueError(f"the simulator state of {env.spec.id if env.spec else env} cannot be restored: {spec.reason}")
    base: Any = env.unwrapped  # a MujocoEnv (set_state) or a classic-control env (state), as spec.kind says
    if spec.kind == MUJOCO:
        base.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))
    else:
        base.state = np.concatenate([qpos, qvel]).astype(np.asarray(base.state).dtype)
    limit = _time_limit(env)
    if limit is not None:
        # gymnasium types the counter by the None it holds before the first reset; it is an int from then on.
        cast(Any, limit)._elapsed_steps = int(elapsed_steps)


class SimStateRecorder(gym.Wrapper):
    """
    Adds the simulator state from *before* each step to that step's ``info["sim_state"]``, as
    ``(qpos, qvel, elapsed_steps)``. Wrap it outermost (outside ``TimeLimit`` and ``Monitor``) so that the info
    travels through any SB3 VecEnv, subprocess ones included; it is absent when the env is not restorable.

    :param env: the env to record
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.sim_spec = describe(env)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        state = capture(self.env, self.sim_spec) if self.sim_spec.restorable else None
        obs, reward, terminated, truncated, info = self.env.step(action)
        if state is not None:
            info[INFO_KEY] = state
        return obs, reward, terminated, truncated, info


class SimStateBuffer:
    """
    Simulator states laid out like an SB3 replay buffer's rows: ``(buffer_size, n_envs, ...)``, row ``pos`` being
    the transition the buffer writes next.

    :param spec: the env's spec (restorable)
    :param buffer_size: rows of the replay buffer
    :param n_envs: env columns of the replay buffer
    """

    def __init__(self, spec: SimStateSpec, buffer_size: int, n_envs: int = 1) -> None:
        self.spec = spec
        self.qpos = np.zeros((buffer_size, n_envs, spec.nq), dtype=np.float64)
        self.qvel = np.zeros((buffer_size, n_envs, spec.nv), dtype=np.float64)
        self.elapsed_steps = np.zeros((buffer_size, n_envs), dtype=np.int64)

    def record(self, row: int, column: int, state: tuple[np.ndarray, np.ndarray, int]) -> None:
        """Store the state before the transition at buffer row ``row``, env column ``column``."""
        self.qpos[row, column], self.qvel[row, column], self.elapsed_steps[row, column] = state

    def extras(self, rows: int) -> dict[str, np.ndarray]:
        """
        :param rows: filled rows of the replay buffer
        :return: per-transition arrays in the buffer's flattened order (row-major, then env column)
        """
        n_envs = self.qpos.shape[1]
        return {
            "qpos": self.qpos[:rows].reshape(rows * n_envs, -1),
            "qvel": self.qvel[:rows].reshape(rows * n_envs, -1),
            "elapsed_steps": self.elapsed_steps[:rows].reshape(rows * n_envs),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """:return: the arrays, for a checkpoint"""
        return {"qpos": self.qpos, "qvel": self.qvel, "elapsed_steps": self.elapsed_steps}

    def load_state_dict(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore the arrays of :meth:`state_dict`."""
        for name in ("qpos", "qvel", "elapsed_steps"):
            expected = getattr(self, name).shape
            if arrays[name].shape != expected:
                raise ValueError(f"checkpointed {name} has shape {arrays[name].shape}, expected {expected}")
            getattr(self, name)[...] = arrays[name]


@dataclass
class SimStates:
    """
    The stored simulator states of a dataset, one per transition in the buffer's flattened order.

    :param kind: ``"mujoco"`` or ``"classic_control"``
    :param qpos: (n_transitions, nq)
    :param qvel: (n_transitions, nv)
    :param elapsed_steps: (n_transitions,)
    """

    kind: str
    qpos: np.ndarray
    qvel: np.ndarray
    elapsed_steps: np.ndarray

    def __len__(self) -> int:
        return int(self.elapsed_steps.shape[0])

    def restore(self, env: gym.Env, index: int) -> None:
        """
        Put ``env`` (reset at least once) into the state before transition ``index``.

        :param env: an env of the dataset's id
        :param index: the transition, in the buffer's flattened order
        """
        restore(env, self.qpos[index], self.qvel[index], int(self.elapsed_steps[index]))
