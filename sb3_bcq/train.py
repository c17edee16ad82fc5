"""``python -m sb3_bcq.train``: rl_zoo3's train, with the package's algorithms and ``zoo_configs/``.

Everything is rl_zoo3's (its arguments, ``ExperimentManager``, callbacks, log layout
``<folder>/<algo>/<ENV>_<N>/``, ``-optimize``), with these differences:

- the algorithms of :func:`sb3_bcq.zoo.algorithms` are registered (``--algo bcq`` is the default), and
  ``-conf`` defaults to ``zoo_configs/<algo>.yml`` when that file exists;
- ``--dataset PATH`` (a dataset folder, a ``.npz``/``.pkl`` buffer file, or ``minari:<id>``, a Minari dataset of
  the local cache) gives an offline algorithm its data, overriding the config's ``replay_buffer``; when the
  dataset carries reference scores, each evaluation also logs ``eval/normalized_return``;
- ``--eval-freq`` and ``--eval-episodes`` default to the paper's protocol, every 5000 steps over 10 episodes
  (Appendix C), instead of rl_zoo3's 25000 and 5;
- the config is checked before anything is built (:func:`sb3_bcq.zoo.validate_hyperparams`,
  :func:`sb3_bcq.zoo.check_dataset`), and strings that rl_zoo3 would ``eval()`` (``policy_kwargs`` in the YAML,
  ``-params`` and ``--env-kwargs`` values) are read as literals (:func:`sb3_bcq.zoo.safe_literal`).

For an offline algorithm ``n_timesteps`` (and ``-n``), ``--eval-freq`` and ``--save-freq`` count gradient steps:
the env is only used for evaluation. ``--save-replay-buffer`` writes no copy of the fixed dataset; the run records
its path (``config.yml``'s ``replay_buffer``, ``args.yml``'s ``dataset`` and the saved model's ``dataset_path``).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import sys
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import optuna
import rl_zoo3.exp_manager
import rl_zoo3.train
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import EvalCallback

from sb3_bcq.common.buffers import MINARI_PREFIX
from sb3_bcq.common.evaluation import NormalizedReturnCallback
from sb3_bcq.common.threads import training_threads
from sb3_bcq.common.utils import flush_denormal
from sb3_bcq.datasets.imported import reference_scores
from sb3_bcq.zoo import (
    ZOO_CONFIG_DIR,
    ConfigError,
    SafeStoreDict,
    base_policy_kwargs,
    check_dataset,
    is_offline,
    read_literal_strings,
    register,
    replaced,
    validate_hyperparams,
)

PAPER_EVAL_FREQ = 5000
"""Evaluate every 5000 time steps (Appendix C)."""
PAPER_EVAL_EPISODES = 10
"""Each evaluation averages 10 episodes (Appendix C)."""

# A trial's tuned policy arguments travel under this key from load_trial() to read_hyperparameters(), which merges
# them into the config's policy_kwargs (rl_zoo3 would replace those wholesale).
_TUNED_POLICY_KWARGS = "_sb3_bcq_tuned_policy_kwargs"


class ZooExperimentManager(ExperimentManager):
    """
    rl_zoo3's ``ExperimentManager`` for the package's algorithms: the dataset from ``--dataset``, the config checked
    before anything is built, no copy of a fixed dataset saved, BCQ's sampler keeping the config's untuned
    ``policy_kwargs``, a diverging trial pruned rather than ending the study.

    :param args: the parsed command line (rl_zoo3's, plus ``dataset``)
    :param dataset: the dataset path from ``--dataset`` (None: the config's ``replay_buffer``)
    :param manager_args: rl_zoo3's ``ExperimentManager`` arguments
    :param manager_kwargs: rl_zoo3's ``ExperimentManager`` keyword arguments
    """

    def __init__(self, args: argparse.Namespace, *manager_args: Any, dataset: str | None = None, **manager_kwargs):
        super().__init__(args, *manager_args, **manager_kwargs)
        self.dataset = dataset
        self.dataset_source: Any = None  # the dataset the run trains from, once the config is read
        args.dataset = dataset  # recorded in args.yml
        self.algo_class = ALGOS[self.algo]
        self.offline = is_offline(self.algo_class)
        self.where = f"{self.algo} config {self.config} for {self.env_name.gym_id}"
        if dataset is not None and not self.offline:
            raise ConfigError(f"--dataset is for offline algorithms; {self.algo} collects its own data")
        if self.optimize_hyperparameters and self.algo not in HYPERPARAMS_SAMPLER:
            raise ConfigError(f"-optimize has no hyperparameter sampler for {self.algo}")
        if self.optimize_hyperparameters and importlib.util.find_spec("pandas") is None:
            # rl_zoo3 writes its report with pandas after the last trial: fail now rather than after the search.
            raise ConfigError("-optimize needs pandas for rl_zoo3's report: pip install pandas")
        if self.storage is not None:
            _check_storage(self.storage)

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        hyperparams, _ = super().read_hyperparameters()
        if self.trial_id == 0 and self.storage and self.study_name:
            # rl_zoo3 tests `if self.trial_id`, which skips the study's first trial: load it here, in its place.
            print("Loading trial 0 from the Optuna study...")
            hyperparams.update(self.load_trial(self.storage, self.study_name, 0))
            hyperparams.update(self.custom_hyperparams or {})
        tuned = hyperparams.pop(_TUNED_POLICY_KWARGS, None)
        if tuned:
            # YAML < trial < command line, as rl_zoo3 orders them, but key by key inside policy_kwargs.
            from_command_line = self.custom_hyperparams is not None and "policy_kwargs" in self.custom_hyperparams
            current = read_literal_strings({"policy_kwargs": hyperparams.get("policy_kwargs") or {}}, self.where)
            current = current["policy_kwargs"]
            hyperparams["policy_kwargs"] = {**tuned, **current} if from_command_line else {**current, **tuned}
        if self.offline:
            if self.dataset is not None:
                hyperparams["replay_buffer"] = self.dataset
                print(f"Dataset (--dataset): {self.dataset}")
            source = hyperparams.get("replay_buffer")
            if isinstance(source, str) and not source.startswith(MINARI_PREFIX):
                hyperparams["replay_buffer"] = os.path.abspath(source)
        validate_hyperparams(self.algo, hyperparams, self.where)
        self.dataset_source = hyperparams.get("replay_buffer") if self.offline else None
        if self.offline:
            check_dataset(
                hyperparams.get("replay_buffer"),
                self.env_name.gym_id,
                hyperparams.get("env_kwargs", self.env_kwargs),
                self.where,
                check_spaces=not (hyperparams.get("env_wrapper") or hyperparams.get("frame_stack")),
            )
        # config.yml keeps the strings as written; the model is built from what safe_literal reads from them.
        saved_hyperparams = OrderedDict(sorted(hyperparams.items()))
        return read_literal_strings(hyperparams, self.where), saved_hyperparams

    def load_trial(self, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True):
        params = super().load_trial(storage, study_name, trial_id, convert)
        if convert and isinstance(params.get("policy_kwargs"), dict):
            params[_TUNED_POLICY_KWARGS] = params.pop("policy_kwargs")
        return params

    def objective(self, trial: optuna.Trial) -> float:
        with base_policy_kwargs(self._hyperparams.get("policy_kwargs")):
            try:
                return super().objective(trial)
            except FloatingPointError as error:
                # rl_zoo3 prunes trials whose losses turn NaN by catching ValueError; ours raise FloatingPointError.
                print(error)
                raise optuna.TrialPruned(str(error)) from error

    def create_callbacks(self) -> None:
        scores = reference_scores(self.dataset_source) if self.dataset_source is not None else None
        if scores is None:
            super().create_callbacks()
            return
        # rl_zoo3 builds its EvalCallback inside this method: hand it SB3's after-evaluation child, which logs
        # eval/normalized_return from the dataset's reference scores.
        print(f"Normalized returns: reference scores {scores.min:g} (0) and {scores.max:g} (100), {scores.source}")
        evaluation = functools.partial(EvalCallback, callback_after_eval=NormalizedReturnCallback(scores))
        with replaced(rl_zoo3.exp_manager, "EvalCallback", evaluation):
            super().create_callbacks()

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        if self.save_replay_buffer and self.offline:
            print(f"Not saving the replay buffer: the dataset is fixed, see replay_buffer in {self.params_path}")
            self.save_replay_buffer = False
        super().save_trained_model(model)


def _check_storage(storage: str) -> None:
    """rl_zoo3 opens a journal file for a name ending in .log and hands anything else to Optuna as a database URL."""
    if storage.endswith(".log") or "://" in storage:
        return
    advice = "; rename it to end in .log" if storage.endswith(".journal") else ""
    raise ConfigError(
        f"--storage {storage!r}: give an Optuna journal file whose name ends in .log (rl_zoo3 recognises journal "
        f"files by that suffix{advice}) or a database URL such as sqlite:///tuning.db or "
        "postgresql://user:password@host/db"
    )


def default_config(algo: str) -> str | None:
    """``zoo_configs/<algo>.yml`` if it exists (None: rl_zoo3's packaged ``hyperparams/<algo>.yml``)."""
    path = ZOO_CONFIG_DIR / f"{algo}.yml"
    return str(path) if path.is_file() else None


def _front_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        add_help=False,
        allow_abbrev=False,
        description="sb3_bcq's additions to rl_zoo3's train (its arguments follow)",
    )
    parser.add_argument(
        "--dataset",
        type=str,
        default=None,
        help="dataset of an offline algorithm: a dataset folder, a .npz/.pkl buffer file, or minari:<id> (a Minari "
        "dataset of the local cache; the minari extra) (overrides the config)",
    )
    parser.add_argument("--algo", type=str, default="bcq", help="algorithm (default: bcq)")
    parser.add_argument(
        "-conf", "--conf-file", type=str, default=None, help=f"config file (default: {ZOO_CONFIG_DIR}/<algo>.yml)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run rl_zoo3's train with the package's algorithms.

    :param argv: the arguments (default: ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    register()
    prog = "python -m sb3_bcq.train"
    front = _front_parser(prog)
    known, rest = front.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        front.print_help()
        print()
    config = known.conf_file or default_config(known.algo)
    # Defaults first: argparse keeps the last occurrence, so the user's own values win.
    zoo_argv = ["--eval-freq", str(PAPER_EVAL_FREQ), "--eval-episodes", str(PAPER_EVAL_EPISODES), *rest]
    zoo_argv += ["--algo", known.algo, *(["-conf", config] if config else [])]
    manager = functools.partial(ZooExperimentManager, dataset=known.dataset)
    # The online algorithms (the behavioural DDPG) train through SB3's own learn(): choose the threads and flush
    # subnormals for the run, as the offline algorithms' learn() does for itself.
    with (
        replaced(rl_zoo3.train, "ExperimentManager", manager),
        replaced(rl_zoo3.train, "StoreDict", SafeStoreDict),
        replaced(sys, "argv", [prog, *zoo_argv]),
        training_threads(),
        flush_denormal(),
    ):
        try:
            rl_zoo3.train.train()
        except ConfigError as error:
            front.exit(2, f"{prog}: error: {error}\n")


__all__ = ["PAPER_EVAL_EPISODES", "PAPER_EVAL_FREQ", "ZooExperimentManager", "default_config", "main"]

if __name__ == "__main__":
    main()
