"""The author's own BCQ (github.com/sfujim/BCQ), run unmodified beside ours on the same data and protocol.

The code is not part of this package: it is read from a folder holding the author's ``BCQ.py`` and ``utils.py``
(a copy of the repository made outside ours, e.g. ``git archive 115f77d | tar -x``). Two versions are known:

- ``early``, the repository's first commit (115f77d, December 2018): Algorithm 1 with a value network and its
  target, the version of the paper this package implements by default;
- ``later``, ``continuous_BCQ/`` of later commits: the clipped double-Q variant (``BCQ(..., variant=
  "clipped_double_q")`` here).

:class:`AuthorBCQ` fills the author's replay buffer with a dataset of ours (actions unscaled to env units, time-limit
ends not terminal, as the author's ``generate_buffer.py`` stores them), trains with the author's ``train()``, and
exposes what Appendix C's protocol reads (``predict`` through the author's ``select_action``, Q through the author's
critic), so that :class:`~sb3_bcq.experiments.protocol.ProtocolCallback` evaluates it exactly as it evaluates ours.

    python -m sb3_bcq.experiments.author_code --code /work/author-bcq-115f77d --dataset data/hopper-imitation \\
        --env Hopper-v5 --seed 0 --iterations 25000 --out runs/author/seed_0
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import math
import pathlib
import sys
import types
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.buffers import load_buffer, n_transitions
from sb3_bcq.common.evaluation import PAPER_EVAL_EPISODES, PAPER_EVAL_FREQ
from sb3_bcq.common.files import write_json
from sb3_bcq.common.utils import flush_denormal
from sb3_bcq.datasets.io import file_sha256, utc_now
from sb3_bcq.evaluation.q_estimates import PAPER_VALUE_BATCH
from sb3_bcq.evaluation.true_values import PAPER_TRUE_VALUE_PAIRS
from sb3_bcq.experiments.protocol import DEFAULT_TRUE_VALUE_FREQ, PAPER_VALUE_FREQ, ProtocolCallback

AUTHOR_FILES = ("BCQ.py", "utils.py")
AUTHOR_RECORD = "author.json"
# The author's settings, which both versions hard-code or default to (Table 1): γ, batch size.
AUTHOR_GAMMA = 0.99
AUTHOR_BATCH_SIZE = 100


def import_author_code(folder: str | pathlib.Path) -> tuple[types.ModuleType, types.ModuleType]:
    """
    Import the author's ``BCQ.py`` and ``utils.py`` from ``folder``. ``BCQ.py`` does ``import utils``, so ``utils``
    is registered under that name while it loads.

    :return: the two modules (BCQ, utils)
    """
    folder = pathlib.Path(folder)
    missing = [name for name in AUTHOR_FILES if not (folder / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{folder} holds no {' or '.join(missing)}: expected a copy of github.com/sfujim/BCQ")
    modules = []
    for name, alias in (("utils.py", "utils"), ("BCQ.py", "author_bcq")):
        spec = importlib.util.spec_from_file_location(alias, folder / name)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[alias] = module
        spec.loader.exec_module(module)
        modules.append(module)
    return modules[1], modules[0]


class _AuthorQ:
    """Q(s, a) of the author's (first) critic, from SB3-scaled actions: the ``policy.q_value`` the protocol reads."""

    def __init__(self, critic: Any, max_action: float) -> None:
        self.critic, self.max_action = critic, max_action

    def q_value(self, obs: th.Tensor, scaled_actions: th.Tensor) -> th.Tensor:
        q = self.critic.q1 if hasattr(self.critic, "q1") else self.critic
        return q(obs.float(), scaled_actions.float() * self.max_action)


class AuthorBCQ:
    """
    The author's BCQ agent on a dataset of ours, with the attributes Appendix C's protocol reads.

    :param code: the folder with the author's ``BCQ.py`` and ``utils.py``
    :param dataset: the dataset (a folder, ``.npz``/``.pkl``, or an SB3 buffer), actions scaled to [-1, 1]
    :param seed: seeds numpy's and torch's global generators, as the author's ``main.py`` does
    """

    # The author's select_action samples fresh latents at every call (Eq. 9), whatever predict() is asked.
    paper_deterministic = False

    def __init__(self, code: str | pathlib.Path, dataset: Any, seed: int = 0) -> None:
        self.code = pathlib.Path(code)
        bcq, utils = import_author_code(self.code)
        self.replay_buffer: ReplayBuffer = load_buffer(dataset)
        self.dataset_path = None if isinstance(dataset, ReplayBuffer) else str(dataset)
        space = self.replay_buffer.action_space
        if not isinstance(space, spaces.Box) or not np.allclose(space.low, -space.high):
            raise ValueError(
                f"the author's code scales actions by one max_action: it needs a symmetric Box, got {space}"
            )
        self.max_action = float(space.high.flat[0])
        self.seed, self.gamma, self.device = seed, AUTHOR_GAMMA, th.device("cpu")
        self.num_timesteps, self._total_timesteps = 0, 0
        np.random.seed(seed)
        th.manual_seed(seed)
        obs_dim, action_dim = int(np.prod(self.replay_buffer.obs_shape)), int(self.replay_buffer.action_dim)
        parameters = inspect.signature(bcq.BCQ).parameters
        self.version = "later" if "device" in parameters else "early"
        if self.version == "later":
            self.device = getattr(bcq, "device", th.device("cpu"))
            self.agent = bcq.BCQ(obs_dim, action_dim, self.max_action, self.device)
            self.author_buffer = self._later_buffer(utils, obs_dim, action_dim)
        else:
            self.device = getattr(bcq, "device", th.device("cpu"))
            self.agent = bcq.BCQ(obs_dim, action_dim, self.max_action)
            self.author_buffer = self._early_buffer(utils)
        self.policy = _AuthorQ(self.agent.critic, self.max_action)

    def _transitions(self) -> dict[str, np.ndarray]:
        buffer, size = self.replay_buffer, n_transitions(self.replay_buffer)
        rows = buffer.buffer_size if buffer.full else buffer.pos
        flat = {
            name: getattr(buffer, name)[:rows].reshape(size, -1)
            for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
        }
        # The author's generate_buffer.py stores a time-limit end as not done (Appendix D).
        flat["terminal"] = flat["dones"] * (1.0 - flat["timeouts"])
        flat["actions"] = flat["actions"] * self.max_action
        return flat

    def _early_buffer(self, utils: types.ModuleType) -> Any:
        data = self._transitions()
        replay = utils.ReplayBuffer()
        # One (s, s', a, r, d) tuple per transition, as its add() expects; r and d as 0-d arrays, which its
        # np.array(..., copy=False) takes without a copy under NumPy 2.
        for s, s2, a, r, d in zip(
            data["observations"], data["next_observations"], data["actions"], data["rewards"], data["terminal"],
            strict=True,
        ):  # fmt: skip
            replay.add((s, s2, a, np.array(r[0]), np.array(d[0])))
        return replay

    def _later_buffer(self, utils: types.ModuleType, obs_dim: int, action_dim: int) -> Any:
        data = self._transitions()
        size = data["rewards"].shape[0]
        replay = utils.ReplayBuffer(obs_dim, action_dim, self.device, max_size=size)
        replay.state[:] = data["observations"]
        replay.action[:] = data["actions"]
        replay.next_state[:] = data["next_observations"]
        replay.reward[:] = data["rewards"]
        replay.not_done[:] = 1.0 - data["terminal"]
        replay.ptr, replay.size = 0, size
        return replay

    def train(self, iterations: int) -> None:
        """Run the author's ``train()`` for ``iterations`` iterations (batch 100, γ 0.99, τ 0.005: its defaults)."""
        self.agent.train(self.author_buffer, iterations=iterations, batch_size=AUTHOR_BATCH_SIZE)
        self.num_timesteps += iterations

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ):
        """
        The author's ``select_action`` (Eq. 9 with fresh latents, one state at a time) over a batch, in env units.
        ``deterministic`` is ignored: the author's policy always samples its candidates anew.
        """
        del state, episode_start, deterministic  # the author's policy has no deterministic mode
        obs = np.asarray(observation)
        batched = obs.ndim > len(self.replay_buffer.obs_shape)
        rows = obs if batched else obs[None]
        actions = np.stack([np.asarray(self.agent.select_action(np.asarray(row))) for row in rows])
        return (actions if batched else actions[0]), None

    def get_env(self) -> None:
        """No training env: the protocol makes its own evaluation envs."""
        return None


def run(
    code: str | pathlib.Path,
    dataset: str | pathlib.Path,
    env_id: str,
    out: str | pathlib.Path,
    iterations: int,
    seed: int = 0,
    protocol: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """
    Train the author's BCQ on a dataset for ``iterations`` iterations under Appendix C's protocol, writing
    ``evaluations.npz``, ``values.npz`` and ``author.json`` (the code's files and their SHA-256, the version, the
    settings) into ``out``.

    :param protocol: :class:`~sb3_bcq.experiments.protocol.ProtocolCallback` arguments (default: Appendix C's)
    :return: the record written to ``author.json``
    """
    out = pathlib.Path(out)
    settings = {
        "eval_freq": PAPER_EVAL_FREQ,
        "n_eval_episodes": PAPER_EVAL_EPISODES,
        "value_freq": PAPER_VALUE_FREQ,
        "value_batch_size": PAPER_VALUE_BATCH,
        "true_value_freq": DEFAULT_TRUE_VALUE_FREQ,
        "n_true_value_pairs": PAPER_TRUE_VALUE_PAIRS,
        **(protocol or {}),
    }
    with flush_denormal():
        model = AuthorBCQ(code, dataset, seed)
        model._total_timesteps = iterations
        callback = ProtocolCallback(out, env_id=env_id, dataset=dataset, **settings)
        # AuthorBCQ stands in for an SB3 model: it has what ProtocolCallback reads of one.
        callback.init_callback(cast(BaseAlgorithm, model))
        # The author's train() runs a block of iterations at once: blocks end at every step a record is due.
        freqs = [settings[key] for key in ("eval_freq", "value_freq", "true_value_freq") if settings[key]]
        block = math.gcd(*freqs) if freqs else iterations
        callback.on_training_start({}, {})
        while model.num_timesteps < iterations:
            model.train(min(block, iterations - model.num_timesteps))
            callback.on_step()
        callback.on_training_end()
    record = {
        "code": str(pathlib.Path(code).resolve()),
        "files": {name: file_sha256(pathlib.Path(code) / name) for name in AUTHOR_FILES},
        "version": model.version,
        "env_id": env_id,
        "dataset": str(dataset),
        "seed": seed,
        "iterations": iterations,
        "protocol": settings,
        "finished": utc_now(),
    }
    write_json(out / AUTHOR_RECORD, record)
    return record


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_bcq.experiments.author_code",
        description="Train the author's BCQ (a copy of github.com/sfujim/BCQ) on a dataset of ours under Appendix C's "
        "protocol.",
    )
    parser.add_argument("--code", required=True, help="the folder with the author's BCQ.py and utils.py")
    parser.add_argument("--dataset", required=True, help="a dataset folder or .npz/.pkl buffer")
    parser.add_argument("--env", required=True, help="the env id (evaluation and true values)")
    parser.add_argument("--out", required=True, help="the run folder")
    parser.add_argument("--iterations", type=int, required=True, help="training iterations")
    parser.add_argument("--seed", type=int, default=0, help="seed of numpy and torch (default: 0)")
    parser.add_argument("--true-value-freq", type=int, default=DEFAULT_TRUE_VALUE_FREQ, help="true value every N")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    record = run(
        args.code, args.dataset, args.env, args.out, args.iterations, args.seed,
        {"true_value_freq": args.true_value_freq},
    )  # fmt: skip
    print(f"author's BCQ ({record['version']}) trained {args.iterations} iterations; results in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
