"""Experiment grids: envs x settings x algorithms x seeds, planned as tasks and run resumably, locally or on Ray.

A grid file (YAML, examples in ``sb3_bcq/experiments/grids/``)::

    name: hopper-small
    scale: small                  # tiny, small or paper (sb3_bcq.experiments.scales)
    envs: [Hopper-v5]
    settings: [fixed, concurrent, imitation, noisy]     # and random (Appendix B)
    algorithms: [bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
    seeds: 2                      # a count (0..n-1) or a list; default: the scale's
    overrides: {iterations: 20000}                      # scale fields (optional)
    resources: {num_cpus: 1, num_gpus: 0}               # per task (Ray schedules with them)
    max_retries: 1                # a crashed task is retried this many times in one invocation

**Stages.** Datasets come first, made by :mod:`sb3_bcq.datasets` with its checkpoints: per env and seed the fixed
buffer (its behavioural DDPG evaluated on the way, :class:`~sb3_bcq.experiments.protocol.BehavioralProtocolCallback`),
the experts (one task per expert seed, then a selection task ranking them with ``train_experts``), the imitation,
noisy-expert and random datasets. Then the training runs, one folder each:
``runs/<env>/<setting>/<algo>/seed_<s>/``. Offline runs go through the zoo front end (``sb3_bcq.train`` with a
config written into the folder, the protocol attached with the zoo's ``callback:`` key); a concurrent cell is
``run_concurrent`` with that one learner, its behavioural DDPG and
:class:`~sb3_bcq.experiments.protocol.ConcurrentProtocolCallback`.

**Resuming.** A task is finished only when its folder holds ``done.json``, written atomically last (command, wall
time, commit, attempt, config hash) after the task's process exited 0 and its outputs were found. Anything else is
incomplete: it is cleared and run again, keeping only the datasets module's ``*.partial`` checkpoints and the
protocol logs they resume with (a behavioural DDPG continues from its last checkpoint; an offline run restarts).
Every task is its own subprocess (``python -m sb3_bcq.experiments task FOLDER``) that dies with its parent, holds
the folder's lock while it runs, and writes only in its folder, so a crash affects that folder alone; attempts are
counted in ``attempts.json``. A finished task whose settings differ from the grid's (another scale, edited zoo
configs) is an error, never silently mixed in.

**Backends.** ``local``: N worker threads, each running one task subprocess at a time (N = CPUs / num_cpus).
``ray``: each task a Ray task with its ``num_cpus``/``num_gpus``; ``--address`` joins a cluster (the grid folder
must then be on a file system every node sees, and ``sb3_bcq`` installed on each). Ray is imported only then.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import copy
import datetime
import difflib
import functools
import hashlib
import json
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from sb3_bcq.experiments.scales import Scale, estimate_seconds, get_scale

SETTINGS = ("fixed", "concurrent", "imitation", "noisy", "random")
"""Section 3.2's Batches 1-3, Batch 4 (robust imitation, "noisy") and Appendix B's random batch."""

SETTING_TITLES = {
    "fixed": "Final buffer",
    "concurrent": "Concurrent",
    "imitation": "Imitation",
    "noisy": "Imperfect demonstrations",
    "random": "Random batch",
}
PAPER_ALGORITHMS = ("bcq", "offline_ddpg", "dqn_discretized", "bc", "vae_bc")
DATA_KINDS = ("fixed_data", "expert", "experts", "imitation_data", "noisy_data", "random_data")
DATASET_OF_SETTING = {"fixed": "fixed", "imitation": "imitation", "noisy": "noisy", "random": "random"}

DONE_NAME = "done.json"
TASK_NAME = "task.json"
ATTEMPTS_NAME = "attempts.json"
LOCK_NAME = ".lock"
PLAN_NAME = "plan.json"
LOG_NAME = "log.txt"
ZOO_CONFIG_NAME = "zoo_config.yml"
GRID_LOCK_NAME = ".grid.lock"
# A concurrent learner's seed is the cell's seed plus this (apart from every behavioural and expert seed).
LEARNER_SEED_OFFSET = 10_000
# Exit status of a task process that found its parent gone (the grid was killed): like SIGTERM's.
ORPHANED = 143

SPEC_KEYS = {
    "name",
    "scale",
    "envs",
    "settings",
    "algorithms",
    "seeds",
    "overrides",
    "resources",
    "device",
    "max_retries",
}


class GridError(ValueError):
    """A grid that cannot be run as asked: a bad spec, or finished results of other settings in the folder."""


# --------------------------------------------------------------------------------------------------------------------
# The spec


@dataclass
class GridSpec:
    """
    What a grid runs.

    :param name: the grid's name
    :param scale: its sizes
    :param envs: gymnasium ids
    :param settings: among :data:`SETTINGS`
    :param algorithms: offline algorithms by zoo name (``bcq``, ``offline_ddpg``, ``dqn_discretized``, ``bc``,
        ``vae_bc``, ...)
    :param seeds: the seeds; seed s seeds the behavioural run, the simulator and the networks of its cells
    :param num_cpus: CPUs per task (Ray's ``num_cpus``; also the task's torch threads)
    :param num_gpus: GPUs per task (Ray's ``num_gpus``)
    :param device: torch device of the tasks (default: ``cuda`` when GPUs are requested, else ``cpu``)
    :param max_retries: retries of a crashed task within one invocation
    """

    name: str
    scale: Scale
    envs: list[str]
    settings: list[str]
    algorithms: list[str]
    seeds: list[int]
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    device: str | None = None
    max_retries: int = 1

    def __post_init__(self) -> None:
        if not self.envs:
            raise GridError(f"grid {self.name!r}: no envs")
        unknown = [setting for setting in self.settings if setting not in SETTINGS]
        if unknown or not self.settings:
            raise GridError(f"grid {self.name!r}: settings must be among {', '.join(SETTINGS)}, got {self.settings}")
        if not self.algorithms:
            raise GridError(f"grid {self.name!r}: no algorithms")
        from sb3_bcq.zoo import algorithms, is_offline

        table = algorithms()
        for algo in self.algorithms:
            if algo not in table or not is_offline(table[algo]):
                offline = sorted(name for name, cls in table.items() if is_offline(cls))
                close = difflib.get_close_matches(algo, offline, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise GridError(f"grid {self.name!r}: {algo!r} is not an offline algorithm{hint}; known: {offline}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise GridError(f"grid {self.name!r}: seeds must be distinct non-negative integers, got {self.seeds}")
        if self.num_cpus <= 0 or self.num_gpus < 0:
            raise GridError(f"grid {self.name!r}: resources need num_cpus > 0 and num_gpus >= 0")
        if self.max_retries < 0:
            raise GridError(f"grid {self.name!r}: max_retries must be non-negative")

    @property
    def task_device(self) -> str:
        return self.device or ("cuda" if self.num_gpus > 0 else "cpu")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "grid") -> GridSpec:
        """
        :param data: the grid file's mapping
        :param where: names the file in errors
        :return: the spec
        """
        if not isinstance(data, dict):
            raise GridError(f"{where}: a grid file is a mapping of keys ({', '.join(sorted(SPEC_KEYS))})")
        unknown = sorted(set(data) - SPEC_KEYS)
        if unknown:
            hints = [
                f"{key!r}"
                + (f" (did you mean {match[0]!r}?)" if (match := difflib.get_close_matches(key, SPEC_KEYS, 1)) else "")
                for key in unknown
            ]
            raise GridError(f"{where}: unknown key(s) {', '.join(hints)}; accepted: {', '.join(sorted(SPEC_KEYS))}")
        for key in ("envs", "settings", "algorithms"):
            if key not in data:
                raise GridError(f"{where}: missing key {key!r}")
        try:
            scale = get_scale(data.get("scale", "small"), data.get("overrides"))
        except ValueError as error:
            raise GridError(f"{where}: {error}") from None
        seeds = data.get("seeds", scale.n_seeds)
        if isinstance(seeds, bool) or not isinstance(seeds, int | list):
            raise GridError(f"{where}: seeds must be a count or a list of seeds, got {seeds!r}")
        seeds = list(range(seeds)) if isinstance(seeds, int) else [int(seed) for seed in seeds]
        resources = dict(data.get("resources") or {})
        stray = sorted(set(resources) - {"num_cpus", "num_gpus"})
        if stray:
            raise GridError(f"{where}: resources accepts num_cpus and num_gpus, not {', '.join(stray)}")

        def names(key: str) -> list[str]:
            value = data[key]
            return [value] if isinstance(value, str) else [str(item) for item in value]

        return cls(
            name=str(data.get("name", where)),
            scale=scale,
            envs=names("envs"),
            settings=names("settings"),
            algorithms=names("algorithms"),
            seeds=seeds,
            num_cpus=float(resources.get("num_cpus", 1.0)),
            num_gpus=float(resources.get("num_gpus", 0.0)),
            device=data.get("device"),
            max_retries=int(data.get("max_retries", 1)),
        )

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> GridSpec:
        """:return: the spec of a grid file"""
        path = pathlib.Path(path)
        if not path.is_file():
            raise GridError(f"no grid file at {str(path)!r}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as error:
            raise GridError(f"{path}: not valid YAML: {error}") from None
        return cls.from_dict(data, where=str(path))


# --------------------------------------------------------------------------------------------------------------------
# Tasks


@dataclass
class Task:
    """
    One unit of work with its own folder.

    :param path: the folder, relative to the grid's root (POSIX form)
    :param kind: ``fixed_data``, ``expert``, ``experts``, ``imitation_data``, ``noisy_data``, ``random_data``,
        ``concurrent`` or ``train``
    :param params: everything the task needs (JSON); with ``kind`` and ``deps`` it makes the config hash
    :param deps: paths of the tasks it needs finished
    :param num_cpus: CPUs it asks for
    :param num_gpus: GPUs it asks for
    :param estimate_s: rough single-core seconds (:func:`sb3_bcq.experiments.scales.estimate_seconds`)
    """

    path: str
    kind: str
    params: dict[str, Any]
    deps: list[str] = field(default_factory=list)
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    estimate_s: float = 0.0

    @property
    def config_hash(self) -> str:
        """SHA-256 of what determines the task's results (not its resources)."""
        text = json.dumps({"kind": self.kind, "params": self.params, "deps": self.deps}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def priority(self) -> tuple[int, float]:
        """Datasets first (they unblock the rest), then the longest tasks (a shorter makespan)."""
        return (0 if self.kind in DATA_KINDS else 1, -self.estimate_s)

    def to_json(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "kind": self.kind,
            "params": self.params,
            "deps": self.deps,
            "num_cpus": self.num_cpus,
            "num_gpus": self.num_gpus,
            "estimate_s": self.estimate_s,
            "config_hash": self.config_hash,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Task:
        return cls(
            data["path"],
            data["kind"],
            data["params"],
            list(data.get("deps", [])),
            float(data.get("num_cpus", 1.0)),
            float(data.get("num_gpus", 0.0)),
            float(data.get("estimate_s", 0.0)),
        )


def zoo_block(algo: str, env_id: str, scale: Scale) -> dict[str, Any]:
    """
    The zoo config block an algorithm trains with on an env (``zoo_configs/<algo>.yml``: the env's block, else
    ``default``, as rl_zoo3 looks it up), with the scale's iterations and network sizes.

    :return: the block, JSON types only
    """
    from sb3_bcq.zoo import ZOO_CONFIG_DIR, read_literal_strings, validate_hyperparams

    path = ZOO_CONFIG_DIR / f"{algo}.yml"
    if not path.is_file():
        raise GridError(f"no zoo config {path} for {algo}")
    blocks = yaml.safe_load(path.read_text())
    if env_id not in blocks and "default" not in blocks:
        raise GridError(f"{path} has neither a {env_id} nor a default block")
    block = copy.deepcopy(blocks.get(env_id, blocks.get("default")))
    block = read_literal_strings(block, f"{path.name}:{env_id}")
    block["n_timesteps"] = int(scale.iterations)
    if scale.net_arch is not None:
        block["policy_kwargs"] = {**(block.get("policy_kwargs") or {}), "net_arch": list(scale.net_arch)}
    validate_hyperparams(algo, block, f"{path.name}:{env_id}")
    try:
        json.dumps(block)
    except TypeError as error:
        raise GridError(f"{path.name}:{env_id}: the grid needs plain values in the config ({error})") from None
    return block


def protocol_params(scale: Scale) -> dict[str, Any]:
    """The protocol's settings of a scale, as :class:`~sb3_bcq.experiments.protocol.ProtocolCallback` takes them."""
    return {
        "eval_freq": scale.eval_freq,
        "n_eval_episodes": scale.n_eval_episodes,
        "value_freq": scale.value_freq,
        "value_batch_size": scale.value_batch_size,
        "true_value_freq": scale.true_value_freq,
        "n_true_value_pairs": scale.n_true_value_pairs,
        "true_value_max_steps": scale.true_value_max_steps,
    }


def _behavioral_params(scale: Scale, env_id: str, device: str) -> dict[str, Any]:
    return {
        "env_id": env_id,
        "net_arch": None if scale.net_arch is None else list(scale.net_arch),
        "learning_starts": scale.learning_starts,
        "checkpoint_freq": scale.checkpoint_freq,
        "device": device,
    }


def data_path(env_id: str, setting: str, seed: int) -> str:
    """The task folder of a setting's dataset."""
    return f"data/{env_id}/{DATASET_OF_SETTING[setting]}/seed_{seed}"


def run_path(env_id: str, setting: str, algo: str, seed: int) -> str:
    """The folder of one training run."""
    return f"runs/{env_id}/{setting}/{algo}/seed_{seed}"


def plan(spec: GridSpec) -> list[Task]:
    """
    The grid's tasks, each once, dependencies before dependents.

    :param spec: the grid
    :return: the tasks
    """
    scale, device = spec.scale, spec.task_device
    tasks: dict[str, Task] = {}

    def add(path: str, kind: str, params: dict[str, Any], deps: Sequence[str] = (), algo: str | None = None) -> str:
        if path not in tasks:
            estimate = estimate_seconds(kind, scale, algo)
            tasks[path] = Task(path, kind, params, list(deps), spec.num_cpus, spec.num_gpus, estimate)
        return path

    def experts(env_id: str) -> str:
        seeds = range(scale.expert_first_seed, scale.expert_first_seed + scale.n_experts)
        paths = [
            add(
                f"data/{env_id}/experts/seed_{k}",
                "expert",
                {
                    **_behavioral_params(scale, env_id, device),
                    "seed": k,
                    "steps": scale.expert_steps,
                    "n_eval_episodes": scale.n_eval_episodes,
                },
            )
            for k in seeds
        ]
        return add(
            f"data/{env_id}/experts/selected",
            "experts",
            {
                "env_id": env_id,
                "steps": scale.expert_steps,
                "n_experts": scale.n_experts,
                "keep": scale.keep_experts,
                "first_seed": scale.expert_first_seed,
            },
            paths,
        )

    for env_id in spec.envs:
        for setting in spec.settings:
            for index, seed in enumerate(spec.seeds):
                if setting == "concurrent":
                    for algo in spec.algorithms:
                        learner = zoo_block(algo, env_id, scale)
                        add(
                            run_path(env_id, setting, algo, seed),
                            "concurrent",
                            {
                                **_behavioral_params(scale, env_id, device),
                                "seed": seed,
                                "algo": algo,
                                "steps": scale.concurrent_steps,
                                "learner": learner,
                                "learner_seed_offset": LEARNER_SEED_OFFSET,
                                "protocol": protocol_params(scale),
                            },
                            algo=algo,
                        )
                    continue
                if setting == "fixed":
                    dataset = add(
                        data_path(env_id, setting, seed),
                        "fixed_data",
                        {
                            **_behavioral_params(scale, env_id, device),
                            "seed": seed,
                            "steps": scale.behavioral_steps,
                            "protocol": {
                                key: value
                                for key, value in protocol_params(scale).items()
                                if key in ("eval_freq", "n_eval_episodes", "value_freq", "value_batch_size")
                            },
                        },
                    )
                elif setting in ("imitation", "noisy"):
                    selected = experts(env_id)
                    size = scale.imitation_size if setting == "imitation" else scale.noisy_size
                    dataset = add(
                        data_path(env_id, setting, seed),
                        f"{setting}_data",
                        {
                            "env_id": env_id,
                            "seed": seed,
                            "size": size,
                            "rank": index % scale.keep_experts,
                            "experts": selected,
                        },
                        [selected],
                    )
                else:
                    dataset = add(
                        data_path(env_id, setting, seed),
                        "random_data",
                        {"env_id": env_id, "seed": seed, "size": scale.random_size},
                    )
                for algo in spec.algorithms:
                    add(
                        run_path(env_id, setting, algo, seed),
                        "train",
                        {
                            "env_id": env_id,
                            "seed": seed,
                            "algo": algo,
                            "dataset": f"{dataset}/dataset",
                            "zoo": zoo_block(algo, env_id, scale),
                            "protocol": protocol_params(scale),
                            "device": device,
                        },
                        [dataset],
                        algo=algo,
                    )
    return list(tasks.values())


# --------------------------------------------------------------------------------------------------------------------
# Task folders: state, outputs, clearing


def _read_json(path: pathlib.Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def write_json(path: pathlib.Path, data: Any) -> None:
    """Write JSON atomically (temporary file, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=str) + "\n")
    os.replace(tmp, path)


def done_record(root: pathlib.Path, task: Task) -> dict[str, Any] | None:
    """:return: the task's ``done.json``, or None when it is not finished"""
    return _read_json(root / task.path / DONE_NAME)


def is_done(root: pathlib.Path, path: str) -> bool:
    """Whether the task folder ``path`` holds a ``done.json``."""
    return (root / path / DONE_NAME).is_file()


def missing_outputs(task: Task, folder: pathlib.Path) -> list[str]:
    """What a task must have written, and has not."""
    params = task.params
    if task.kind == "train":
        wanted = ["evaluations.npz"] if params["protocol"]["eval_freq"] else []
        models = list((folder / "zoo" / params["algo"]).glob(f"*/{params['env_id']}.zip"))
        missing = [name for name in wanted if not (folder / name).is_file()]
        return missing + ([] if models else [f"zoo/{params['algo']}/*/{params['env_id']}.zip"])
    wanted = {
        "fixed_data": ["dataset/provenance.json"],
        "imitation_data": ["dataset/provenance.json"],
        "noisy_data": ["dataset/provenance.json"],
        "random_data": ["dataset/provenance.json"],
        "expert": [f"seed_{params.get('seed')}.zip"],
        "experts": ["experts/experts.json"],
        "concurrent": ["concurrent/run.json"],
    }[task.kind]
    return [name for name in wanted if not (folder / name).exists()]


def _kept_on_retry(task: Task) -> tuple[str, ...]:
    """What a retry keeps besides the bookkeeping: the datasets module's checkpoints and the logs they resume."""
    if task.kind == "fixed_data":
        return ("dataset.partial", "behavioral")
    if task.kind == "concurrent":
        return ("concurrent.partial", "protocol")
    if task.kind == "expert":
        return (f"seed_{task.params['seed']}.zip.partial",)
    return ()


def clear_folder(task: Task, folder: pathlib.Path) -> None:
    """
    Empty an unfinished task folder for a new attempt. With the same settings as before, the checkpoints (and the
    logs they resume) stay; with other settings, only the bookkeeping does.
    """
    previous = _read_json(folder / TASK_NAME)
    same = previous is not None and previous.get("config_hash") == task.config_hash
    keep = {LOCK_NAME, ATTEMPTS_NAME, LOG_NAME, *(_kept_on_retry(task) if same else ())}
    for item in folder.iterdir() if folder.is_dir() else ():
        if item.name in keep:
            continue
        if item.is_dir() and not item.is_symlink():
            shutil.rmtree(item)
        else:
            item.unlink()


@contextlib.contextmanager
def _locked(path: pathlib.Path, blocking: bool = False) -> Iterator[int | None]:
    """An exclusive ``flock`` on ``path``; yields its descriptor, or None when another process holds it."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield None
            return
        yield fd
    finally:
        os.close(fd)


def is_running(folder: pathlib.Path) -> bool:
    """Whether a task process holds the folder's lock now."""
    if not (folder / LOCK_NAME).exists():
        return False
    with _locked(folder / LOCK_NAME) as fd:
        return fd is None


@functools.lru_cache(maxsize=1)
def source_commit() -> dict[str, Any]:
    """The git commit of the package's checkout (None outside one) and whether it had uncommitted changes."""
    folder = pathlib.Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(folder), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(folder), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": bool(status.strip())}


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def task_command(folder: pathlib.Path) -> list[str]:
    """The subprocess that runs a task."""
    return [sys.executable, "-m", "sb3_bcq.experiments", "task", str(folder)]


def zoo_argv(task: Task, folder: pathlib.Path, root: pathlib.Path) -> list[str]:
    """The arguments of ``python -m sb3_bcq.train`` for a training run."""
    params = task.params
    threads = max(1, int(task.num_cpus))
    return [
        "--algo", params["algo"],
        "--env", params["env_id"],
        "--dataset", str(root / params["dataset"]),
        "--seed", str(params["seed"]),
        "-f", str(folder / "zoo"),
        "-conf", str(folder / ZOO_CONFIG_NAME),
        "--eval-freq", "-1",  # the protocol callback evaluates (on an env seeded apart from training)
        "--device", params["device"],
        "--num-threads", str(threads),
        "--verbose", "1",
    ]  # fmt: skip


def _write_zoo_config(task: Task, folder: pathlib.Path, root: pathlib.Path) -> None:
    params = task.params
    block = dict(params["zoo"])
    callback = {
        "log_path": str(folder),
        "env_id": params["env_id"],
        "dataset": str(root / params["dataset"]),
        **params["protocol"],
    }
    block["callback"] = [{"sb3_bcq.experiments.protocol.ProtocolCallback": callback}]
    tmp = folder / f".{ZOO_CONFIG_NAME}.tmp"
    tmp.write_text(yaml.safe_dump({params["env_id"]: block}, sort_keys=True))
    os.replace(tmp, folder / ZOO_CONFIG_NAME)


def _record_attempt(folder: pathlib.Path, entry: dict[str, Any], update: bool = False) -> int:
    attempts = (_read_json(folder / ATTEMPTS_NAME) or {}).get("attempts", [])
    if update and attempts:
        attempts[-1].update(entry)
    else:
        attempts.append(entry)
    write_json(folder / ATTEMPTS_NAME, {"attempts": attempts})
    return len(attempts)


# The task processes this process is waiting on, so that an interrupted grid can stop them.
_CHILDREN: set[subprocess.Popen] = set()
_CHILDREN_LOCK = threading.Lock()


def terminate_children() -> None:
    """Ask every running task process of this process to stop (their checkpoints stay for the next run)."""
    with _CHILDREN_LOCK:
        for process in _CHILDREN:
            with contextlib.suppress(OSError):
                process.terminate()


def execute_task(task_data: dict[str, Any], root: str) -> dict[str, Any]:
    """
    Run one task in its folder as a subprocess and, when it succeeds with its outputs, write ``done.json``.

    Called in a worker thread (local backend) or as a Ray task; everything it needs comes in its arguments.

    :param task_data: :meth:`Task.to_json`
    :param root: the grid's root folder (absolute, seen by this machine)
    :return: ``path``, ``ok``, ``rc``, ``wall_s``, ``reason``, ``attempt``
    """
    task = Task.from_json(task_data)
    root_path = pathlib.Path(root)
    folder = root_path / task.path
    folder.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"path": task.path, "ok": False, "rc": None, "wall_s": 0.0, "reason": "", "attempt": 0}
    if (folder / DONE_NAME).is_file():
        return {**result, "ok": True, "reason": "already done"}
    with _locked(folder / LOCK_NAME) as fd:
        if fd is None:
            return {**result, "reason": "busy: another process runs this task"}
        clear_folder(task, folder)
        write_json(folder / TASK_NAME, task.to_json())
        if task.kind == "train":
            _write_zoo_config(task, folder, root_path)
        command = task_command(folder)
        attempt = _record_attempt(folder, {"started": _now(), "host": socket.gethostname(), "pid": os.getpid()})
        result["attempt"] = attempt
        threads = str(max(1, int(task.num_cpus)))
        env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}
        start = time.perf_counter()
        with open(folder / LOG_NAME, "a") as log:
            log.write(f"\n===== attempt {attempt}, {_now()}, {socket.gethostname()}: {' '.join(command)}\n")
            log.flush()
            # The lock's descriptor goes to the child: the folder stays locked while it lives, even if we die.
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, pass_fds=(fd,))
            _record_attempt(folder, {"task_pid": process.pid}, update=True)
            with _CHILDREN_LOCK:
                _CHILDREN.add(process)
            try:
                rc = process.wait()
            except BaseException:
                process.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=30)
                raise
            finally:
                with _CHILDREN_LOCK:
                    _CHILDREN.discard(process)
        wall = time.perf_counter() - start
        missing = missing_outputs(task, folder) if rc == 0 else []
        ok = rc == 0 and not missing
        reason = "" if ok else (f"exit status {rc}" if rc != 0 else f"missing outputs: {', '.join(missing)}")
        _record_attempt(folder, {"finished": _now(), "rc": rc, "wall_s": round(wall, 1), "reason": reason}, True)
        result.update(rc=rc, wall_s=wall, reason=reason)
        if not ok:
            return result
        record = {
            "path": task.path,
            "kind": task.kind,
            "command": command,
            "wall_time_s": round(wall, 2),
            "finished": _now(),
            "attempt": attempt,
            "host": socket.gethostname(),
            "config_hash": task.config_hash,
            **source_commit(),
        }
        if task.kind == "train":
            record["zoo_command"] = [sys.executable, "-m", "sb3_bcq.train", *zoo_argv(task, folder, root_path)]
        write_json(folder / DONE_NAME, record)
        result["ok"] = True
        return result


# --------------------------------------------------------------------------------------------------------------------
# Inside the task's process


def _exit_with_parent() -> None:
    """Exit when the process that started us is gone, so that a killed grid leaves no task running on."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(ORPHANED)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _root_of(folder: pathlib.Path, path: str) -> pathlib.Path:
    root = folder
    for _ in pathlib.PurePosixPath(path).parts:
        root = root.parent
    return root


def _learner_class(algo: str, policy: str, seed_offset: int) -> type:
    """
    The class ``run_concurrent`` builds a learner with. It passes ``"MlpPolicy"`` and the behavioural DDPG's seed:
    here a config naming another policy class (offline DDPG's ``PaperDDPGPolicy``) makes that class the
    ``MlpPolicy``, and the seed is offset, so that the learner does not start from the behavioural DDPG's own initial
    weights (Section 3.2 attributes the concurrent gap to "small differences in the initial policies"; with one
    seed and one architecture, offline DDPG's would be identical).
    """
    from sb3_bcq.zoo import algorithms, policy_class

    algo_class = algorithms()[algo]
    aliases = dict(getattr(algo_class, "policy_aliases", {}))
    if policy != "MlpPolicy":
        aliases["MlpPolicy"] = policy_class(algo_class, policy)

    class Learner(algo_class):  # type: ignore[misc,valid-type]
        policy_aliases = aliases

        def __init__(self, *args: Any, seed: int | None = None, **kwargs: Any) -> None:
            # SB3's load() passes no seed and restores the saved one afterwards.
            super().__init__(*args, seed=None if seed is None else seed + seed_offset, **kwargs)

    Learner.__name__ = Learner.__qualname__ = algo_class.__name__
    return Learner


def run_task(folder: str | os.PathLike) -> None:
    """
    Carry out the task described by ``folder/task.json`` in this process (``python -m sb3_bcq.experiments task``).

    :param folder: the task folder
    """
    import torch as th

    folder = pathlib.Path(folder).resolve()
    data = _read_json(folder / TASK_NAME)
    if data is None:
        raise GridError(f"{folder} has no readable {TASK_NAME}")
    task = Task.from_json(data)
    root = _root_of(folder, task.path)
    params = task.params
    _exit_with_parent()
    th.set_num_threads(max(1, int(task.num_cpus)))
    if task.kind == "train":
        from sb3_bcq.train import main as train_main

        train_main(zoo_argv(task, folder, root))
        return

    from sb3_bcq.datasets import kinds
    from sb3_bcq.experiments import protocol

    behavioral = {
        "net_arch": params.get("net_arch"),
        "learning_starts": params.get("learning_starts"),
        "checkpoint_freq": params.get("checkpoint_freq", 0),
        "progress_bar": False,
        "device": params.get("device", "cpu"),
    }
    env_id = params["env_id"]
    if task.kind == "fixed_data":
        settings = params["protocol"]
        callback = protocol.BehavioralProtocolCallback(
            folder / "behavioral", env_id, params["steps"], params["seed"], **settings
        )
        kinds.make_fixed(
            env_id, params["steps"], folder / "dataset", seed=params["seed"], callback=callback, **behavioral
        )
    elif task.kind == "expert":
        kinds.train_behavioral(
            env_id,
            params["steps"],
            folder / f"seed_{params['seed']}.zip",
            seed=params["seed"],
            n_eval_episodes=params["n_eval_episodes"],
            **behavioral,
        )
    elif task.kind == "experts":
        out = folder / "experts"
        out.mkdir(parents=True, exist_ok=True)
        for dep in task.deps:
            for item in (root / dep).glob("seed_*"):
                if item.suffix in (".zip", ".json") and item.is_file():
                    shutil.copyfile(item, out / item.name)
        kinds.train_experts(
            env_id,
            params["steps"],
            out,
            n_seeds=params["n_experts"],
            keep=params["keep"],
            first_seed=params["first_seed"],
            progress_bar=False,
        )
    elif task.kind in ("imitation_data", "noisy_data"):
        make = kinds.make_imitation if task.kind == "imitation_data" else kinds.make_noisy_expert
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
        kinds.make_random(env_id, params["size"], folder / "dataset", seed=params["seed"], progress_bar=False)
    elif task.kind == "concurrent":
        _run_concurrent(task, folder, behavioral)
    else:
        raise GridError(f"unknown task kind {task.kind!r}")


def _run_concurrent(task: Task, folder: pathlib.Path, behavioral: dict[str, Any]) -> None:
    from sb3_bcq.datasets import kinds
    from sb3_bcq.experiments.protocol import ConcurrentProtocolCallback
    from sb3_bcq.zoo import MANAGER_KEYS

    params = task.params
    algo, env_id, seed, steps = params["algo"], params["env_id"], params["seed"], params["steps"]
    block = dict(params["learner"])
    kinds.register_learner(algo, _learner_class(algo, block.pop("policy", "MlpPolicy"), params["learner_seed_offset"]))
    learner_kwargs = {key: value for key, value in block.items() if key not in MANAGER_KEYS}
    settings = dict(params["protocol"])
    eval_freq, n_eval_episodes = settings.pop("eval_freq"), settings.pop("n_eval_episodes")
    callback = ConcurrentProtocolCallback(folder / "protocol", env_id, steps, seed, **settings)
    kinds.run_concurrent(
        env_id,
        steps,
        folder / "concurrent",
        learners=[algo],
        seed=seed,
        eval_freq=eval_freq,
        n_eval_episodes=n_eval_episodes,
        learner_kwargs={algo: learner_kwargs},
        callback=callback,
        **behavioral,
    )


# --------------------------------------------------------------------------------------------------------------------
# Backends


class LocalBackend:
    """
    ``workers`` threads, each waiting on one task subprocess.

    :param workers: parallel tasks
    """

    name = "local"

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise GridError(f"workers must be at least 1, got {workers}")
        self.workers = workers
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="grid-worker")

    @property
    def capacity(self) -> int | None:
        return self.workers

    def submit(self, task: Task, root: pathlib.Path) -> concurrent.futures.Future:
        return self.pool.submit(execute_task, task.to_json(), str(root))

    def close(self, cancel: bool = False) -> None:
        if cancel:
            # Queued tasks are dropped; running ones are stopped, so that the worker threads can end.
            self.pool.shutdown(wait=False, cancel_futures=True)
            terminate_children()
        self.pool.shutdown(wait=True)


class RayBackend:
    """
    Each task a Ray task with its CPU and GPU needs (``ray.remote(num_cpus=..., num_gpus=...)``).

    :param address: a Ray cluster to join (``auto``, ``ray://host:10001``...); None starts a local instance unless
        this process already called ``ray.init``
    :param max_parallel: most tasks in flight at once (None: as many as are ready; Ray queues them by resources)
    """

    name = "ray"

    def __init__(self, address: str | None = None, max_parallel: int | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise GridError("--backend ray needs ray: pip install 'ray>=2.9' (or sb3_bcq[ray])") from None
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"address": address, "log_to_driver": False}
            if address is None:
                kwargs["include_dashboard"] = False
            ray.init(**kwargs)
            self.started = True
        self.remote = ray.remote(max_retries=0)(execute_task)
        self.max_parallel = max_parallel
        self.refs: list[Any] = []

    @property
    def capacity(self) -> int | None:
        return self.max_parallel

    def submit(self, task: Task, root: pathlib.Path) -> concurrent.futures.Future:
        ref = self.remote.options(num_cpus=task.num_cpus, num_gpus=task.num_gpus, name=task.path).remote(
            task.to_json(), str(root)
        )
        self.refs.append(ref)
        return ref.future()

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for ref in self.refs:
                with contextlib.suppress(Exception):
                    self.ray.cancel(ref, force=True)
        if self.started:
            self.ray.shutdown()


def make_backend(
    backend: str, workers: int | None = None, address: str | None = None, num_cpus: float = 1.0
) -> LocalBackend | RayBackend:
    """
    :param backend: ``local`` or ``ray``
    :param workers: local: parallel tasks (None: CPUs / num_cpus); ray: most tasks in flight (None: no limit)
    :param address: ray: the cluster to join
    :param num_cpus: CPUs per task, for the local default
    """
    if backend == "local":
        if address is not None:
            raise GridError("--address is for --backend ray")
        return LocalBackend(workers or max(1, int((os.cpu_count() or 1) // max(num_cpus, 1.0))))
    if backend == "ray":
        return RayBackend(address, workers)
    raise GridError(f"unknown backend {backend!r}: local or ray")


# --------------------------------------------------------------------------------------------------------------------
# Running a grid


@dataclass
class GridReport:
    """
    What one invocation did.

    :param root: the grid's folder
    :param tasks: every task of the grid
    :param skipped: tasks finished before (not run again)
    :param completed: tasks finished now
    :param failed: tasks that failed every attempt, with the last reason
    :param blocked: tasks not run because a dependency failed
    :param busy: tasks another process was running
    """

    root: pathlib.Path
    tasks: list[Task]
    skipped: list[str] = field(default_factory=list)
    completed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)
    busy: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.failed or self.blocked or self.busy)

    def summary(self) -> str:
        lines = [
            f"grid {self.root}: {len(self.tasks)} tasks; {len(self.skipped)} finished before, {len(self.completed)} "
            f"finished now, {len(self.failed)} failed, {len(self.blocked)} blocked, {len(self.busy)} busy"
        ]
        lines += [
            f"  failed  {path}: {reason} (see {self.root / path / LOG_NAME})" for path, reason in self.failed.items()
        ]
        lines += [f"  blocked {path}" for path in self.blocked]
        lines += [f"  busy    {path}" for path in self.busy]
        return "\n".join(lines)


def _update_plan(root: pathlib.Path, tasks: list[Task], spec: GridSpec | None) -> None:
    record = _read_json(root / PLAN_NAME) or {"tasks": {}, "grids": []}
    for task in tasks:
        record["tasks"][task.path] = task.to_json()
    if spec is not None:
        entry = {
            "name": spec.name,
            "scale": spec.scale.to_json(),
            "envs": spec.envs,
            "settings": spec.settings,
            "algorithms": spec.algorithms,
            "seeds": spec.seeds,
        }
        record["grids"] = [grid for grid in record.get("grids", []) if grid.get("name") != spec.name] + [entry]
    write_json(root / PLAN_NAME, record)


def planned_tasks(root: str | os.PathLike) -> list[Task]:
    """Every task ever planned in a grid folder (its ``plan.json``)."""
    record = _read_json(pathlib.Path(root) / PLAN_NAME)
    if record is None:
        raise GridError(f"{root} is not a grid folder (no {PLAN_NAME})")
    return [Task.from_json(data) for data in record["tasks"].values()]


def check_finished(root: pathlib.Path, tasks: list[Task]) -> list[str]:
    """
    :return: the paths of finished tasks
    :raises GridError: for a finished task of other settings
    """
    finished, mismatched = [], []
    for task in tasks:
        record = done_record(root, task)
        if record is None:
            continue
        if record.get("config_hash") != task.config_hash:
            mismatched.append(task.path)
        else:
            finished.append(task.path)
    if mismatched:
        raise GridError(
            f"{len(mismatched)} finished task(s) in {root} were run with other settings (scale, grid or zoo config), "
            f"e.g. {mismatched[0]}; use another output folder, or remove those folders to rerun them"
        )
    return finished


def run_grid(
    spec: GridSpec,
    root: str | os.PathLike,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    max_retries: int | None = None,
    log: Callable[[str], None] = print,
) -> GridReport:
    """
    Run a grid's unfinished tasks, dependencies first; finished ones are skipped, a failed one is retried up to
    ``max_retries`` times and its dependents are left for a later invocation.

    :param spec: the grid
    :param root: its folder (several grids may share one: equal tasks are run once)
    :param backend: ``local`` or ``ray``
    :param workers: parallel tasks (see :func:`make_backend`)
    :param address: a Ray cluster to join
    :param max_retries: retries per task (None: the spec's)
    :param log: prints progress
    :return: the report
    """
    retries = spec.max_retries if max_retries is None else max_retries
    return run_tasks(
        plan(spec),
        root,
        lambda: make_backend(backend, workers, address, spec.num_cpus),
        retries,
        log,
        spec,
    )


def run_tasks(
    tasks: list[Task],
    root: str | os.PathLike,
    backend: Callable[[], LocalBackend | RayBackend],
    max_retries: int = 1,
    log: Callable[[str], None] = print,
    spec: GridSpec | None = None,
) -> GridReport:
    """
    The scheduler behind :func:`run_grid`: skip finished tasks, submit the ready ones (datasets and long tasks
    first) as capacity allows, retry failures, block the dependents of tasks that failed for good.

    :param tasks: the tasks, each with its dependencies among them or finished
    :param root: the grid folder
    :param backend: makes the backend (only called when something is left to run)
    :param max_retries: retries per task
    :param log: prints progress
    :param spec: the grid, recorded in ``plan.json``
    :return: the report
    """
    root = pathlib.Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    name = spec.name if spec is not None else root.name
    with _locked(root / GRID_LOCK_NAME) as grid_fd:
        if grid_fd is None:
            raise GridError(f"another grid process is running in {root}; wait for it or stop it first")
        report = GridReport(root, tasks, skipped=check_finished(root, tasks))
        _update_plan(root, tasks, spec)
        pending = {task.path: task for task in tasks if task.path not in report.skipped}
        if not pending:
            log(f"grid {name}: all {len(tasks)} tasks finished before")
            return report
        done = set(report.skipped)
        attempts: dict[str, int] = {}
        runner = backend()
        log(
            f"grid {name}: {len(pending)} of {len(tasks)} tasks to run on {runner.name} "
            f"(~{sum(task.estimate_s for task in pending.values()) / 3600:.1f} CPU-hours estimated)"
        )
        running: dict[concurrent.futures.Future, Task] = {}
        cancel = False
        try:
            while pending or running:
                ready = sorted(
                    (task for task in pending.values() if all(dep in done for dep in task.deps)),
                    key=lambda task: task.priority,
                )
                for task in ready:
                    if runner.capacity is not None and len(running) >= runner.capacity:
                        break
                    del pending[task.path]
                    running[runner.submit(task, root)] = task
                if not running:
                    # Nothing can start: what is left waits on failed or busy tasks.
                    report.blocked += sorted(pending)
                    break
                finished, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
                for future in finished:
                    task = running.pop(future)
                    try:
                        outcome = future.result()
                    except Exception as error:  # the worker itself failed (not the task's process)
                        outcome = {"ok": False, "reason": f"{type(error).__name__}: {error}"}
                    if outcome["ok"]:
                        done.add(task.path)
                        report.completed.append(task.path)
                        log(f"  done    {task.path} ({outcome.get('wall_s', 0.0):.0f} s)")
                    elif str(outcome.get("reason", "")).startswith("busy"):
                        report.busy.append(task.path)
                        log(f"  busy    {task.path}: {outcome['reason']}")
                    else:
                        attempts[task.path] = attempts.get(task.path, 0) + 1
                        if attempts[task.path] <= max_retries:
                            log(f"  retry   {task.path}: {outcome['reason']}")
                            pending[task.path] = task
                        else:
                            report.failed[task.path] = str(outcome["reason"])
                            log(f"  FAILED  {task.path}: {outcome['reason']}")
        except KeyboardInterrupt:
            cancel = True
            log("interrupted: finished tasks are kept; run the same command again to continue")
            raise
        finally:
            runner.close(cancel=cancel)
    return report


# --------------------------------------------------------------------------------------------------------------------
# Status


@dataclass
class TaskStatus:
    """
    :param task: the task
    :param state: ``done``, ``running``, ``incomplete`` (a folder without ``done.json``), ``pending`` (never
        started) or ``stale`` (finished with other settings than the latest plan's)
    :param attempts: attempts so far
    :param record: the finished task's ``done.json`` (wall time, commit, host), None until it is done
    """

    task: Task
    state: str
    attempts: int
    record: dict[str, Any] | None = None


def grid_status(root: str | os.PathLike) -> list[TaskStatus]:
    """:return: the state of every task planned in a grid folder"""
    root = pathlib.Path(root)
    statuses = []
    for task in planned_tasks(root):
        folder = root / task.path
        attempts = len((_read_json(folder / ATTEMPTS_NAME) or {}).get("attempts", []))
        record = done_record(root, task)
        if record is not None:
            state = "done" if record.get("config_hash") == task.config_hash else "stale"
        elif not folder.exists():
            state = "pending"
        elif is_running(folder):
            state = "running"
        else:
            state = "incomplete"
        statuses.append(TaskStatus(task, state, attempts, record))
    return statuses


def format_status(statuses: list[TaskStatus], verbose: bool = False) -> str:
    """A readable summary: counts per state and kind, the estimated remaining CPU time, and the unfinished tasks."""
    counts: dict[str, dict[str, int]] = {}
    for status in statuses:
        counts.setdefault(status.task.kind, {}).setdefault(status.state, 0)
        counts[status.task.kind][status.state] += 1
    states = ("done", "running", "incomplete", "pending", "stale")
    wall: dict[str, float] = {}
    commits: set[str] = set()
    for status in statuses:
        if status.state == "done" and status.record is not None:
            wall[status.task.kind] = wall.get(status.task.kind, 0.0) + float(status.record.get("wall_time_s", 0.0))
            commits.add(
                str(status.record.get("commit", "unknown"))[:12] + ("+dirty" if status.record.get("dirty") else "")
            )
    lines = [f"{'kind':<16}" + "".join(f"{state:>12}" for state in states) + f"{'done (h)':>12}"]
    for kind, row in sorted(counts.items()):
        lines.append(
            f"{kind:<16}"
            + "".join(f"{row.get(state, 0):>12}" for state in states)
            + f"{wall.get(kind, 0) / 3600:>12.2f}"
        )
    left = sum(status.task.estimate_s for status in statuses if status.state != "done")
    lines.append(f"remaining: ~{left / 3600:.1f} CPU-hours estimated ({len(statuses)} tasks)")
    lines.append(
        f"finished: {sum(wall.values()) / 3600:.2f} task-hours of wall time (tasks ran in parallel), at commit "
        + (", ".join(sorted(commits)) or "-")
    )
    for status in statuses:
        if verbose or status.state in ("running", "incomplete", "stale"):
            took = f", {status.record['wall_time_s']:.0f} s" if status.record and "wall_time_s" in status.record else ""
            lines.append(f"  {status.state:<10} {status.task.path} (attempts: {status.attempts}{took})")
    return "\n".join(lines)


__all__ = [
    "PAPER_ALGORITHMS",
    "SETTINGS",
    "GridError",
    "GridReport",
    "GridSpec",
    "LocalBackend",
    "RayBackend",
    "Task",
    "TaskStatus",
    "execute_task",
    "format_status",
    "grid_status",
    "plan",
    "planned_tasks",
    "run_grid",
    "run_task",
    "run_tasks",
    "zoo_block",
]
