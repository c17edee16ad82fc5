"""Batch 3's experts: behavioural agents trained on K seeds, the best M kept, and read back for the collectors."""

from __future__ import annotations

import json
import os
import pathlib
from dataclasses import dataclass
from typing import Any

from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_bcq.common.arguments import positive_int, random_seed
from sb3_bcq.common.files import check_output, claimed_output, write_json
from sb3_bcq.common.model_files import ModelFileError, check_model_file, qualified_name, read_model_data
from sb3_bcq.datasets.behavioral import behavioral_class, check_env
from sb3_bcq.datasets.io import package_versions, utc_now
from sb3_bcq.datasets.training import DEFAULT_EVAL_FREQ, train_behavioral

PAPER_N_EXPERTS = 15  # Batch 3: "we train DDPG across 15 seeds,
PAPER_KEEP_EXPERTS = 5  # and select the 5 top performing seeds as the expert policies"
EXPERTS_INDEX = "experts.json"


@dataclass
class ExpertsResult:
    """
    :param path: the experts folder (``seed_<s>.zip`` each, and ``experts.json``)
    :param ranking: every seed with its evaluation, best first
    :param kept: the paths of the kept experts, best first
    """

    path: pathlib.Path
    ranking: list[dict[str, Any]]
    kept: list[pathlib.Path]


def expert_selection(keep_best: bool, eval_freq: int) -> dict[str, Any]:
    """:return: how a seed's saved model is chosen, as :func:`train_experts` compares it with a saved seed's"""
    return {"keep_best": True, "eval_freq": int(eval_freq)} if keep_best else {"keep_best": False}


def expert_selection_of(record: dict[str, Any]) -> dict[str, Any]:
    """:return: :func:`expert_selection` of a saved model's provenance (one saved before ``keep_best``: final)"""
    settings = record.get("settings") or {}
    return expert_selection(bool(settings.get("keep_best", False)), settings.get("eval_freq", 0))


def _describe_selection(selection: dict[str, Any]) -> str:
    if selection["keep_best"]:
        return f"the best of evaluations every {selection['eval_freq']} steps"
    return "the final model"


def train_experts(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    n_seeds: int = PAPER_N_EXPERTS,
    keep: int = PAPER_KEEP_EXPERTS,
    first_seed: int = 0,
    overwrite: bool = False,
    keep_best: bool = False,
    eval_freq: int = DEFAULT_EVAL_FREQ,
    algo: str = "ddpg",
    **kwargs: Any,
) -> ExpertsResult:
    """
    Batch 3's experts: train DDPG on ``n_seeds`` seeds and keep the ``keep`` best by the evaluation return of each
    seed's saved model: its final model (the paper's), or with ``keep_best`` the best of its evaluations every
    ``eval_freq`` env steps and at the end (:func:`~sb3_bcq.datasets.training.train_behavioral`).

    Each seed is saved as ``<out>/seed_<s>.zip`` as soon as it is trained; a rerun skips the seeds already saved
    (and resumes a seed's checkpoint), so an interrupted selection continues. A saved seed of another env, length,
    ``keep_best`` or ``eval_freq`` is refused, never ranked with the others. ``<out>/experts.json`` (written last)
    ranks all seeds and lists the kept ones.

    :param env_id: gymnasium id
    :param steps: env steps per seed (1M)
    :param out: the experts folder
    :param n_seeds: K, seeds to train (15)
    :param keep: M, best seeds kept (5)
    :param first_seed: the seeds are ``first_seed .. first_seed + n_seeds - 1``
    :param overwrite: retrain every seed and replace the folder's contents
    :param keep_best: save each seed's best evaluated model rather than its final one
    :param eval_freq: with ``keep_best``, evaluate every this many env steps (5000)
    :param algo: what each seed trains: ``"ddpg"`` (the paper's) or ``"td3"`` (a stated deviation, see
        :func:`~sb3_bcq.datasets.behavioral.make_expert_td3`); a saved seed of the other one is refused
    :param kwargs: further arguments of :func:`~sb3_bcq.datasets.training.train_behavioral`
    :return: the ranking and the kept experts
    """
    n_seeds, keep = positive_int("n_seeds", n_seeds), positive_int("keep", keep)
    behavioral_class(algo)
    wanted = expert_selection(keep_best, positive_int("eval_freq", eval_freq) if keep_best else 0)
    if keep > n_seeds:
        raise ValueError(f"cannot keep {keep} experts out of {n_seeds} seeds")
    first_seed = random_seed("first_seed", first_seed)
    random_seed("the last seed", first_seed + n_seeds - 1)
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{str(out)!r} exists and is not a folder")
    check_output(out / EXPERTS_INDEX, overwrite)
    check_env(env_id).close()
    with claimed_output(out / EXPERTS_INDEX, overwrite):
        ranking = []
        for seed in range(first_seed, first_seed + n_seeds):
            path = out / f"seed_{seed}.zip"
            record_path = path.with_suffix(".json")
            if path.is_file() and record_path.is_file() and not overwrite:
                record = json.loads(record_path.read_text())
                if record.get("env_id") != env_id or record.get("steps") != steps:
                    raise ValueError(
                        f"{str(path)!r} is an expert of another run ({record.get('env_id')}, {record.get('steps')} "
                        "steps)"
                    )
                trained = (record.get("settings") or {}).get("algo", "ddpg")
                if trained != algo:
                    raise ValueError(
                        f"{str(path)!r} is an expert trained with {trained}, not {algo}: train into another folder, "
                        "or pass overwrite=True (--overwrite) to retrain every seed"
                    )
                found = expert_selection_of(record)
                if found != wanted:
                    raise ValueError(
                        f"{str(path)!r} is an expert saved with another selection ({_describe_selection(found)}, "
                        f"not {_describe_selection(wanted)}): train into another folder, or pass overwrite=True "
                        "(--overwrite) to retrain every seed"
                    )
                evaluation = record["evaluation"]
                kept_step = record.get("selection", {}).get("step", record.get("steps"))
            else:
                result = train_behavioral(
                    env_id,
                    steps,
                    path,
                    seed=seed,
                    overwrite=overwrite,
                    keep_best=keep_best,
                    eval_freq=eval_freq,
                    algo=algo,
                    **kwargs,
                )
                evaluation, kept_step = result.evaluation, result.selection["step"]
            ranking.append(
                {
                    "seed": seed,
                    "path": path.name,
                    "step": kept_step,
                    "mean_return": evaluation["mean_return"],
                    "std_return": evaluation["std_return"],
                }
            )
        ranking.sort(key=lambda entry: entry["mean_return"], reverse=True)
        if keep_best:
            selection = (
                f"each seed's best model of its evaluations every {eval_freq} env steps and at the end, seeds ranked "
                "by that kept model's mean return (deterministic, evaluation env seeded seed + 100 at every "
                "evaluation)"
            )
        else:
            selection = "best final evaluation return (deterministic, evaluation env seeded seed + 100)"
        index: dict[str, Any] = {
            "env_id": env_id,
            "steps": steps,
            "n_seeds": n_seeds,
            "keep": keep,
            "selection": selection,
            "keep_best": keep_best,
            "eval_freq": eval_freq if keep_best else None,
            "algo": algo,
            "ranking": ranking,
            "kept": [entry["path"] for entry in ranking[:keep]],
            "versions": package_versions(),
            "created": utc_now(),
        }
        write_json(out / EXPERTS_INDEX, index)
    return ExpertsResult(out, ranking, [out / name for name in index["kept"]])


def _expert_class(path: pathlib.Path) -> type[DDPG] | type[TD3]:
    """
    The class that trained an expert file, from the provenance it holds (read without unpickling): TD3 for an expert
    :func:`~sb3_bcq.datasets.training.train_behavioral` trained with ``algo="td3"``, DDPG otherwise (SB3's DDPG also
    reads a TD3 file).
    """
    try:
        provenance = read_model_data(path).get("behavioral_provenance")
    except ModelFileError:
        return DDPG  # check_model_file names the problem
    trained = provenance.get("algo") if isinstance(provenance, dict) else None
    return TD3 if trained == qualified_name(TD3) else DDPG


def load_expert(
    expert: str | os.PathLike | BaseAlgorithm, env_id: str | None = None, rank: int = 0, device: str = "cpu"
) -> tuple[BaseAlgorithm, str, dict[str, Any], pathlib.Path | None]:
    """
    Load an expert and check it against the env.

    :param expert: an SB3 DDPG/TD3 ``.zip``, an experts folder written by :func:`train_experts` (its kept expert
        of rank ``rank``), or a loaded model
    :param env_id: the env to collect in; None: the env the expert's provenance names
    :param rank: which kept expert of a folder (0: the best)
    :param device: torch device
    :return: the model, the env id, the expert's provenance (empty if unknown) and its file
    """
    path: pathlib.Path | None = None
    if isinstance(expert, BaseAlgorithm):
        model = expert
    else:
        path = pathlib.Path(expert)
        if path.is_dir():
            index_file = path / EXPERTS_INDEX
            if not index_file.is_file():
                raise FileNotFoundError(f"{str(path)!r} is a folder without {EXPERTS_INDEX}: pass an expert .zip")
            kept = json.loads(index_file.read_text())["kept"]
            if not 0 <= rank < len(kept):
                raise ValueError(f"rank must be in [0, {len(kept)}) for {str(path)!r}, got {rank}")
            path = path / kept[rank]
        if not path.is_file():
            raise FileNotFoundError(f"no expert at {str(path)!r}")
        agent = _expert_class(path)
        check_model_file(path, agent)
        try:
            # buffer_size=1: acting needs no replay buffer.
            model = agent.load(path, device=device, buffer_size=1)
        except Exception as error:
            raise ValueError(f"{str(path)!r} is not an SB3 DDPG/TD3 model: {error}") from error
    provenance = dict(getattr(model, "behavioral_provenance", None) or {})
    if not provenance and path is not None and path.with_suffix(".json").is_file():
        provenance = json.loads(path.with_suffix(".json").read_text())
    trained_on = provenance.get("env_id")
    if env_id is None:
        if trained_on is None:
            raise ValueError("the expert does not record the env it was trained on: pass env_id (--env)")
        env_id = trained_on
    elif trained_on is not None and trained_on != env_id:
        raise ValueError(f"the expert was trained on {trained_on}, not on {env_id}")
    env = check_env(env_id)
    for name in ("observation_space", "action_space"):
        if getattr(model, name) != getattr(env, name):
            env.close()
            raise ValueError(
                f"the expert was trained on another env: its {name.replace('_', ' ')} is {getattr(model, name)}, "
                f"{env_id}'s is {getattr(env, name)}"
            )
    env.close()
    return model, env_id, provenance, path


__all__ = ["EXPERTS_INDEX", "ExpertsResult", "load_expert", "train_experts"]
