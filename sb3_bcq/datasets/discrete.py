"""Discrete-action datasets for Discrete BCQ, collected by SB3's own ``DQN`` (Fujimoto, Conti, Ghavamzadeh &
Pineau, 2019, "Benchmarking Batch Deep Reinforcement Learning Algorithms", Section 5).

The behavioural policy is a DQN, trained here (:func:`train_behavioral_dqn`, the authors' settings by default) or
loaded from an SB3 ``.zip``. :func:`make_discrete` runs it to collect the batch with the authors' noise: each
episode is a *low-noise* episode with probability 0.2, where the DQN acts greedily except for a random action with
probability ε_eval (0.001 on Atari, 0 elsewhere); every other episode adds uniformly random actions, drawn with
probability 0.2 - ε_eval before the low-noise policy acts, so that 0.2 is the (rounded) rate of random actions
there. The folder has the layout of every dataset of the package (see :mod:`sb3_bcq.datasets.io`): SB3's pickle,
the pickle-free ``.npz`` (with per-transition ``random_action`` and ``low_noise_episode`` flags), the provenance
and the behavioural DQN as ``behavioral_model.zip``.

Atari envs (ids such as ``BreakoutNoFrameskip-v4``, ale-py installed: the ``atari`` extra) get the authors'
preprocessing through SB3's ``AtariWrapper``: 4 frames skipped (max-pooled), 84×84 grey frames, rewards clipped to
their sign, no terminal on life loss, up to 30 no-ops at reset; then 4 frames stacked and transposed channel-first,
as SB3's DQN and ``CnnPolicy`` see them. The buffer holds what the agent sees: stacked frames and clipped rewards;
``provenance.json`` also lists the unclipped episode returns. The authors cap episodes at 27k agent steps; here the
env's own time limit applies.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_atari_env, make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecTransposeImage

from sb3_bcq.common.arguments import positive_int, probability, random_seed
from sb3_bcq.common.evaluation import EVAL_SEED_OFFSET, PAPER_EVAL_EPISODES, evaluate
from sb3_bcq.common.progress import ProgressBar, progress
from sb3_bcq.common.threads import RebalanceThreads, training_threads
from sb3_bcq.common.utils import flush_denormal
from sb3_bcq.datasets.behavioral import NOISE_STREAM
from sb3_bcq.datasets.io import MODEL_NAME, check_output, file_sha256, load_provenance, write_dataset

# The authors' discrete_BCQ/main.py.
PAPER_LOW_NOISE_PROB = 0.2  # low_noise_p: the probability that an episode is a low-noise one
PAPER_RANDOM_ACTION_PROB = 0.2  # rand_action_p: random actions in the other episodes
ATARI_EVAL_EPSILON = 1e-3  # eval_eps on Atari: the low-noise policy's random actions
EVAL_EPSILON = 0.0  # eval_eps elsewhere
PAPER_SIZE = 1_000_000  # max_timesteps, the transitions collected
FRAME_STACK = 4
# The authors' Atari preprocessing (frame_skip 4, 84x84, no terminal on life loss, clipped rewards) in SB3's wrapper.
ATARI_WRAPPER_KWARGS: dict[str, Any] = {
    "frame_skip": 4,
    "screen_size": 84,
    "terminal_on_life_loss": False,
    "clip_reward": True,
}

# The authors' DQN settings as SB3 DQN arguments. Outside Atari: 1k uniformly random steps, then ε = 0.1 throughout,
# Adam 3e-4, batch 64, one gradient step per env step, Polyak τ 0.005 every step, 256-256 network. Atari: ε from 1
# to 0.01 over 250k steps after 20k random ones, Adam 6.25e-5 (eps 1.5e-4), batch 32, a gradient step every 4 env
# steps and a hard target copy every 8000 gradient steps (SB3 counts that interval in env steps: 4 × 8000).
BEHAVIORAL_DQN_KWARGS: dict[str, Any] = {
    "learning_starts": 1_000,
    "exploration_initial_eps": 0.1,
    "exploration_final_eps": 0.1,
    "learning_rate": 3e-4,
    "batch_size": 64,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "tau": 0.005,
    "target_update_interval": 1,
    "policy_kwargs": {"net_arch": [256, 256]},
}
ATARI_BEHAVIORAL_DQN_KWARGS: dict[str, Any] = {
    "learning_starts": 20_000,
    "exploration_initial_eps": 1.0,
    "exploration_final_eps": 0.01,
    "learning_rate": 6.25e-5,
    "batch_size": 32,
    "gamma": 0.99,
    "train_freq": 4,
    "gradient_steps": 1,
    "tau": 1.0,
    "target_update_interval": 32_000,
    "policy_kwargs": {"optimizer_kwargs": {"eps": 1.5e-4}},
}
ATARI_EXPLORATION_STEPS = 250_000  # ε decays over this many env steps (SB3 takes a fraction of the run)


def is_atari(env_id: str) -> bool:
    """
    Whether an env id is an Atari game of ale-py (registered on first use when ale-py is installed).

    :param env_id: gymnasium id
    """
    try:
        import ale_py

        gym.register_envs(ale_py)
    except ImportError:
        pass
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return False
    return "ale_py" in str(spec.entry_point)


def make_discrete_env(env_id: str, seed: int | None = None) -> VecEnv:
    """
    One env as the behavioural DQN and the offline learners see it: a monitored ``DummyVecEnv``; for Atari with
    :data:`ATARI_WRAPPER_KWARGS`, 4 stacked frames, channel first.

    :param env_id: gymnasium id with a Discrete action space
    :param seed: seed of the env
    :return: the env
    """
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"an env id must be a non-empty string, got {env_id!r}")
    atari = is_atari(env_id)
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        advice = " (Atari games need ale-py: pip install -e '.[atari]')" if "NoFrameskip" in env_id else ""
        raise ValueError(f"unknown env id {env_id!r}: {error}{advice}") from None
    env: VecEnv
    if atari:
        env = VecTransposeImage(
            VecFrameStack(make_atari_env(env_id, n_envs=1, seed=seed, wrapper_kwargs=ATARI_WRAPPER_KWARGS), FRAME_STACK)
        )
    else:
        env = make_vec_env(env_id, n_envs=1, seed=seed)
    if not isinstance(env.action_space, spaces.Discrete) or not isinstance(env.observation_space, spaces.Box):
        spaces_found = f"{env.observation_space} observations, {env.action_space} actions"
        env.close()
        raise ValueError(
            f"{env_id} needs a Discrete action space and Box observations for SB3's DQN, got {spaces_found}"
        )
    return env


def behavioral_dqn_kwargs(env_id: str, steps: int) -> dict[str, Any]:
    """
    The authors' behavioural DQN settings for an env (Atari or not), as SB3 ``DQN`` arguments.

    :param env_id: gymnasium id
    :param steps: the env steps it will be trained for (SB3 expresses ε's decay as a fraction of them)
    :return: the arguments (a fresh dict)
    """
    if not is_atari(env_id):
        return {**BEHAVIORAL_DQN_KWARGS, "policy_kwargs": dict(BEHAVIORAL_DQN_KWARGS["policy_kwargs"])}
    kwargs = {**ATARI_BEHAVIORAL_DQN_KWARGS, "policy_kwargs": dict(ATARI_BEHAVIORAL_DQN_KWARGS["policy_kwargs"])}
    kwargs["exploration_fraction"] = min(1.0, ATARI_EXPLORATION_STEPS / steps)
    return kwargs


def _evaluate(model: DQN, env_id: str, seed: int, n_eval_episodes: int) -> dict[str, Any]:
    """Greedy returns over ``n_eval_episodes`` on an env seeded ``seed + 100`` (unclipped: Monitor's)."""
    env = make_discrete_env(env_id, seed + EVAL_SEED_OFFSET)
    try:
        record = evaluate(model, env, n_eval_episodes, deterministic=True)
    finally:
        env.close()
    return {"n_episodes": n_eval_episodes, "env_seed": seed + EVAL_SEED_OFFSET, **record}


def train_behavioral_dqn(
    env_id: str,
    steps: int,
    seed: int = 0,
    dqn_kwargs: dict[str, Any] | None = None,
    progress_bar: bool = True,
    device: str = "cpu",
) -> tuple[DQN, dict[str, Any]]:
    """
    Train SB3's ``DQN`` online as the behavioural policy, with the authors' settings
    (:func:`behavioral_dqn_kwargs`) updated by ``dqn_kwargs``.

    :param env_id: gymnasium id with a Discrete action space
    :param steps: env steps to train for
    :param seed: seed of the DQN and its env
    :param dqn_kwargs: SB3 ``DQN`` arguments that replace the defaults (``policy`` too: ``"CnnPolicy"`` is the default
        on Atari)
    :param progress_bar: show SB3's progress bar
    :param device: torch device
    :return: the trained DQN and its settings as recorded
    """
    steps, seed = positive_int("steps", steps), random_seed("seed", seed)
    kwargs = {**behavioral_dqn_kwargs(env_id, steps), **(dqn_kwargs or {})}
    kwargs.setdefault("buffer_size", min(int(steps), PAPER_SIZE))
    policy = kwargs.pop("policy", "CnnPolicy" if is_atari(env_id) else "MlpPolicy")
    env = make_discrete_env(env_id, seed)
    model = DQN(policy, env, seed=seed, device=device, **kwargs)
    with training_threads(), flush_denormal():
        model.learn(int(steps), callback=[RebalanceThreads(), *([ProgressBar()] if progress_bar else [])])
    env.close()
    settings = {"algo": "stable_baselines3.DQN", "policy": policy, "steps": int(steps), "seed": seed, **kwargs}
    return model, settings


def load_behavioral_dqn(path: str | os.PathLike, env_id: str | None = None, device: str = "cpu") -> tuple[DQN, str]:
    """
    Load an SB3 DQN ``.zip`` to collect with, and check it against the env.

    :param path: the ``.zip``
    :param env_id: the env to collect in (None: the env its provenance names, ``<path>.json`` or the provenance of
        the dataset folder holding it)
    :param device: torch device
    :return: the model and the env id
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no behavioural model at {str(path)!r}")
    try:
        model = DQN.load(path, device=device, buffer_size=1)  # acting needs no replay buffer
    except Exception as error:
        raise ValueError(f"{str(path)!r} is not an SB3 DQN model: {error}") from error
    recorded = None
    if (path.parent / "provenance.json").is_file():
        recorded = load_provenance(path.parent).get("env_id")
    if env_id is None:
        if recorded is None:
            raise ValueError(f"{str(path)!r} does not record the env it was trained on: pass env_id (--env)")
        env_id = recorded
    env = make_discrete_env(env_id)
    try:
        for name in ("observation_space", "action_space"):
            if getattr(model, name) != getattr(env, name):
                raise ValueError(
                    f"the DQN was trained on another env: its {name.replace('_', ' ')} is {getattr(model, name)}, "
                    f"{env_id}'s is {getattr(env, name)}"
                )
    finally:
        env.close()
    return model, env_id


def collect_discrete(
    model: DQN,
    env_id: str,
    size: int,
    seed: int = 0,
    low_noise_prob: float = PAPER_LOW_NOISE_PROB,
    random_action_prob: float = PAPER_RANDOM_ACTION_PROB,
    low_noise_epsilon: float | None = None,
    progress_bar: bool = True,
) -> tuple[ReplayBuffer, dict[str, np.ndarray], list[float]]:
    """
    Run the behavioural DQN for ``size`` steps with the authors' episode-level noise and store every transition
    as SB3's DQN would: the action index, ``done`` at every episode end, ``TimeLimit.truncated`` at time-limit ends
    (not terminal), the real last observation as ``next_obs``.

    :param model: the behavioural DQN
    :param env_id: gymnasium id
    :param size: number of transitions
    :param seed: seed of the env and the noise
    :param low_noise_prob: probability that an episode is low-noise (0.2)
    :param random_action_prob: random actions in the other episodes (0.2)
    :param low_noise_epsilon: random actions in low-noise episodes (None: 0.001 on Atari, 0 elsewhere)
    :param progress_bar: show a progress bar
    :return: the buffer, the per-transition ``random_action`` and ``low_noise_episode`` flags, and the env's own
        (unclipped) returns of the complete episodes
    """
    if low_noise_epsilon is None:
        low_noise_epsilon = ATARI_EVAL_EPSILON if is_atari(env_id) else EVAL_EPSILON
    size, seed = positive_int("size", size), random_seed("seed", seed)
    low_noise_prob = probability("low_noise_prob", low_noise_prob)
    random_action_prob = probability("random_action_prob", random_action_prob)
    if not 0.0 <= low_noise_epsilon <= random_action_prob:
        raise ValueError(f"low_noise_epsilon must lie in [0, random_action_prob], got {low_noise_epsilon}")
    env = make_discrete_env(env_id, seed)
    assert isinstance(env.action_space, spaces.Discrete)  # make_discrete_env refused any other
    n_actions = int(env.action_space.n)
    rng = np.random.default_rng([seed, NOISE_STREAM])
    buffer = ReplayBuffer(size, env.observation_space, env.action_space, device="cpu", n_envs=1)
    random_action = np.zeros(size, dtype=bool)
    low_noise_episode = np.zeros(size, dtype=bool)
    env_returns: list[float] = []
    # make_discrete_env's observations are Boxes, which a VecEnv returns as arrays.
    obs = cast(np.ndarray, env.reset())
    low_noise = rng.random() < low_noise_prob
    for step in progress(range(size), desc="discrete", disable=not progress_bar, unit="step"):
        # The authors' order: a noisy episode's extra random action first, then the low-noise policy's own.
        extra = 0.0 if low_noise else random_action_prob - low_noise_epsilon
        random_action[step] = rng.random() < extra or rng.random() < low_noise_epsilon
        low_noise_episode[step] = low_noise
        if random_action[step]:
            action = np.array([rng.integers(n_actions)])
        else:
            action = model.predict(obs, deterministic=True)[0]
        step_obs, reward, done, infos = env.step(action)
        next_obs = cast(np.ndarray, step_obs)
        real_next = infos[0]["terminal_observation"][None] if done[0] else next_obs
        buffer.add(obs, real_next, action, reward, done, infos)
        if done[0]:
            if "episode" in infos[0]:
                env_returns.append(float(infos[0]["episode"]["r"]))
            low_noise = rng.random() < low_noise_prob
        obs = next_obs  # a VecEnv resets itself: next_obs is already the new episode's first observation
    env.close()
    return buffer, {"random_action": random_action, "low_noise_episode": low_noise_episode}, env_returns


def make_discrete(
    out: str | os.PathLike,
    env_id: str | None = None,
    steps: int | None = None,
    expert: str | os.PathLike | None = None,
    size: int = PAPER_SIZE,
    seed: int = 0,
    low_noise_prob: float = PAPER_LOW_NOISE_PROB,
    random_action_prob: float = PAPER_RANDOM_ACTION_PROB,
    low_noise_epsilon: float | None = None,
    dqn_kwargs: dict[str, Any] | None = None,
    n_eval_episodes: int = PAPER_EVAL_EPISODES,
    overwrite: bool = False,
    progress_bar: bool = True,
    device: str = "cpu",
) -> tuple[pathlib.Path, dict[str, Any]]:
    """
    A discrete-action dataset: train SB3's DQN for ``steps`` env steps (or load ``expert``), evaluate it, then
    collect ``size`` transitions with :func:`collect_discrete` and write the dataset folder.

    :param out: the dataset folder
    :param env_id: gymnasium id (with ``expert``: None for the env its provenance names)
    :param steps: env steps to train the DQN for (exactly one of ``steps`` and ``expert``)
    :param expert: an SB3 DQN ``.zip`` to collect with instead of training one
    :param size: transitions to collect (the authors: 1M)
    :param seed: seed of the DQN, the env and the noise; the evaluation env is seeded ``seed + 100``
    :param low_noise_prob: probability of a low-noise episode (0.2)
    :param random_action_prob: random actions in the other episodes (0.2)
    :param low_noise_epsilon: random actions in low-noise episodes (None: 0.001 on Atari, 0 elsewhere)
    :param dqn_kwargs: SB3 ``DQN`` arguments replacing the authors' settings (training only)
    :param n_eval_episodes: greedy episodes of the DQN's evaluation, recorded in the provenance (0: none)
    :param overwrite: replace an existing folder
    :param progress_bar: show progress bars
    :param device: torch device
    :return: the folder and its provenance
    """
    if (steps is None) == (expert is None):
        raise ValueError("pass exactly one of steps (train a DQN) and expert (a DQN .zip to collect with)")
    size = positive_int("size", size)
    out = check_output(out, overwrite, folder=True)
    if expert is not None:
        model, env_id = load_behavioral_dqn(expert, env_id, device)
        behavioral: dict[str, Any] = {
            "algo": "stable_baselines3.DQN",
            "path": str(expert),
            "sha256": file_sha256(expert),
        }
    else:
        if env_id is None:
            raise ValueError("training a DQN needs env_id (--env)")
        assert steps is not None  # exactly one of steps and expert, checked above
        model, behavioral = train_behavioral_dqn(env_id, steps, seed, dqn_kwargs, progress_bar, device)
    behavioral["evaluation"] = _evaluate(model, env_id, seed, n_eval_episodes) if n_eval_episodes > 0 else None
    behavioral["file"] = MODEL_NAME
    if low_noise_epsilon is None:
        low_noise_epsilon = ATARI_EVAL_EPSILON if is_atari(env_id) else EVAL_EPSILON
    buffer, extras, env_returns = collect_discrete(
        model, env_id, size, seed, low_noise_prob, random_action_prob, low_noise_epsilon, progress_bar
    )
    provenance = {
        "env_id": env_id,
        "kind": "discrete",
        "paper": "Fujimoto, Conti, Ghavamzadeh & Pineau (2019), Benchmarking Batch Deep RL Algorithms, Section 5",
        "noise": {
            "low_noise_prob": low_noise_prob,
            "random_action_prob": random_action_prob,
            "low_noise_epsilon": low_noise_epsilon,
            "random_action": "uniform over the Discrete actions",
            "random_actions_taken": int(extras["random_action"].sum()),
            "low_noise_transitions": int(extras["low_noise_episode"].sum()),
        },
        "atari": {"wrapper": ATARI_WRAPPER_KWARGS, "frame_stack": FRAME_STACK} if is_atari(env_id) else None,
        "seeds": {"dqn": seed if expert is None else None, "env": seed, "noise": [seed, NOISE_STREAM]},
        "env_returns": {
            "note": "the env's own returns (Monitor, unclipped on Atari) of the complete episodes collected",
            "count": len(env_returns),
            "mean": float(np.mean(env_returns)) if env_returns else None,
            "returns": env_returns,
        },
        "sim_state": {"restorable": False, "reason": "discrete-action datasets record no simulator states"},
        "behavioral": behavioral,
    }
    with tempfile.TemporaryDirectory() as tmp:
        model_file = pathlib.Path(tmp) / MODEL_NAME
        model.save(model_file)
        write_dataset(out, buffer, provenance, extras, overwrite=overwrite, model_file=model_file)
    return out, load_provenance(out)
