"""One task of a grid, carried out in its own process: ``python -m sb3_bcq.experiments task FOLDER``.

The process reads ``FOLDER/task.json`` (:class:`~sb3_bcq.experiments.planning.Task`), writes only inside
``FOLDER``, and exits when the grid process that started it is gone. A dataset task calls :mod:`sb3_bcq.datasets`
(whose checkpoints let a retry resume), a training run is the zoo front end (``sb3_bcq.train``) with the protocol
attached through its config, and a concurrent cell is :func:`~sb3_bcq.datasets.concurrent.run_concurrent` with
that cell's one learner.
"""

from __future__ import annotations

import os
import pathlib
import shutil
from typing import Any

import torch as th
import yaml

from sb3_bcq.algorithms import offline_algorithm
from sb3_bcq.common.buffers import MINARI_PREFIX
from sb3_bcq.common.files import read_json, write_text
from sb3_bcq.common.threads import THREADS_VARIABLE
from sb3_bcq.datasets.collected import make_imitation, make_noisy_expert, make_random
from sb3_bcq.datasets.concurrent import OfflineLearner, run_concurrent
from sb3_bcq.datasets.experts import train_experts
from sb3_bcq.datasets.fixed import make_fixed
from sb3_bcq.datasets.io import file_sha256
from sb3_bcq.datasets.training import train_behavioral
from sb3_bcq.experiments.author_code import run as run_author_code
from sb3_bcq.experiments.folders import TASK_NAME
from sb3_bcq.experiments.lifetime import exit_with_parent
from sb3_bcq.experiments.planning import GridError, Task
from sb3_bcq.experiments.protocol import BehavioralProtocolCallback, ConcurrentProtocolCallback

ZOO_CONFIG_NAME = "zoo_config.yml"


def dataset_source(root: pathlib.Path, dataset: str) -> str:
    """A run's dataset: a task folder of the grid (relative to its root), or a dataset made elsewhere (an absolute
    folder or ``minari:<id>``, the grid's ``datasets``)."""
    return dataset if dataset.startswith(MINARI_PREFIX) else str(root / dataset)


def zoo_argv(task: Task, folder: pathlib.Path, root: pathlib.Path) -> list[str]:
    """The arguments of ``python -m sb3_bcq.train`` for a training run."""
    params = task.params
    threads = max(1, int(task.num_cpus))
    return [
        "--algo", params["algo"],
        "--env", params["env_id"],
        "--dataset", dataset_source(root, params["dataset"]),
        "--seed", str(params["seed"]),
        "-f", str(folder / "zoo"),
        "-conf", str(folder / ZOO_CONFIG_NAME),
        "--eval-freq", "-1",  # the protocol callback evaluates (on an env seeded apart from training)
        "--device", params["device"],
        "--num-threads", str(threads),
        "--verbose", "1",
    ]  # fmt: skip


def _write_zoo_config(task: Task, folder: pathlib.Path, root: pathlib.Path) -> None:
    """The training run's zoo config: the planned block, with the protocol attached as the zoo's ``callback``."""
    params = task.params
    block = dict(params["zoo"])
    callback = {
        "log_path": str(folder),
        "env_id": params["env_id"],
        "dataset": dataset_source(root, params["dataset"]),
        **params["protocol"],
    }
    block["callback"] = [{"sb3_bcq.experiments.protocol.ProtocolCallback": callback}]
    write_text(folder / ZOO_CONFIG_NAME, yaml.safe_dump({params["env_id"]: block}, sort_keys=True))


def _root_of(folder: pathlib.Path, path: str) -> pathlib.Path:
    root = folder
    for _ in pathlib.PurePosixPath(path).parts:
        root = root.parent
    return root


def learner_factory(params: dict[str, Any]) -> OfflineLearner:
    """
    The learner of a concurrent cell, from its zoo config block: the block's policy (offline DDPG's is
    ``PaperDDPGPolicy``) and constructor arguments, and the cell's seed offset, so that the learner does not start
    from the behavioural DDPG's own initial weights (Section 3.2 attributes the concurrent gap to "small differences
    in the initial policies"; with one seed and one architecture, offline DDPG's would be identical).

    :param params: the concurrent task's parameters
    :return: the learner factory
    """
    # The zoo extra reads the config block (policy names as rl_zoo3 resolves them, the keys its manager consumes);
    # only training and concurrent tasks need it, and sb3_bcq.zoo imports rl_zoo3 as it loads.
    from sb3_bcq.zoo import MANAGER_KEYS, policy_class

    algo_class = offline_algorithm(params["algo"])
    block = dict(params["learner"])
    policy = block.pop("policy", "MlpPolicy")
    return OfflineLearner(
        algo_class,
        params["env_id"],
        seed=params["seed"] + params["learner_seed_offset"],
        policy=policy if policy == "MlpPolicy" else policy_class(algo_class, policy),
        device=params.get("device", "cpu"),
        kwargs={key: value for key, value in block.items() if key not in MANAGER_KEYS},
    )


def _run_concurrent(folder: pathlib.Path, params: dict[str, Any], behavioral: dict[str, Any]) -> None:
    env_id, seed, steps = params["env_id"], params["seed"], params["steps"]
    settings = dict(params["protocol"])
    eval_freq, n_eval_episodes = settings.pop("eval_freq"), settings.pop("n_eval_episodes")
    callback = ConcurrentProtocolCallback(folder / "protocol", env_id, steps, seed, **settings)
    deterministic = settings.get("deterministic")
    run_concurrent(
        env_id,
        steps,
        folder / "concurrent",
        learners={params["algo"]: learner_factory(params)},
        seed=seed,
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
        eval_deterministic=deterministic,
        callback=callback,
        **behavioral,
    )


def _run_author_code(folder: pathlib.Path, params: dict[str, Any], root: pathlib.Path) -> None:
    """The author's BCQ on the cell's dataset, refused when the code differs from the one planned."""
    code = pathlib.Path(params["code"])
    found = {name: file_sha256(code / name) if (code / name).is_file() else None for name in params["code_sha256"]}
    if found != params["code_sha256"]:
        raise GridError(f"the author's code in {code} is not the code this grid planned with (SHA-256 differ)")
    run_author_code(
        code, dataset_source(root, params["dataset"]), params["env_id"], folder, params["iterations"], params["seed"],
        params["protocol"],
    )  # fmt: skip


def _expert_selection(params: dict[str, Any]) -> dict[str, Any]:
    """
    ``keep_best``, ``eval_freq`` and ``algo`` of an expert task or of the experts' selection (absent: the final model
    of the paper's DDPG).
    """
    return {key: params[key] for key in ("keep_best", "eval_freq", "algo") if key in params}


def _select_experts(task: Task, folder: pathlib.Path, root: pathlib.Path) -> None:
    """Gather the expert tasks' models into one experts folder and rank them (``train_experts`` reuses them)."""
    params = task.params
    out = folder / "experts"
    out.mkdir(parents=True, exist_ok=True)
    for dep in task.deps:
        for item in (root / dep).glob("seed_*"):
            if item.suffix in (".zip", ".json") and item.is_file():
                shutil.copyfile(item, out / item.name)
    train_experts(
        params["env_id"],
        params["steps"],
        out,
        n_seeds=params["n_experts"],
        keep=params["keep"],
        first_seed=params["first_seed"],
        progress_bar=False,
        **_expert_selection(params),
    )


def run_task(folder: str | os.PathLike) -> None:
    """
    Carry out the task described by ``folder/task.json`` in this process (``python -m sb3_bcq.experiments task``).

    :param folder: the task folder
    """
    folder = pathlib.Path(folder).resolve()
    data = read_json(folder / TASK_NAME)
    if data is None:
        raise GridError(f"{folder} has no readable {TASK_NAME}")
    task = Task.from_json(data)
    root = _root_of(folder, task.path)
    params = task.params
    exit_with_parent()
    # The grid's share of the cores is the task's thread count: every training run of the task keeps it.
    os.environ[THREADS_VARIABLE] = str(max(1, int(task.num_cpus)))
    th.set_num_threads(max(1, int(task.num_cpus)))
    if task.kind == "train":
        # The zoo extra: only training runs need rl_zoo3 (sb3_bcq.train imports it as it loads).
        from sb3_bcq.train import main as train_main

        _write_zoo_config(task, folder, root)
        train_main(zoo_argv(task, folder, root))
        return
    if task.kind == "author_train":
        _run_author_code(folder, params, root)
        return

    behavioral = {
        "net_arch": params.get("net_arch"),
        "learning_starts": params.get("learning_starts"),
        "checkpoint_freq": params.get("checkpoint_freq", 0),
        "progress_bar": False,
        "device": params.get("device", "cpu"),
    }
    env_id = params["env_id"]
    if task.kind == "fixed_data":
        callback = BehavioralProtocolCallback(
            folder / "behavioral", env_id, params["steps"], params["seed"], **params["protocol"]
        )
        make_fixed(env_id, params["steps"], folder / "dataset", seed=params["seed"], callback=callback, **behavioral)
    elif task.kind == "expert":
        train_behavioral(
            env_id,
            params["steps"],
            folder / f"seed_{params['seed']}.zip",
            seed=params["seed"],
            n_eval_episodes=params["n_eval_episodes"],
            **_expert_selection(params),
            **behavioral,
        )
    elif task.kind == "experts":
        _select_experts(task, folder, root)
    elif task.kind in ("imitation_data", "noisy_data"):
        make = make_imitation if task.kind == "imitation_data" else make_noisy_expert
        experts = root / params["experts"] / "experts"
        make(
            experts,
            params["size"],
            folder / "dataset",
            env_id=env_id,
            seed=params["seed"],
            rank=params["rank"],
            progress_bar=False,
        )
    elif task.kind == "random_data":
        make_random(env_id, params["size"], folder / "dataset", seed=params["seed"], progress_bar=False)
    elif task.kind == "concurrent":
        _run_concurrent(folder, params, behavioral)
    else:
        raise GridError(f"unknown task kind {task.kind!r}")
