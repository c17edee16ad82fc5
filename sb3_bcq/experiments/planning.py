"""Experiment grids, planned: envs x settings x algorithms x seeds, as tasks with their dependencies.

A grid file (YAML, examples in ``sb3_bcq/experiments/grids/``)::

    name: hopper-small
    scale: small                  # tiny, small, medium or paper (sb3_bcq.experiments.scales)
    envs: [Hopper-v5]
    settings: [fixed, concurrent, imitation, noisy]     # and random (Appendix B)
    algorithms: [bcq, offline_ddpg, dqn_discretized, bc, vae_bc]
    seeds: 2                      # a count (0..n-1) or a list; default: the scale's
    overrides: {iterations: 20000}                      # scale fields (optional)
    resources: {num_cpus: 1, num_gpus: 0}               # per task (Ray schedules with them)
    max_retries: 1                # a crashed task is retried this many times in one invocation
    variants:                     # further algorithms: a zoo algorithm with some hyper-parameters changed
      bcq_summed_vae: {algo: bcq, hyperparams: {vae_reconstruction: sum}}
    author_code: ${SB3_BCQ_AUTHOR_CODE}     # enables `author_bcq`: the author's own BCQ.py on the same batches
    datasets:                     # further settings: datasets made elsewhere, trained on as they are
      minari_expert: "minari:mujoco/hopper/expert-v0"   # a Minari id or a folder ({seed}: per seed); {env: source}

**Stages.** Datasets come first, made by :mod:`sb3_bcq.datasets` with its checkpoints: per env and seed the fixed
buffer (its behavioural DDPG evaluated on the way, :class:`~sb3_bcq.experiments.protocol.BehavioralProtocolCallback`),
the experts (one task per expert seed, then a selection task ranking them with ``train_experts``; with the scale's
``expert_keep_best`` each expert saves the best of its periodic evaluations), the imitation, noisy-expert and random
datasets. Then the training runs, one folder each:
``runs/<env>/<setting>/<algo>/seed_<s>/``. Offline runs go through the zoo front end (``sb3_bcq.train`` with a
config written into the folder, the protocol attached with the zoo's ``callback:`` key); a concurrent cell is
``run_concurrent`` with that one learner, its behavioural DDPG and
:class:`~sb3_bcq.experiments.protocol.ConcurrentProtocolCallback`.

**The author's code** (``author_bcq``, :mod:`sb3_bcq.experiments.author_code`) is not part of this repository, so
a shipped grid names its folder through the environment: ``author_code: ${SB3_BCQ_AUTHOR_CODE}`` (``$VAR``,
``${VAR}`` and ``~`` are expanded; a relative path is taken from the current directory, as ``datasets`` are), and
``grid --author-code DIR`` replaces whatever the file says. A grid asking for ``author_bcq`` without a copy of the
code fails before planning, naming the copy it lacks and how to make one (:data:`AUTHOR_CODE_HINT`). The author's
code trains on a fixed batch only: a grid's concurrent cells run without ``author_bcq`` (its other settings with it).

Algorithm names are those of :mod:`sb3_bcq.algorithms`, the table the zoo reads too. Every task's parameters are
plain JSON, so that a task is the same wherever it runs; :mod:`sb3_bcq.experiments.grid` runs them and
:mod:`sb3_bcq.experiments.task` carries one out. Each grid folder records every task ever planned in it
(``plan.json``).
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import os
import pathlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from sb3_bcq.algorithms import offline_algorithms
from sb3_bcq.common.buffers import MINARI_PREFIX
from sb3_bcq.common.files import read_json, write_json
from sb3_bcq.datasets.io import file_sha256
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

PLAN_NAME = "plan.json"
# A concurrent learner's seed is the cell's seed plus this (apart from every behavioural and expert seed).
LEARNER_SEED_OFFSET = 10_000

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
    "datasets",
    "variants",
    "author_code",
}
AUTHOR_ALGO = "author_bcq"
"""The algorithm name of the author's own code (:mod:`sb3_bcq.experiments.author_code`) in a grid."""
AUTHOR_CODE_VARIABLE = "SB3_BCQ_AUTHOR_CODE"
"""The environment variable the shipped grids read the author's code's folder from (``author_code: ${...}``)."""
AUTHOR_CODE_COMMIT = "115f77d"
AUTHOR_CODE_HINT = (
    f"make a copy of it outside this repository (git clone https://github.com/sfujim/BCQ && git -C BCQ checkout "
    f"{AUTHOR_CODE_COMMIT}) and give its folder as --author-code DIR or {AUTHOR_CODE_VARIABLE}=DIR, or leave "
    f"{AUTHOR_ALGO!r} out of the grid's algorithms"
)
"""How to get the author's code, for the errors that find it missing."""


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
    :param variants: further algorithm names, each a zoo algorithm (``algo``) trained with some of its
        hyper-parameters changed (``hyperparams``, over its zoo config's), e.g. an ablation
    :param author_code: a folder with the author's ``BCQ.py`` and ``utils.py`` (github.com/sfujim/BCQ, outside
        this repository); enables the algorithm ``author_bcq`` (fixed batches only: concurrent cells run without it)
    :param datasets: further settings, each a dataset made elsewhere (no dataset task): per name, per env, a
        dataset folder (absolute path; ``{seed}`` in it becomes each run's seed) or ``minari:<id>``, the runs' data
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
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    author_code: str | None = None
    datasets: dict[str, dict[str, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.envs:
            raise GridError(f"grid {self.name!r}: no envs")
        for name, sources in self.datasets.items():
            if name in SETTINGS:
                raise GridError(f"grid {self.name!r}: dataset {name!r} has the name of a setting; give it its own")
            missing = [env_id for env_id in self.envs if env_id not in sources]
            if missing:
                raise GridError(f"grid {self.name!r}: dataset {name!r} names no source for {', '.join(missing)}")
        known_settings = [*SETTINGS, *self.datasets]
        unknown = [setting for setting in self.settings if setting not in known_settings]
        if unknown or not self.settings:
            raise GridError(
                f"grid {self.name!r}: settings must be among {', '.join(known_settings)} (datasets: the grid's "
                f"datasets key), got {self.settings}"
            )
        if not self.algorithms:
            raise GridError(f"grid {self.name!r}: no algorithms")
        offline = sorted(offline_algorithms())
        self._check_variants(offline)
        known = sorted([*offline, *self.variants, *([AUTHOR_ALGO] if self.author_code else [])])
        for algo in self.algorithms:
            if algo == AUTHOR_ALGO and not self.author_code:
                raise GridError(
                    f"grid {self.name!r}: {AUTHOR_ALGO!r} needs author_code, the folder of the author's code "
                    f"(github.com/sfujim/BCQ, not part of this repository): {AUTHOR_CODE_HINT}"
                )
            if algo not in known:
                close = difflib.get_close_matches(algo, known, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise GridError(f"grid {self.name!r}: {algo!r} is not an offline algorithm{hint}; known: {known}")
        if AUTHOR_ALGO in self.algorithms:
            assert self.author_code is not None
            if all(setting == "concurrent" for setting in self.settings):
                raise GridError(
                    f"grid {self.name!r}: {AUTHOR_ALGO!r} trains on fixed batches only, and the concurrent setting "
                    "(a batch that a behavioural DDPG fills as it trains) is this grid's only one"
                )
            unset = _unexpanded_variable(self.author_code)
            if unset is not None:
                raise GridError(
                    f"grid {self.name!r}: {AUTHOR_ALGO!r} runs the author's code (github.com/sfujim/BCQ, not part "
                    f"of this repository), and the grid's author_code {self.author_code!r} names ${unset}, which is "
                    f"not set: {AUTHOR_CODE_HINT}"
                )
            missing = [name for name in ("BCQ.py", "utils.py") if not (pathlib.Path(self.author_code) / name).is_file()]
            if missing:
                raise GridError(
                    f"grid {self.name!r}: author_code {self.author_code!r} holds no {' or '.join(missing)}, so "
                    f"{AUTHOR_ALGO!r} (the author's code, github.com/sfujim/BCQ) cannot run: {AUTHOR_CODE_HINT}"
                )
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise GridError(f"grid {self.name!r}: seeds must be distinct non-negative integers, got {self.seeds}")
        if self.num_cpus <= 0 or self.num_gpus < 0:
            raise GridError(f"grid {self.name!r}: resources need num_cpus > 0 and num_gpus >= 0")
        if self.max_retries < 0:
            raise GridError(f"grid {self.name!r}: max_retries must be non-negative")

    def _check_variants(self, offline: list[str]) -> None:
        for name, variant in self.variants.items():
            where = f"grid {self.name!r}: variant {name!r}"
            if name in offline or name == AUTHOR_ALGO:
                raise GridError(f"{where} has the name of an algorithm; give it its own")
            if not isinstance(variant, dict) or set(variant) - {"algo", "hyperparams"} or "algo" not in variant:
                raise GridError(f"{where} must be a mapping with 'algo' and optional 'hyperparams'")
            if variant["algo"] not in offline:
                raise GridError(f"{where}: {variant['algo']!r} is not an offline algorithm; known: {offline}")
            if not isinstance(variant.get("hyperparams", {}), dict):
                raise GridError(f"{where}: hyperparams must be a mapping")

    def base_algorithm(self, name: str) -> tuple[str, dict[str, Any]]:
        """:return: the zoo algorithm a grid algorithm name trains, and the hyper-parameters it changes"""
        variant = self.variants.get(name)
        if variant is None:
            return name, {}
        return variant["algo"], dict(variant.get("hyperparams") or {})

    @property
    def task_device(self) -> str:
        return self.device or ("cuda" if self.num_gpus > 0 else "cpu")

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "grid", author_code: str | None = None) -> GridSpec:
        """
        :param data: the grid file's mapping
        :param where: names the file in errors
        :param author_code: the author's code's folder, in place of the mapping's ``author_code`` (a command line's
            ``--author-code``)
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
            variants=dict(data.get("variants") or {}),
            author_code=expand_path(author_code if author_code is not None else data.get("author_code")),
            datasets=_external_datasets(data.get("datasets") or {}, names("envs"), where),
        )

    @classmethod
    def from_yaml(cls, path: str | os.PathLike, author_code: str | None = None) -> GridSpec:
        """
        :param path: the grid file
        :param author_code: the author's code's folder, in place of the file's ``author_code``
        :return: the spec of a grid file
        """
        path = pathlib.Path(path)
        if not path.is_file():
            raise GridError(f"no grid file at {str(path)!r}")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as error:
            raise GridError(f"{path}: not valid YAML: {error}") from None
        return cls.from_dict(data, where=str(path), author_code=author_code)


def expand_path(value: Any) -> str | None:
    """A path of a grid file with ``~`` and environment variables expanded (an unset variable stays as written)."""
    return None if value is None else os.path.expanduser(os.path.expandvars(str(value)))


def _unexpanded_variable(path: str) -> str | None:
    """:return: the name of an environment variable left in a path (unset when it was expanded), else None"""
    match = re.search(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)", path)
    return None if match is None else match.group(1)


def external_source(source: str) -> str:
    """A grid's dataset source as its runs take it: ``minari:<id>`` as it is, a folder made absolute."""
    return source if source.startswith(MINARI_PREFIX) else os.path.abspath(source)


def _external_datasets(data: Any, envs: list[str], where: str) -> dict[str, dict[str, str]]:
    """The ``datasets`` key: per name, a source for every env (one string: the same for all) or ``{env: source}``."""
    if not isinstance(data, dict):
        raise GridError(f"{where}: datasets must map names to a source (a folder or minari:<id>) or to {{env: source}}")
    out = {}
    for name, sources in data.items():
        if isinstance(sources, str):
            sources = dict.fromkeys(envs, sources)
        if not isinstance(sources, dict) or not all(isinstance(v, str) for v in sources.values()):
            raise GridError(f"{where}: dataset {name!r} must be a source or a mapping of env ids to sources")
        out[str(name)] = {str(env_id): external_source(source) for env_id, source in sources.items()}
    return out


# --------------------------------------------------------------------------------------------------------------------
# Tasks


@dataclass
class Task:
    """
    One unit of work with its own folder.

    :param path: the folder, relative to the grid's root (POSIX form)
    :param kind: ``fixed_data``, ``expert``, ``experts``, ``imitation_data``, ``noisy_data``, ``random_data``,
        ``concurrent``, ``train`` or ``author_train`` (the author's code, :mod:`sb3_bcq.experiments.author_code`)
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


def zoo_block(algo: str, env_id: str, scale: Scale, hyperparams: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    The zoo config block an algorithm trains with on an env (``zoo_configs/<algo>.yml``: the env's block, else
    ``default``, as rl_zoo3 looks it up), with the scale's iterations and network sizes and a variant's
    hyper-parameters (``policy_kwargs`` merged key by key).

    :return: the block, JSON types only
    """
    # The zoo extra (rl_zoo3) is imported only to plan a grid's runs: a finished grid's status, plots and tables need
    # none of it, and sb3_bcq.zoo imports rl_zoo3 as it loads.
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
    for key, value in (hyperparams or {}).items():
        merge = key == "policy_kwargs" and isinstance(value, dict)
        block[key] = {**(block.get(key) or {}), **value} if merge else value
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
        "deterministic": scale.eval_deterministic,
    }


def _behavioral_params(scale: Scale, env_id: str, device: str) -> dict[str, Any]:
    return {
        "env_id": env_id,
        "net_arch": None if scale.net_arch is None else list(scale.net_arch),
        "learning_starts": scale.learning_starts,
        "checkpoint_freq": scale.checkpoint_freq,
        "device": device,
    }


def expert_selection_params(scale: Scale) -> dict[str, Any]:
    """
    How the expert tasks choose each expert's saved model, in their parameters (and so their config hash): the
    best of periodic evaluations with ``expert_keep_best``, and what they train with ``expert_algo`` other than
    DDPG; nothing for the paper's final DDPG, so that its selection plans the same tasks as before the options existed.
    """
    params: dict[str, Any] = {"keep_best": True, "eval_freq": scale.expert_eval_freq} if scale.expert_keep_best else {}
    return {**params, **({"algo": scale.expert_algo} if scale.expert_algo != "ddpg" else {})}


def data_path(env_id: str, setting: str, seed: int) -> str:
    """The task folder of a setting's dataset (never planned for a grid's external ``datasets``)."""
    return f"data/{env_id}/{DATASET_OF_SETTING.get(setting, setting)}/seed_{seed}"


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
                    **expert_selection_params(scale),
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
                **expert_selection_params(scale),
            },
            paths,
        )

    for env_id in spec.envs:
        for setting in spec.settings:
            for index, seed in enumerate(spec.seeds):
                if setting == "concurrent":
                    # The author's code trains on a fixed batch: it has no concurrent mode (planning.py's docstring).
                    for algo in (algo for algo in spec.algorithms if algo != AUTHOR_ALGO):
                        base, hyperparams = spec.base_algorithm(algo)
                        learner_block = zoo_block(base, env_id, scale, hyperparams)
                        add(
                            run_path(env_id, setting, algo, seed),
                            "concurrent",
                            {
                                **_behavioral_params(scale, env_id, device),
                                "seed": seed,
                                "algo": base,
                                "steps": scale.concurrent_steps,
                                "learner": learner_block,
                                "learner_seed_offset": LEARNER_SEED_OFFSET,
                                "protocol": protocol_params(scale),
                            },
                            algo=algo,
                        )
                    continue
                deps: list[str] = []
                if setting in spec.datasets:
                    dataset = spec.datasets[setting][env_id].replace("{seed}", str(seed))  # read where it is
                elif setting == "fixed":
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
                if setting not in spec.datasets:
                    deps, dataset = [dataset], f"{dataset}/dataset"
                for algo in spec.algorithms:
                    run = {"env_id": env_id, "seed": seed, "dataset": dataset}
                    if algo == AUTHOR_ALGO:
                        assert spec.author_code is not None
                        code = pathlib.Path(spec.author_code).resolve()
                        run.update(
                            code=str(code),
                            # The code's content, not its path, belongs to the task's settings.
                            code_sha256={name: file_sha256(code / name) for name in ("BCQ.py", "utils.py")},
                            iterations=int(scale.iterations),
                            protocol=protocol_params(scale),
                        )
                        add(run_path(env_id, setting, algo, seed), "author_train", run, deps, algo=algo)
                        continue
                    base, hyperparams = spec.base_algorithm(algo)
                    run.update(
                        algo=base,
                        zoo=zoo_block(base, env_id, scale, hyperparams),
                        protocol=protocol_params(scale),
                        device=device,
                    )
                    add(run_path(env_id, setting, algo, seed), "train", run, deps, algo=base)
    return list(tasks.values())


def estimate_wall_seconds(tasks: Sequence[Task], workers: int) -> float:
    """
    The wall clock of a grid's tasks on ``workers`` parallel workers, from their estimates (``estimate_s``): the
    local scheduler's order (:func:`sb3_bcq.experiments.grid.run_tasks`: ready tasks by :attr:`Task.priority`, as
    many as there are workers, the next one started when one finishes) played out on the estimated durations. A
    dependency outside ``tasks`` counts as finished.

    :param tasks: the tasks (:func:`plan`)
    :param workers: parallel tasks
    :return: seconds until the last task is estimated to finish
    """
    if workers < 1:
        raise GridError(f"workers must be at least 1, got {workers}")
    pending = {task.path: task for task in tasks}
    known, done = set(pending), set[str]()
    running: list[tuple[float, str]] = []
    now = 0.0
    while pending or running:
        ready = sorted(
            (task for task in pending.values() if all(dep in done or dep not in known for dep in task.deps)),
            key=lambda task: task.priority,
        )
        for task in ready[: workers - len(running)]:
            del pending[task.path]
            running.append((now + task.estimate_s, task.path))
        if not running:
            raise GridError(f"tasks wait on tasks that never run: {', '.join(sorted(pending))}")
        now = min(end for end, _ in running)
        done.update(path for end, path in running if end == now)
        running = [(end, path) for end, path in running if end != now]
    return now


def critical_path_seconds(tasks: Sequence[Task]) -> float:
    """:return: the longest chain of estimated seconds through the tasks' dependencies (the wall clock's floor)"""
    by_path = {task.path: task for task in tasks}
    longest: dict[str, float] = {}

    def chain(path: str) -> float:
        if path not in longest:
            task = by_path[path]
            longest[path] = task.estimate_s + max((chain(dep) for dep in task.deps if dep in by_path), default=0.0)
        return longest[path]

    return max((chain(path) for path in by_path), default=0.0)


def record_plan(root: pathlib.Path, tasks: list[Task], spec: GridSpec | None) -> None:
    """
    Add tasks (and the grid that planned them) to a grid folder's ``plan.json``, which keeps every task ever
    planned there.

    :param root: the grid folder
    :param tasks: the tasks
    :param spec: the grid, if any
    """
    record = read_json(root / PLAN_NAME) or {"tasks": {}, "grids": []}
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
            **({"variants": spec.variants} if spec.variants else {}),
        }
        record["grids"] = [grid for grid in record.get("grids", []) if grid.get("name") != spec.name] + [entry]
    write_json(root / PLAN_NAME, record)


def planned_tasks(root: str | os.PathLike) -> list[Task]:
    """Every task ever planned in a grid folder (its ``plan.json``)."""
    record = read_json(pathlib.Path(root) / PLAN_NAME)
    if record is None:
        raise GridError(f"{root} is not a grid folder (no {PLAN_NAME})")
    return [Task.from_json(data) for data in record["tasks"].values()]
