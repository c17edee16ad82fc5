"""The package's algorithms in rl_zoo3: registration, hyperparameter sampling, config validation.

rl_zoo3 has no plugin mechanism; its route for outside algorithms is to add them to its ``ALGOS`` table (one dict,
shared by ``rl_zoo3.train``, ``rl_zoo3.enjoy`` and the ``ExperimentManager``) and to its Optuna sampler tables, then
run its own front ends. :func:`register` does that; :mod:`sb3_bcq.train` and :mod:`sb3_bcq.enjoy` call it.

Configs are checked before anything is built (:func:`validate_hyperparams`, :func:`check_dataset`): every key must
be one the manager consumes or an argument of the algorithm's constructor (or of its policy, for
``policy_kwargs``), values must have the annotated types, offline algorithms must be given a dataset of the env
they are trained for, and strings that rl_zoo3 would ``eval()`` are read by :func:`safe_literal` instead, which
accepts literals and a short list of names (``nn.ReLU``, ``th.optim.Adam``, ``dict``...), never arbitrary code.
"""

from __future__ import annotations

import argparse
import ast
import collections.abc
import contextlib
import contextvars
import difflib
import inspect
import json
import pathlib
import re
import sys
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import gymnasium as gym
import optuna
import torch as th
from rl_zoo3 import hyperparams_opt
from rl_zoo3 import utils as zoo_utils
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from torch import nn

from sb3_bcq.algorithms import algorithms, is_offline
from sb3_bcq.common.buffers import (
    MINARI_PREFIX,
    DatasetError,
    check_buffer_spaces,
    load_buffer,
    resolve_dataset_path,
)
from sb3_bcq.common.offline import ONLINE_ONLY_ARGUMENTS
from sb3_bcq.datasets.io import PROVENANCE_NAME


def _zoo_config_dir() -> pathlib.Path:
    # A source checkout (or editable install) has zoo_configs/ beside the package; a wheel installs the same files
    # as data under <prefix>/share/sb3_bcq/zoo_configs (setup.cfg's data_files).
    checkout = pathlib.Path(__file__).resolve().parent.parent / "zoo_configs"
    installed = pathlib.Path(sys.prefix) / "share" / "sb3_bcq" / "zoo_configs"
    return checkout if checkout.is_dir() or not installed.is_dir() else installed


ZOO_CONFIG_DIR = _zoo_config_dir()
"""Where ``python -m sb3_bcq.train`` looks for ``<algo>.yml`` when ``-conf`` is not given."""

# Keys the ExperimentManager consumes itself (never passed to the constructor).
MANAGER_KEYS = frozenset(
    {
        "n_timesteps",
        "n_envs",
        "normalize",
        "env_wrapper",
        "vec_env_wrapper",
        "callback",
        "frame_stack",
        "noise_type",
        "noise_std",
        "monitor_kwargs",
        "env_kwargs",
    }
)

# Constructor arguments the manager fills from the command line: a config key would collide with them.
COMMAND_LINE_KEYS = {
    "env": "--env",
    "seed": "--seed",
    "verbose": "--verbose",
    "device": "--device",
    "tensorboard_log": "-tb/--tensorboard-log",
    "_init_setup_model": "(internal to SB3's load)",
}

# Keys that only mean something when the algorithm collects its own data: the algorithms' own list, and the
# manager's exploration-noise keys.
ONLINE_ONLY_KEYS = frozenset({*ONLINE_ONLY_ARGUMENTS, "noise_type", "noise_std"})

# Keys whose string values rl_zoo3 would eval(); we read them with safe_literal instead.
LITERAL_STRING_KEYS = ("policy_kwargs", "replay_buffer_kwargs", "monitor_kwargs", "normalize")

# rl_zoo3 turns "lin_<value>" strings of these keys into linear schedules.
SCHEDULE_KEYS = frozenset({"learning_rate", "actor_learning_rate"})
_LINEAR_SCHEDULE = re.compile(r"^lin_[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

_ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid", "Softplus", "Mish", "Identity")
_OPTIMIZERS = ("Adam", "AdamW", "SGD", "RMSprop", "Adagrad")
SAFE_NAMES: dict[str, Any] = {
    **{f"{prefix}.{name}": getattr(nn, name) for prefix in ("nn", "th.nn", "torch.nn") for name in _ACTIVATIONS},
    **{f"{prefix}.{name}": getattr(th.optim, name) for prefix in ("th.optim", "torch.optim") for name in _OPTIMIZERS},
}
"""The names :func:`safe_literal` resolves: activation functions and optimizers of torch."""


class ConfigError(ValueError):
    """A zoo config (YAML block plus command-line overrides) that cannot be trained: found before any training."""


# --------------------------------------------------------------------------------------------------------------
# Safe reading of the strings rl_zoo3 would eval()


def safe_literal(text: str) -> Any:
    """
    Read a Python literal, as rl_zoo3's ``eval()`` of config strings would, but without running code: numbers,
    strings, ``True``/``False``/``None``, lists, tuples, ``{...}`` dicts, ``dict(key=value, ...)`` and the names of
    :data:`SAFE_NAMES` (``nn.ReLU``, ``th.optim.Adam``...). Anything else (calls, attribute access, operators,
    other names) is refused.

    :param text: e.g. ``"dict(net_arch=[400, 300], activation_fn=nn.ReLU)"``
    :return: the value
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise ValueError(f"{text!r} is not a Python literal ({error.msg}); write strings in quotes") from None
    return _literal(tree.body, text)


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else f"{head}.{node.attr}"
    return None


def _literal(node: ast.AST, text: str) -> Any:
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        value = _literal(node.operand, text)
        if isinstance(value, int | float) and not isinstance(value, bool):
            return -value if isinstance(node.op, ast.USub) else value
    elif isinstance(node, ast.List):
        return [_literal(item, text) for item in node.elts]
    elif isinstance(node, ast.Tuple):
        return tuple(_literal(item, text) for item in node.elts)
    elif isinstance(node, ast.Dict) and all(key is not None for key in node.keys):
        keys = [key for key in node.keys if key is not None]  # every one (None stands for a ** unpacking)
        return {_literal(key, text): _literal(value, text) for key, value in zip(keys, node.values, strict=True)}
    elif isinstance(node, ast.Call) and _dotted(node.func) == "dict" and not node.args:
        if all(keyword.arg is not None for keyword in node.keywords):
            return {keyword.arg: _literal(keyword.value, text) for keyword in node.keywords}
    elif isinstance(node, ast.Name | ast.Attribute) and (name := _dotted(node)) is not None and name in SAFE_NAMES:
        return SAFE_NAMES[name]
    quote = f" (a string? write it in quotes: '{node.id}')" if isinstance(node, ast.Name) else ""
    raise ValueError(
        f"{ast.unparse(node)!r} in {text!r} is not allowed{quote}: config strings are read as literals (numbers, "
        f"strings, lists, tuples, dicts, dict(...)) and these torch names only: nn.{{{','.join(_ACTIVATIONS)}}}, "
        f"th.optim.{{{','.join(_OPTIMIZERS)}}}"
    )


class SafeStoreDict(argparse.Action):
    """
    rl_zoo3's ``StoreDict`` (``-params key:value ...``, ``--env-kwargs``) with each value read by
    :func:`safe_literal` instead of ``eval()``.
    """

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string=None):
        parsed = {}
        for item in values:
            key, separator, text = item.partition(":")
            if not separator or not key:
                raise argparse.ArgumentError(self, f"expected key:value, got {item!r}")
            try:
                parsed[key] = safe_literal(text)
            except ValueError as error:
                raise argparse.ArgumentError(self, f"{key}: {error}") from None
        setattr(namespace, self.dest, parsed)


# --------------------------------------------------------------------------------------------------------------
# Hyperparameter search for BCQ

_BASE_POLICY_KWARGS: contextvars.ContextVar[Mapping[str, Any] | None] = contextvars.ContextVar(
    "sb3_bcq_base_policy_kwargs", default=None
)


@contextlib.contextmanager
def base_policy_kwargs(policy_kwargs: Mapping[str, Any] | None) -> Iterator[None]:
    """
    Within this context, :func:`sample_bcq_params` keeps the config's ``policy_kwargs`` that it does not tune
    (rl_zoo3 replaces ``policy_kwargs`` wholesale with the sampled one). A context variable, so that
    ``--n-jobs`` threads each see their own.

    :param policy_kwargs: the config's ``policy_kwargs``
    """
    token = _BASE_POLICY_KWARGS.set(dict(policy_kwargs or {}))
    try:
        yield
    finally:
        _BASE_POLICY_KWARGS.reset(token)


def sample_bcq_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    rl_zoo3 sampler (``HYPERPARAMS_SAMPLER["bcq"]``) over BCQ's own knobs, centred on the paper's values: Φ (0.05,
    Section 5), n (10, Appendix D), the learning rate (1e-3) and batch size (100) of Table 1, and the latent
    dimension J (2 × action dimension, Section 5).

    :param trial: the Optuna trial
    :param n_actions: the action dimension (the latent sizes tried are multiples of it)
    :param n_envs: unused (offline training has no envs to divide by)
    :param additional_args: unused (rl_zoo3 passes HER settings)
    :return: constructor arguments
    """
    del n_envs, additional_args
    params = {
        "phi": trial.suggest_float("phi", 0.01, 0.5, log=True),
        "n_value_samples": trial.suggest_categorical("n_value_samples", [1, 5, 10, 20, 50]),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True),
        "batch_size": trial.suggest_categorical("batch_size", [64, 100, 128, 256]),
        "latent_dim": trial.suggest_categorical("latent_dim", [n_actions, 2 * n_actions, 4 * n_actions]),
    }
    hyperparams = convert_bcq_params(params)
    hyperparams["policy_kwargs"] = {**(_BASE_POLICY_KWARGS.get() or {}), **hyperparams["policy_kwargs"]}
    return hyperparams


def convert_bcq_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    rl_zoo3 converter (``HYPERPARAMS_CONVERTER["bcq"]``, used by ``--trial-id``): a trial's sampled values as
    constructor arguments, the policy's under ``policy_kwargs``.

    :param sampled_params: the trial's parameters (named as rl_zoo3's own converters name them)
    :return: constructor arguments
    """
    policy_keys = ("phi", "latent_dim")
    hyperparams = {key: value for key, value in sampled_params.items() if key not in policy_keys}
    hyperparams["policy_kwargs"] = {key: sampled_params[key] for key in policy_keys if key in sampled_params}
    return hyperparams


@contextlib.contextmanager
def replaced(target: Any, name: str, value: Any) -> Iterator[None]:
    """Within this context, ``target.name`` is ``value`` (how the front ends hand rl_zoo3 our manager and parser)."""
    old = getattr(target, name)
    setattr(target, name, value)
    try:
        yield
    finally:
        setattr(target, name, old)


def register() -> None:
    """Add the package's algorithms to rl_zoo3's ``ALGOS`` and BCQ's sampler and converter to its tables."""
    zoo_utils.ALGOS.update(algorithms())
    hyperparams_opt.HYPERPARAMS_SAMPLER["bcq"] = sample_bcq_params
    hyperparams_opt.HYPERPARAMS_CONVERTER["bcq"] = convert_bcq_params


# --------------------------------------------------------------------------------------------------------------
# Config validation


def _resolved_hints(function: Callable) -> dict[str, Any]:
    """The parameter annotations of a function, each evaluated on its own (unresolvable ones are left out)."""
    module = sys.modules.get(function.__module__)
    namespace = vars(module) if module is not None else {}
    hints = {}
    for name, annotation in getattr(function, "__annotations__", {}).items():
        holder = types.SimpleNamespace(__annotations__={name: annotation})
        try:
            hints[name] = typing.get_type_hints(holder, globalns=namespace)[name]
        except Exception:  # an annotation naming something only imported for type checkers: not checkable
            continue
    return hints


def _matches(value: Any, hint: Any) -> bool:
    """Whether a config value (as YAML or the command line gives it) fits an annotation."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or isinstance(hint, typing.TypeVar):
        return True
    if hint is None or hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, arg) for arg in args)
    if origin is typing.Literal:
        return value in args
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if origin in (list, typing.Sequence, collections.abc.Sequence):
        return isinstance(value, list | tuple) and (not args or all(_matches(item, args[0]) for item in value))
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(item, args[0]) for item in value)
        return not args or (len(value) == len(args) and all(map(_matches, value, args)))
    if origin in (dict, typing.Mapping, collections.abc.Mapping):
        return isinstance(value, dict) and (
            not args or all(_matches(k, args[0]) and _matches(v, args[1]) for k, v in value.items())
        )
    if origin is type:
        if not isinstance(value, type):
            return False
        return not args or not isinstance(args[0], type) or issubclass(value, args[0])
    if origin is collections.abc.Callable or hint is typing.Callable:
        return callable(value)
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True  # an annotation we cannot check (a Protocol, a string that did not resolve...)


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else re.sub(r"\b(typing|collections\.abc)\.", "", str(hint))


def _check_type(name: str, value: Any, hint: Any, where: str) -> None:
    if _matches(value, hint):
        return
    advice = ""
    if isinstance(value, str) and _matches(1.0, hint):
        try:
            float(value)
            advice = f" (YAML reads {value!r} as a string: write !!float {value})"
        except ValueError:
            pass
    raise ConfigError(f"{where}: {name}={value!r} has type {type(value).__name__}, expected {_type_name(hint)}{advice}")


def _unknown(name: str, accepted: list[str], owner: str, where: str) -> ConfigError:
    close = difflib.get_close_matches(name, accepted, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"{where}: unknown key {name!r} for {owner}{hint} (accepted: {', '.join(sorted(accepted))})")


def _accepted_parameters(function: Callable, skip: set[str]) -> tuple[list[str], bool]:
    """Keyword parameters of a function minus ``skip``, and whether it also takes ``**kwargs``."""
    parameters = inspect.signature(function).parameters.values()
    names = [p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in skip]
    return names, any(p.kind is p.VAR_KEYWORD for p in parameters)


def policy_class(algo_class: type[BaseAlgorithm], policy: Any, where: str = "config") -> type[BasePolicy]:
    """
    The policy class a config's ``policy`` names: an alias of the algorithm (``"MlpPolicy"``), a dotted import
    path (as rl_zoo3 resolves it), or a class.
    """
    if isinstance(policy, type):
        return policy
    if not isinstance(policy, str):
        raise ConfigError(f"{where}: policy={policy!r} must be a policy name or class")
    aliases = getattr(algo_class, "policy_aliases", {})
    if policy in aliases:
        return aliases[policy]
    if "." in policy:
        try:
            return zoo_utils.get_class_by_name(policy)
        except (ImportError, AttributeError) as error:
            raise ConfigError(f"{where}: policy {policy!r} cannot be imported ({error})") from None
    raise ConfigError(
        f"{where}: unknown policy {policy!r} for {algo_class.__name__} (aliases: {', '.join(sorted(aliases))}, "
        "or a dotted path like package.module.PolicyClass)"
    )


def read_literal_strings(hyperparams: dict[str, Any], where: str = "config") -> dict[str, Any]:
    """
    Replace the string values that rl_zoo3 would ``eval()`` (``policy_kwargs``, ``normalize``...) by what
    :func:`safe_literal` reads from them; in place.

    :return: ``hyperparams``
    """
    for key in LITERAL_STRING_KEYS:
        value = hyperparams.get(key)
        if key == "normalize" and value in ("True", "False"):
            continue  # rl_zoo3 treats these as booleans-with-quotes; leave them to it
        if isinstance(value, str):
            try:
                hyperparams[key] = safe_literal(value)
            except ValueError as error:
                raise ConfigError(f"{where}: {key}: {error}") from None
    return hyperparams


def validate_hyperparams(algo: str, hyperparams: Mapping[str, Any], where: str = "config") -> None:
    """
    Check a zoo config block (after command-line overrides, before rl_zoo3 preprocesses it) against the
    algorithm: every key known, every value of the annotated type, offline algorithms given no online-only key.

    :param algo: the zoo name (``"bcq"``...)
    :param hyperparams: the block; string ``policy_kwargs`` are read with :func:`safe_literal` to be checked
    :param where: names the config in error messages
    """
    table = zoo_utils.ALGOS if algo in zoo_utils.ALGOS else algorithms()
    if algo not in table:
        raise ConfigError(f"{where}: unknown algorithm {algo!r} (known: {', '.join(sorted(table))})")
    algo_class = table[algo]
    offline = is_offline(algo_class)
    hyperparams = read_literal_strings(dict(hyperparams), where)

    for key, flag in COMMAND_LINE_KEYS.items():
        if key in hyperparams:
            raise ConfigError(f"{where}: {key!r} is set by the command line ({flag}), not by the config")
    if offline:
        online = sorted(key for key in ONLINE_ONLY_KEYS if hyperparams.get(key) is not None)
        if online:
            raise ConfigError(
                f"{where}: {', '.join(online)}: online-only settings, meaningless for {algo_class.__name__}, which "
                "trains from a fixed dataset and never steps the env (n_timesteps counts gradient steps); remove them"
            )
        if hyperparams.get("normalize"):
            raise ConfigError(
                f"{where}: normalize is refused for {algo_class.__name__}: the dataset holds raw observations "
                "(Table 1: observations are not normalised), so a VecNormalize env would act on other inputs"
            )
        if hyperparams.get("n_envs", 1) != 1:
            raise ConfigError(f"{where}: n_envs={hyperparams['n_envs']!r}: offline training uses one env (eval only)")

    if "n_timesteps" not in hyperparams:
        raise ConfigError(f"{where}: missing key 'n_timesteps' (rl_zoo3 needs it even when -n is given)")
    n_timesteps = hyperparams["n_timesteps"]
    _check_type("n_timesteps", n_timesteps, float, where)
    if n_timesteps <= 0 or int(n_timesteps) != n_timesteps:
        raise ConfigError(f"{where}: n_timesteps={n_timesteps!r} must be a positive whole number")
    _check_type("n_envs", hyperparams.get("n_envs", 1), int, where)
    if hyperparams.get("noise_type") is not None:
        if hyperparams["noise_type"] not in ("normal", "ornstein-uhlenbeck"):
            raise ConfigError(f"{where}: noise_type={hyperparams['noise_type']!r}: 'normal' or 'ornstein-uhlenbeck'")
        if "noise_std" not in hyperparams:
            raise ConfigError(f"{where}: noise_type needs noise_std")
        _check_type("noise_std", hyperparams["noise_std"], float, where)
    if "policy" not in hyperparams:
        raise ConfigError(f"{where}: missing key 'policy' (e.g. policy: MlpPolicy)")

    accepted, any_keyword = _accepted_parameters(algo_class.__init__, {"self", *COMMAND_LINE_KEYS})
    hints = _resolved_hints(algo_class.__init__)
    for key, value in hyperparams.items():
        if key in MANAGER_KEYS:
            continue
        if key not in accepted:
            if any_keyword:
                continue
            suggestions = accepted + sorted(MANAGER_KEYS)
            if offline:
                suggestions = [name for name in suggestions if name not in ONLINE_ONLY_KEYS]
            raise _unknown(key, suggestions, algo_class.__name__, where)
        if key in SCHEDULE_KEYS and isinstance(value, str) and _LINEAR_SCHEDULE.match(value):
            continue  # rl_zoo3's linear schedule syntax
        if key in hints and key != "policy_kwargs":
            _check_type(key, value, hints[key], where)

    policy = policy_class(algo_class, hyperparams["policy"], where)
    policy_kwargs = hyperparams.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, dict):
        raise ConfigError(f"{where}: policy_kwargs={policy_kwargs!r} must be a dict")
    skip = {"self", "observation_space", "action_space", "lr_schedule"}
    accepted, any_keyword = _accepted_parameters(policy.__init__, skip)
    hints = _resolved_hints(policy.__init__)
    for key, value in policy_kwargs.items():
        if key not in accepted:
            if any_keyword:
                continue
            raise _unknown(key, accepted, f"{policy.__name__} (policy_kwargs)", where)
        if key in hints:
            _check_type(f"policy_kwargs[{key!r}]", value, hints[key], where)


# --------------------------------------------------------------------------------------------------------------
# The dataset of an offline run


def _provenance(path: pathlib.Path) -> dict[str, Any] | None:
    """The provenance record beside a dataset (in its folder, or the folder of the file), if any."""
    folder = path if path.is_dir() else path.parent
    record = folder / PROVENANCE_NAME
    if not record.is_file():
        return None
    try:
        return json.loads(record.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ConfigError(f"cannot read {str(record)!r}: {error}") from None


def _check_minari_dataset(
    source: str, env_id: str, env_kwargs: Mapping[str, Any] | None, where: str, check_spaces: bool
) -> None:
    """:func:`check_dataset` for a ``minari:<id>`` source: the env its metadata records, else its spaces."""
    from sb3_bcq.common.minari_source import minari_env_id, open_minari  # the minari extra, only for these sources

    try:
        dataset = open_minari(source)
    except (FileNotFoundError, DatasetError, ImportError) as error:
        raise ConfigError(f"{where}: {error}") from None
    recorded = minari_env_id(dataset)
    if recorded is not None:
        if recorded != env_id:
            raise ConfigError(
                f"{where}: the Minari dataset {source!r} was recorded in {recorded} (its metadata), not in --env "
                f"{env_id}"
            )
        return
    if not check_spaces:
        return
    env = gym.make(env_id, **dict(env_kwargs or {}))
    try:
        for kind in ("observation_space", "action_space"):
            theirs, ours = getattr(dataset, kind), getattr(env, kind)
            if getattr(theirs, "shape", None) != getattr(ours, "shape", None) or type(theirs) is not type(ours):
                raise ConfigError(
                    f"{where}: the Minari dataset {source!r} does not fit --env {env_id}: its {kind} is {theirs}, the "
                    f"env's {ours}"
                )
    finally:
        env.close()


def check_dataset(
    source: Any,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    where: str = "config",
    check_spaces: bool = True,
) -> None:
    """
    Check, before training, that an offline run has a dataset and that it was recorded in the env it is trained
    for: by the ``env_id`` of its ``provenance.json`` when it has one, else by loading it and comparing its
    spaces with the env's.

    :param source: the ``replay_buffer`` value (a path), or None
    :param env_id: the run's ``--env``
    :param env_kwargs: the run's env arguments (for the space check)
    :param where: names the config in error messages
    :param check_spaces: compare the spaces when there is no provenance (False when wrappers change them: the
        algorithm's constructor checks them against the wrapped env)
    """
    if source is None:
        raise ConfigError(
            f"{where}: no dataset: pass --dataset PATH (a dataset folder or a .npz/.pkl buffer file) or set "
            "replay_buffer: PATH in the config"
        )
    if not isinstance(source, str | pathlib.Path):
        raise ConfigError(f"{where}: replay_buffer={source!r} must be the path of a dataset")
    if isinstance(source, str) and source.startswith(MINARI_PREFIX):
        _check_minari_dataset(source, env_id, env_kwargs, where, check_spaces)
        return
    try:
        path = resolve_dataset_path(source)
    except (FileNotFoundError, DatasetError) as error:
        raise ConfigError(f"{where}: {error}") from None
    provenance = _provenance(pathlib.Path(source))
    if provenance is not None and provenance.get("env_id") is not None:
        if provenance["env_id"] != env_id:
            raise ConfigError(
                f"{where}: the dataset {str(source)!r} was recorded in {provenance['env_id']} (its "
                f"{PROVENANCE_NAME}), not in --env {env_id}"
            )
        return
    if not check_spaces:
        return
    # No record of the env: at least the shapes must fit.
    env = gym.make(env_id, **dict(env_kwargs or {}))
    try:
        check_buffer_spaces(load_buffer(path), env.observation_space, env.action_space)
    except DatasetError as error:
        raise ConfigError(f"{where}: the dataset {str(source)!r} does not fit --env {env_id}: {error}") from None
    finally:
        env.close()
