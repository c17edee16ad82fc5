"""Plain transition arrays made into a dataset: checked, actions scaled to [-1, 1], in an SB3 ``ReplayBuffer``.

Every source from outside the package (logged arrays, Minari, D4RL files) goes through :func:`transitions_buffer`,
so that each is checked the same way and each error names the source, the field and what is wrong: arrays of
different lengths, an empty dataset, NaN or inf (field and count), done flags that are not 0/1, an action space
that is not a Box, an observation space SB3's buffers cannot hold, observations outside their Discrete,
MultiDiscrete or MultiBinary space, actions outside the action space. Observations of a Dict space come as a
mapping of arrays, one per key, and go into SB3's ``DictReplayBuffer``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.envs import scale_action
from sb3_bcq.common.errors import DatasetError
from sb3_bcq.common.observations import (
    SUPPORTED_OBSERVATIONS,
    buffer_array,
    buffer_shape,
    empty_buffer,
    field_key,
    observation_fields,
    observation_range_problem,
    observation_space_problem,
)

# The arrays of a dataset in the order of from_arrays' arguments; ``timeouts`` is optional (default: none).
TRANSITION_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def infer_box(values: np.ndarray, dtype: Any = None) -> spaces.Box:
    """
    The smallest Box that holds the data: per dimension, its minimum and maximum.

    :param values: (n, *shape) samples
    :param dtype: the Box's dtype (None: the data's floating dtype, float32 for integers)
    :return: the space
    """
    values = np.asarray(values)
    if dtype is None:
        dtype = values.dtype if np.issubdtype(values.dtype, np.floating) else np.float32
    return spaces.Box(values.min(axis=0).astype(dtype), values.max(axis=0).astype(dtype), dtype=dtype)


def _as_flags(name: str, values: np.ndarray, source: str) -> np.ndarray:
    """0/1 (or bool) flags as float32, refusing anything else."""
    values = np.asarray(values).reshape(len(values), -1)
    if values.shape[1] != 1:
        raise DatasetError(f"{source}: {name} must hold one flag per transition, got shape {values.shape}")
    values = values[:, 0]
    if values.dtype != np.bool_:
        bad = int(np.count_nonzero((values != 0) & (values != 1)))
        if bad:
            raise DatasetError(f"{source}: {name} must be 0/1 (or bool), {bad} values are not")
    return values.astype(np.float32)


def _check_numbers(arrays: dict[str, np.ndarray], source: str) -> None:
    """Refuse arrays of strings, objects or dates: only numbers (and flags) are transitions."""
    for name, values in arrays.items():
        if not (np.issubdtype(values.dtype, np.number) or values.dtype == np.bool_):
            raise DatasetError(f"{source}: {name} hold values of dtype {values.dtype}, not numbers")
        if np.issubdtype(values.dtype, np.complexfloating):
            raise DatasetError(f"{source}: {name} hold complex numbers (dtype {values.dtype}), not real ones")


def _check_finite(arrays: dict[str, np.ndarray], source: str) -> None:
    for name, values in arrays.items():
        if not (np.issubdtype(values.dtype, np.floating) or np.issubdtype(values.dtype, np.complexfloating)):
            continue
        bad = int(values.size - np.count_nonzero(np.isfinite(values)))
        if bad:
            raise DatasetError(f"{source}: {name} hold {bad} non-finite values (NaN or inf)")


def _check_actions_inside(actions: np.ndarray, space: spaces.Box, source: str) -> None:
    """Refuse actions outside the space (float32 rounding at the bounds allowed)."""
    slack = 1e-6 * np.maximum(1.0, np.maximum(np.abs(space.low), np.abs(space.high)))
    outside = (actions < space.low - slack) | (actions > space.high + slack)
    count = int(np.count_nonzero(np.any(outside, axis=1)))
    if count:
        raise DatasetError(
            f"{source}: {count} actions lie outside the action space {space} (the data ranges over "
            f"[{float(actions.min()):g}, {float(actions.max()):g}]): give the env's action space, or none to infer it "
            "from the data"
        )


def _check_spaces(
    observation_space: spaces.Space, action_space: spaces.Space, source: str
) -> tuple[spaces.Space, spaces.Box]:
    """
    :return: the two spaces, once the observation space is known to be one SB3's buffers hold and the action space
        a Box of finite bounds of positive width
    """
    if not isinstance(action_space, spaces.Box):
        raise DatasetError(
            f"{source}: the action space {action_space} is not a Box: these datasets hold continuous actions, which "
            "are stored scaled to [-1, 1] from the Box's bounds"
        )
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise DatasetError(f"{source}: the action space {action_space} has infinite bounds: actions cannot be scaled")
    flat = action_space.high - action_space.low
    if np.any(flat <= 0):
        dims = np.flatnonzero(flat.reshape(-1) <= 0).tolist()
        raise DatasetError(
            f"{source}: the action space {action_space} has no width in dimension(s) {dims} (low == high, e.g. an "
            "action constant in the data): give the env's action space"
        )
    problem = observation_space_problem(observation_space)
    if problem is not None:
        raise DatasetError(
            f"{source}: the observation space {observation_space} is not one SB3's buffers hold "
            f"({SUPPORTED_OBSERVATIONS}): {problem}"
        )
    return observation_space, action_space


def _observation_arrays(observations: Any, next_observations: Any, source: str) -> dict[str, np.ndarray]:
    """The observation arrays by field: ``observations`` and ``next_observations``, or one per key of a mapping."""
    if isinstance(observations, Mapping) != isinstance(next_observations, Mapping):
        raise DatasetError(f"{source}: observations and next_observations must both be arrays or both mappings")
    if not isinstance(observations, Mapping):
        return {"observations": np.asarray(observations), "next_observations": np.asarray(next_observations)}
    if set(observations) != set(next_observations) or not observations:
        raise DatasetError(
            f"{source}: observations have the keys {sorted(observations)}, next_observations "
            f"{sorted(next_observations)}: give one array per key of the Dict space, the same keys in both"
        )
    arrays = {f"observations.{key}": np.asarray(values) for key, values in observations.items()}
    arrays.update({f"next_observations.{key}": np.asarray(next_observations[key]) for key in observations})
    return arrays


def _inferred_space(arrays: dict[str, np.ndarray]) -> spaces.Space:
    """The smallest Box per observation field (a Dict of them for keyed observations), over s and s'."""
    boxes = {
        name: infer_box(np.concatenate([values, arrays[f"next_{name}"]]))
        for name, values in arrays.items()
        if name.startswith("observations")
    }
    if "observations" in boxes:
        return boxes["observations"]
    return spaces.Dict({str(field_key(name)): box for name, box in boxes.items()})


def _stored_observations(
    arrays: dict[str, np.ndarray], observation_space: spaces.Space, size: int, source: str
) -> dict[str, np.ndarray]:
    """The observation arrays in SB3's shapes (a Discrete value as (n, 1)), each checked against its space."""
    fields = {
        **observation_fields(observation_space, "observations"),
        **observation_fields(observation_space, "next_observations"),
    }
    if set(fields) != set(arrays):
        keys = sorted(key for key in {field_key(name) for name in arrays} if key is not None)
        raise DatasetError(
            f"{source}: the observations are {'keyed ' + str(keys) if keys else 'one array'} but the observation "
            f"space is {observation_space}"
        )
    stored = {}
    for name, space in fields.items():
        values, shape = arrays[name], buffer_shape(space)
        if values.shape[1:] == () and shape == (1,):
            values = values.reshape(size, 1)  # one value per transition (a Discrete one), as SB3 stores it
        if tuple(values.shape[1:]) != shape:
            where = "" if field_key(name) is None else f" at key {field_key(name)!r}"
            raise DatasetError(
                f"{source}: {name} have shape {values.shape[1:]} but the observation space {space}{where} has shape "
                f"{shape}"
            )
        problem = observation_range_problem(name, values, space)
        if problem is not None:
            raise DatasetError(f"{source}: {problem}")
        stored[name] = values
    return stored


def transitions_buffer(
    observations: np.ndarray | Mapping[str, np.ndarray],
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray | Mapping[str, np.ndarray],
    terminals: np.ndarray,
    timeouts: np.ndarray | None = None,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    source: str = "the arrays",
) -> ReplayBuffer:
    """
    A replay buffer of plain transition arrays, in SB3's layout: observations raw, actions scaled to [-1, 1] from
    the action space (``policy.scale_action``), ``dones`` set at every episode end (terminal or time limit) and
    ``timeouts`` at time-limit ends that are not terminal, so that training bootstraps through them (Appendix D).

    :param observations: (n, *obs_shape) s; for a Dict space, a mapping of such arrays, one per key
    :param actions: (n, *action_shape) a, in the env's units
    :param rewards: (n,) r
    :param next_observations: (n, *obs_shape) s' (at an episode's end: its real last observation), keyed as
        ``observations``
    :param terminals: (n,) 0/1, the episode ended in a terminal state
    :param timeouts: (n,) 0/1, the episode was cut by a time limit (None: never)
    :param observation_space: a Box, Discrete, MultiDiscrete or MultiBinary space, or a Dict of them (None: the
        data's per-dimension bounds over s and s', a Box per key for keyed observations)
    :param action_space: a Box (None: the data's per-dimension bounds, with a warning that prints them)
    :param source: names the data in errors (a file, a Minari id)
    :return: the buffer (full, one env column, on the CPU; a ``DictReplayBuffer`` for a Dict space)
    :raises DatasetError: mismatched lengths or shapes, no transitions, non-finite values, flags that are not 0/1,
        an action space that is not a Box, an observation space SB3's buffers cannot hold, observations outside
        their space, actions outside the action space
    """
    arrays = {
        **_observation_arrays(observations, next_observations, source),
        "actions": np.asarray(actions),
        "rewards": np.asarray(rewards),
        "terminals": np.asarray(terminals),
    }
    if timeouts is not None:
        arrays["timeouts"] = np.asarray(timeouts)
    lengths = {name: (len(values) if values.ndim else 0) for name, values in arrays.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name} {length}" for name, length in lengths.items())
        raise DatasetError(f"{source}: arrays of mismatched length (one row per transition): {listed}")
    size = next(iter(lengths.values()))
    if size == 0:
        raise DatasetError(f"{source}: no transitions (the arrays are empty)")
    _check_numbers(arrays, source)
    _check_finite(arrays, source)
    observed = {name: values for name, values in arrays.items() if "observations" in name}
    for name, obs in observed.items():
        next_obs = observed.get(f"next_{name}")
        if next_obs is not None and obs.shape != next_obs.shape:
            raise DatasetError(
                f"{source}: {name} have shape {obs.shape[1:]} per transition but next_{name} {next_obs.shape[1:]}"
            )
    acts = arrays["actions"].reshape(size, -1) if arrays["actions"].ndim != 1 else arrays["actions"].reshape(size, 1)
    rewards = arrays["rewards"].reshape(size, -1)
    if rewards.shape[1] != 1:
        raise DatasetError(f"{source}: rewards must hold one value per transition, got shape {arrays['rewards'].shape}")
    if observation_space is None:
        observation_space = _inferred_space(observed)
    if action_space is None:
        action_space = infer_box(acts, np.float32)
        warnings.warn(
            f"{source}: no action bounds given, so the data's own are used: low={action_space.low.tolist()}, "
            f"high={action_space.high.tolist()}. The actions are stored scaled to [-1, 1] from these, and a model "
            "of an env with other bounds refuses the dataset: give the action space (from_arrays: action_space= or "
            "a registered env_id=; import-npz: action_low/action_high arrays or --env) when the bounds are known",
            UserWarning,
            stacklevel=3,
        )
    observation_space, action_space = _check_spaces(observation_space, action_space, source)
    observed = _stored_observations(observed, observation_space, size, source)
    if acts.shape[1] != int(np.prod(action_space.shape)):
        raise DatasetError(
            f"{source}: actions have {acts.shape[1]} dimensions but the action space {action_space} has "
            f"{int(np.prod(action_space.shape))}"
        )
    low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
    flat_space = spaces.Box(low, high, dtype=action_space.dtype)
    _check_actions_inside(acts, flat_space, source)
    terminal = _as_flags("terminals", arrays["terminals"], source)
    truncated = np.zeros(size, np.float32) if timeouts is None else _as_flags("timeouts", arrays["timeouts"], source)

    buffer = empty_buffer(size, observation_space, action_space)
    for name, values in observed.items():
        buffer_array(buffer, name)[:, 0] = values
    # Inside the space by the check above; the clip only removes float32 rounding at the bounds.
    buffer.actions[:, 0] = np.clip(scale_action(flat_space, acts), -1.0, 1.0)
    buffer.rewards[:, 0] = rewards[:, 0]
    buffer.dones[:, 0] = np.maximum(terminal, truncated)
    # A step both terminal and truncated is terminal: gymnasium's TimeLimit reports truncation only otherwise.
    buffer.timeouts[:, 0] = truncated * (1.0 - terminal)
    buffer.pos, buffer.full = 0, True
    return buffer
