"""The runs that pin every algorithm's numbers to those of commit e78584a (issue 28, item 2).

Each case builds one algorithm at a fixed seed on a fixed random dataset, trains it for ``N_ITERATIONS`` gradient
steps through the public API only (``learn``), and returns what the run produced: every ``train/`` value the logger
dumped after each step, and the policy's parameters and buffers in ``state_dict`` order. ``python -m
tests.equivalence_cases OUT.npz`` writes them; ``tests/test_equivalence.py`` reruns each case and compares with the
file recorded from e78584a (``tests/data/equivalence_e78584a.npz``), so that a redesign that changes a number fails.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger

from sb3_bcq.common.threads import THREADS_VARIABLE
from tests.conftest import DumpedRows, fill_random_buffer

N_ITERATIONS = 200
SMALL = {"net_arch": [16, 16]}


def _run(model: Any, iterations: int = N_ITERATIONS) -> dict[str, np.ndarray]:
    writer = DumpedRows()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(iterations, log_interval=1)
    return _result(writer.rows, model.policy)


def _result(rows: list[dict[str, float]], policy: th.nn.Module) -> dict[str, np.ndarray]:
    out = {}
    for key in sorted({k for row in rows for k in row}):
        out[f"loss:{key}"] = np.array([row.get(key, np.nan) for row in rows], dtype=np.float64)
    for name, tensor in policy.state_dict().items():
        if tensor.is_floating_point():
            out[f"param:{name}"] = tensor.detach().cpu().numpy().copy()
    return out


def _pendulum() -> Any:
    return fill_random_buffer("Pendulum-v1", 300, seed=3)


def _cartpole() -> Any:
    """300 CartPole-v1 transitions of uniformly random actions, stored as indices, time-limit ends as timeouts."""
    env = gym.make("CartPole-v1")
    buffer = ReplayBuffer(300, env.observation_space, env.action_space, device="cpu")
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=3)
    for _ in range(300):
        action = int(rng.integers(env.action_space.n))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        infos = [{"TimeLimit.truncated": truncated and not terminated}]
        buffer.add(obs, next_obs, np.array([action]), np.array([reward]), np.array([terminated or truncated]), infos)
        obs = env.reset()[0] if terminated or truncated else next_obs
    return buffer


# e78584a measured the VAE's reconstruction error in [-1, 1]; the default since is the author's env units (4x on
# Pendulum's ±2 bounds), so the cases that pin e78584a's numbers ask for its units.
E78584A = {"vae_action_units": "scaled"}


def bcq_value() -> dict[str, np.ndarray]:
    from sb3_bcq import BCQ

    kwargs = {**SMALL, "vae_net_arch": [16, 16]}
    model = BCQ(
        "MlpPolicy", "Pendulum-v1", replay_buffer=_pendulum(), batch_size=32, policy_kwargs=kwargs, seed=0, **E78584A
    )
    return _run(model)


def bcq_value_next() -> dict[str, np.ndarray]:
    from sb3_bcq import BCQ

    kwargs = {**SMALL, "vae_net_arch": [16, 16], "vae_weight_decay": 1e-3}
    model = BCQ(
        "MlpPolicy",
        "Pendulum-v1",
        replay_buffer=_pendulum(),
        batch_size=32,
        value_states="next",
        vae_reconstruction="sum",
        **E78584A,
        learning_rate=lambda progress: 1e-3 * progress,
        policy_kwargs=kwargs,
        seed=1,
    )
    return _run(model)


def bcq_clipped_double_q() -> dict[str, np.ndarray]:
    from sb3_bcq import BCQ

    kwargs = {**SMALL, "vae_net_arch": [16, 16]}
    model = BCQ(
        "MlpPolicy",
        "Pendulum-v1",
        replay_buffer=_pendulum(),
        batch_size=32,
        variant="clipped_double_q",
        policy_kwargs=kwargs,
        seed=0,
        **E78584A,
    )
    return _run(model)


def stacked_bcq() -> dict[str, np.ndarray]:
    from sb3_bcq import BCQ, StackedBCQ

    kwargs = {**SMALL, "vae_net_arch": [16, 16]}
    models = [
        BCQ(
            "MlpPolicy",
            "Pendulum-v1",
            replay_buffer=_pendulum(),
            batch_size=32,
            policy_kwargs=kwargs,
            seed=seed,
            **E78584A,
        )
        for seed in (0, 1)
    ]
    writers = []
    for model in models:
        writers.append(DumpedRows())
        model.set_logger(Logger(folder=None, output_formats=[writers[-1]]))
    StackedBCQ(models).learn(N_ITERATIONS, log_interval=1)
    out = {}
    for k, (model, writer) in enumerate(zip(models, writers, strict=True)):
        out.update({f"model{k}/{key}": value for key, value in _result(writer.rows, model.policy).items()})
    return out


def bc() -> dict[str, np.ndarray]:
    from sb3_bcq import BC

    return _run(BC("MlpPolicy", "Pendulum-v1", replay_buffer=_pendulum(), batch_size=32, policy_kwargs=SMALL, seed=0))


def vae_bc() -> dict[str, np.ndarray]:
    from sb3_bcq import VAEBC

    return _run(
        VAEBC(
            "MlpPolicy", "Pendulum-v1", replay_buffer=_pendulum(), batch_size=32, policy_kwargs=SMALL, seed=0, **E78584A
        )
    )


def discretized_dqn() -> dict[str, np.ndarray]:
    from sb3_bcq import DiscretizedDQN

    model = DiscretizedDQN(
        "MlpPolicy", "Pendulum-v1", replay_buffer=_pendulum(), batch_size=32, policy_kwargs=SMALL, seed=0
    )
    return _run(model)


def offline_td3() -> dict[str, np.ndarray]:
    from sb3_bcq import OfflineTD3

    model = OfflineTD3(
        "MlpPolicy", "Pendulum-v1", replay_buffer=_pendulum(), batch_size=32, policy_kwargs=SMALL, seed=0
    )
    return _run(model)


def discrete_bcq() -> dict[str, np.ndarray]:
    from sb3_bcq import DiscreteBCQ

    model = DiscreteBCQ(
        "MlpPolicy",
        "CartPole-v1",
        replay_buffer=_cartpole(),
        batch_size=32,
        target_update_interval=7,
        tau=1.0,
        policy_kwargs=SMALL,
        seed=0,
    )
    return _run(model)


def discrete_bc() -> dict[str, np.ndarray]:
    from sb3_bcq import DiscreteBC

    return _run(
        DiscreteBC("MlpPolicy", "CartPole-v1", replay_buffer=_cartpole(), batch_size=32, policy_kwargs=SMALL, seed=0)
    )


def offline_dqn() -> dict[str, np.ndarray]:
    from sb3_bcq import OfflineDQN

    model = OfflineDQN(
        "MlpPolicy", "CartPole-v1", replay_buffer=_cartpole(), batch_size=32, policy_kwargs=SMALL, seed=0
    )
    return _run(model)


def fqe() -> dict[str, np.ndarray]:
    from sb3_bcq import BC
    from sb3_bcq.evaluation import FQE

    data = _pendulum()
    evaluated = BC("MlpPolicy", "Pendulum-v1", replay_buffer=data, batch_size=32, policy_kwargs=SMALL, seed=5)
    evaluated.learn(50)
    return _run(FQE(evaluated, data, batch_size=32, target_update_interval=9, policy_kwargs=SMALL, seed=0))


def fqe_stochastic() -> dict[str, np.ndarray]:
    from sb3_bcq import VAEBC
    from sb3_bcq.evaluation import FQE

    data = _pendulum()
    evaluated = VAEBC(
        "MlpPolicy", "Pendulum-v1", replay_buffer=data, batch_size=32, policy_kwargs=SMALL, seed=5, **E78584A
    )
    evaluated.learn(50)
    model = FQE(evaluated, data, batch_size=32, deterministic=False, tau=0.05, policy_kwargs=SMALL, seed=0)
    return _run(model)


CASES: dict[str, Callable[[], dict[str, np.ndarray]]] = {
    case.__name__: case
    for case in (
        bcq_value,
        bcq_value_next,
        bcq_clipped_double_q,
        stacked_bcq,
        bc,
        vae_bc,
        discretized_dqn,
        offline_td3,
        discrete_bcq,
        discrete_bc,
        offline_dqn,
        fqe,
        fqe_stochastic,
    )
}


def run_case(name: str) -> dict[str, np.ndarray]:
    """
    One case, every random generator seeded the same way each time, on one torch thread: the values were recorded
    on one, and a sum split over more threads is not added in the same order.
    """
    previous = th.get_num_threads(), os.environ.get(THREADS_VARIABLE)
    os.environ[THREADS_VARIABLE] = "1"
    th.set_num_threads(1)
    th.manual_seed(0)
    np.random.seed(0)
    try:
        return CASES[name]()
    finally:
        th.set_num_threads(previous[0])
        if previous[1] is None:
            del os.environ[THREADS_VARIABLE]
        else:
            os.environ[THREADS_VARIABLE] = previous[1]


def save_models(folder: str) -> None:
    """
    Train four small models for 100 gradient steps, save each as ``<name>_e78584a.zip`` in ``folder``, and their
    deterministic actions at 20 dataset observations in ``models_e78584a.npz`` (the model fixtures, issue 28 item 10).
    """
    from sb3_bcq import BC, BCQ, DiscreteBCQ

    th.set_num_threads(1)
    pendulum, cartpole = _pendulum(), _cartpole()
    bcq_kwargs = {**SMALL, "vae_net_arch": [16, 16]}
    models = {
        "bcq": BCQ(
            "MlpPolicy",
            "Pendulum-v1",
            replay_buffer=pendulum,
            batch_size=32,
            policy_kwargs=bcq_kwargs,
            seed=0,
            **E78584A,
        ),
        "bcq_clipped_double_q": BCQ(
            "MlpPolicy",
            "Pendulum-v1",
            replay_buffer=pendulum,
            batch_size=32,
            variant="clipped_double_q",
            policy_kwargs=bcq_kwargs,
            seed=0,
            **E78584A,
        ),
        "discrete_bcq": DiscreteBCQ(
            "MlpPolicy", "CartPole-v1", replay_buffer=cartpole, batch_size=32, policy_kwargs=SMALL, seed=0
        ),
        "bc": BC("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum, batch_size=32, policy_kwargs=SMALL, seed=0),
    }
    arrays = {}
    for name, model in models.items():
        model.learn(100)
        model.save(f"{folder}/{name}_e78584a.zip")
        obs = (cartpole if name == "discrete_bcq" else pendulum).observations[:20, 0]
        arrays[f"{name}/obs"] = obs
        arrays[f"{name}/actions"] = model.predict(obs, deterministic=True)[0]
    np.savez(f"{folder}/models_e78584a.npz", **arrays)


if __name__ == "__main__":
    if sys.argv[1] == "--models":
        save_models(sys.argv[2])
        sys.exit()
    arrays = {}
    for case in CASES:
        arrays.update({f"{case}|{key}": value for key, value in run_case(case).items()})
        print(case, "done", flush=True)
    np.savez_compressed(sys.argv[1], **arrays)
