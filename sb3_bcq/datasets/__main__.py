"""``python -m sb3_bcq.datasets``: the paper's datasets from the command line, one subcommand per kind.

::

    python -m sb3_bcq.datasets behavioral   --env Hopper-v5 --steps 1000000 --seed 0 --out experts/hopper.zip
    python -m sb3_bcq.datasets fixed        --env Hopper-v5 --steps 1000000 --out data/hopper-fixed
    python -m sb3_bcq.datasets imitation    --expert experts/hopper.zip --size 1000000 --out data/hopper-imitation
    python -m sb3_bcq.datasets noisy-expert --expert experts/hopper.zip --size 100000 --out data/hopper-noisy
    python -m sb3_bcq.datasets random       --env Pendulum-v1 --size 5000 --out data/pendulum-random
    python -m sb3_bcq.datasets concurrent   --env Hopper-v5 --steps 1000000 --learners bcq --out runs/hopper-concurrent
    python -m sb3_bcq.datasets discrete     --env CartPole-v1 --steps 50000 --size 100000 --out data/cartpole-dqn
    python -m sb3_bcq.datasets verify       data/hopper-noisy
    python -m sb3_bcq.datasets import-npz   logged.npz --out data/logged
    python -m sb3_bcq.datasets export-minari data/hopper-noisy --id sb3_bcq/hopper-noisy-v0
    python -m sb3_bcq.datasets reference-scores data/hopper-noisy
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from collections.abc import Sequence
from typing import Any

import torch as th

from sb3_bcq.algorithms import offline_algorithm, offline_algorithms
from sb3_bcq.common.arguments import (
    comma_separated_whole_numbers,
    command_line,
    layer_sizes,
    non_negative_int,
    number,
    positive_int,
    probability,
    standard_deviation,
)
from sb3_bcq.common.buffers import DatasetError
from sb3_bcq.common.evaluation import PAPER_EVAL_EPISODES, PAPER_EVAL_FREQ
from sb3_bcq.common.files import OutputBusyError
from sb3_bcq.common.threads import THREADS_VARIABLE
from sb3_bcq.datasets.arrays import import_npz
from sb3_bcq.datasets.behavioral import BEHAVIORAL_ALGOS, PAPER_EXPLORATION_STD
from sb3_bcq.datasets.behavioral_run import DEFAULT_CHECKPOINT_FREQ
from sb3_bcq.datasets.collected import (
    PAPER_NOISY_RANDOM_PROB,
    PAPER_NOISY_SIZE,
    PAPER_NOISY_STD,
    PAPER_RANDOM_SIZE,
    make_imitation,
    make_noisy_expert,
    make_random,
)
from sb3_bcq.datasets.concurrent import OfflineLearner, run_concurrent
from sb3_bcq.datasets.discrete import PAPER_LOW_NOISE_PROB, PAPER_RANDOM_ACTION_PROB, PAPER_SIZE, make_discrete
from sb3_bcq.datasets.experts import train_experts
from sb3_bcq.datasets.fixed import PAPER_FIXED_STD, make_fixed
from sb3_bcq.datasets.imported import add_reference_scores
from sb3_bcq.datasets.io import convert, load_provenance, verify_dataset
from sb3_bcq.datasets.minari import export_minari
from sb3_bcq.datasets.subset import take_last
from sb3_bcq.datasets.training import DEFAULT_EVAL_FREQ, train_behavioral

PICKLE_WARNING = (
    "Loading a .pkl executes code: only convert or load pickles you made or trust; the .npz twin is read without "
    "unpickling anything."
)
# Learner names of the concurrent run before every name went through one table (sb3_bcq.algorithms).
RENAMED_LEARNERS = {"ddpg": "offline_ddpg", "dqn": "dqn_discretized"}

_count = command_line(positive_int)
_non_negative_count = command_line(non_negative_int)
_probability = command_line(probability, number)
_std = command_line(standard_deviation, number)
_net_arch = command_line(layer_sizes, comma_separated_whole_numbers)


def _learner_names(text: str) -> list[str]:
    """``--learners``: learner names, each an offline algorithm of sb3_bcq.algorithms, resolved here once."""
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of learners, e.g. bcq")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"each learner once, got {','.join(names)}")
    for name in names:
        if name in RENAMED_LEARNERS:
            raise argparse.ArgumentTypeError(
                f"the learner {name!r} is now called {RENAMED_LEARNERS[name]!r}: learners take the names of "
                "sb3_bcq.algorithms (the zoo's --algo names), where 'ddpg' is the online behavioural DDPG"
            )
        try:
            offline_algorithm(name)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
    return names


def _add_common(parser: argparse.ArgumentParser, seed_help: str) -> None:
    parser.add_argument("--seed", type=int, default=0, help=f"{seed_help} (default: 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace the output if it exists (default: refuse)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--num-threads",
        type=_count,
        default=None,
        help="torch CPU threads (default: one per core found idle when training starts, sb3_bcq.common.threads)",
    )


def _add_training(parser: argparse.ArgumentParser, noise_std: float, noise_help: str) -> None:
    parser.add_argument("--env", required=True, help="gymnasium env id with a bounded Box action space, e.g. Hopper-v5")
    parser.add_argument("--steps", type=_count, required=True, help="env steps to train the DDPG for (paper: 1e6)")
    parser.add_argument(
        "--noise-std",
        type=_std,
        default=noise_std,
        help=f"σ of the Gaussian exploration noise in the scaled action space [-1, 1] ({noise_help}; default: "
        f"{noise_std})",
    )
    parser.add_argument(
        "--stock",
        action="store_true",
        help="SB3's stock DDPG settings instead of the paper's (Appendix D: late-action critic, critic L2 1e-2, "
        "actor lr 1e-4, batch 100, training after each episode)",
    )
    parser.add_argument(
        "--learning-starts",
        type=_non_negative_count,
        default=None,
        help="uniformly random warm-up steps (default: 10000 for HalfCheetah, 1000 for Hopper, Walker2d and other "
        "envs; SB3's 100 with --stock)",
    )
    parser.add_argument(
        "--net-arch", type=_net_arch, default=None, help="hidden layer sizes of actor and critic (default: 400,300)"
    )
    parser.add_argument(
        "--checkpoint-freq",
        type=_non_negative_count,
        default=DEFAULT_CHECKPOINT_FREQ,
        help="checkpoint model and buffer into <out>.partial every this many steps, 0 for never (default: "
        f"{DEFAULT_CHECKPOINT_FREQ}); rerunning the same command resumes from the checkpoint",
    )
    parser.add_argument("--no-resume", action="store_true", help="discard a checkpoint in <out>.partial and start over")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu, the fastest for these MLPs)")


def _add_expert(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--expert",
        required=True,
        help="an SB3 DDPG .zip (from the behavioral subcommand or elsewhere), or an experts folder written by "
        "behavioral --n-seeds (its kept expert of rank --rank)",
    )
    parser.add_argument("--rank", type=int, default=0, help="which kept expert of an experts folder, 0 the best")
    parser.add_argument(
        "--env", default=None, help="env id (default: the env the expert was trained on; required if unrecorded)"
    )


def build_parser() -> argparse.ArgumentParser:
    """:return: the command-line parser"""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_bcq.datasets",
        description=(
            "Make the BCQ paper's datasets with SB3's DDPG (Section 3.2, Appendices B-D). Each dataset is a folder "
            "with replay_buffer.pkl (SB3's save_replay_buffer), replay_buffer.npz (the same data without pickle, "
            "plus the simulator state before each transition) and provenance.json. " + PICKLE_WARNING
        ),
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    behavioral = commands.add_parser(
        "behavioral",
        help="train behavioural DDPG(s): an expert .zip, or K seeds keeping the best M (Batch 3)",
        description="Train the paper's behavioural DDPG (Appendix D) with N(0, 0.1) exploration and save it as an "
        "SB3 .zip with its provenance (<out>.json). With --n-seeds K > 1, train K seeds into the folder --out "
        "(seed_<s>.zip each) and rank them by evaluation return in experts.json, keeping the best --keep "
        "(paper: 15 and 5). The saved model is the final one (the paper's), or with --keep-best the best of "
        "noise-free evaluations every --eval-freq steps and at the end.",
    )
    _add_training(behavioral, PAPER_EXPLORATION_STD, "Table 1")
    behavioral.add_argument("--out", required=True, help="the .zip to write, or a folder with --n-seeds > 1")
    behavioral.add_argument(
        "--n-seeds", type=_count, default=1, help="K, seeds to train, from --seed on (paper: 15; default: 1)"
    )
    behavioral.add_argument("--keep", type=_count, default=None, help="M, best seeds to keep (paper: 5; default: K)")
    behavioral.add_argument(
        "--n-eval-episodes",
        type=_count,
        default=PAPER_EVAL_EPISODES,
        help=f"episodes of the final evaluation, and of each evaluation with --keep-best (default: "
        f"{PAPER_EVAL_EPISODES})",
    )
    behavioral.add_argument(
        "--keep-best",
        action="store_true",
        help="save the best model of deterministic evaluations every --eval-freq steps and at the end (each on the "
        "evaluation env seeded seed + 100) instead of the final model; the provenance records the kept step, its "
        "return and every evaluation, and the checkpoints keep them (default: the final model, as the paper)",
    )
    behavioral.add_argument(
        "--eval-freq",
        type=_count,
        default=None,
        help=f"with --keep-best: evaluate every this many env steps (default: {DEFAULT_EVAL_FREQ})",
    )
    behavioral.add_argument(
        "--algo",
        choices=tuple(BEHAVIORAL_ALGOS),
        default="ddpg",
        help="what to train: ddpg (the paper's, default) or td3 (SB3's TD3 with the TD3 paper's settings, for "
        "experts where DDPG stays weak; a deviation from the paper, recorded in the provenance)",
    )
    _add_common(behavioral, "seed of the DDPG, env and noise; evaluation uses seed + 100")

    fixed = commands.add_parser(
        "fixed",
        help="Batch 1: every transition of a DDPG trained with N(0, 0.5) noise",
        description="Batch 1 (fixed buffer): train a DDPG for --steps steps with N(0, 0.5) exploration noise and "
        "keep every transition it experienced (its own replay buffer); the trained DDPG is saved in the folder.",
    )
    _add_training(fixed, PAPER_FIXED_STD, "Batch 1")
    fixed.add_argument("--out", required=True, help="the dataset folder to write")
    _add_common(fixed, "seed of the DDPG, env and noise")

    imitation = commands.add_parser(
        "imitation",
        help="Batch 3: an expert's transitions without noise",
        description="Batch 3 (imitation): the expert collects --size transitions with its deterministic actions.",
    )
    _add_expert(imitation)
    imitation.add_argument("--size", type=_count, required=True, help="number of transitions (paper: 1e6)")
    imitation.add_argument("--out", required=True, help="the dataset folder to write")
    _add_common(imitation, "seed of the env")

    noisy = commands.add_parser(
        "noisy-expert",
        help="Batch 4: an expert's transitions, random w.p. 0.3, else N(0, 0.3) noise",
        description="Batch 4 (robust imitation): the expert collects --size transitions, taking a uniformly random "
        "action with probability --random-prob and adding N(0, --noise-std) to its other actions (scaled action "
        "space, clipped to [-1, 1]).",
    )
    _add_expert(noisy)
    noisy.add_argument(
        "--size", type=_count, default=PAPER_NOISY_SIZE, help="number of transitions (default: paper's 1e5)"
    )
    noisy.add_argument(
        "--random-prob",
        type=_probability,
        default=PAPER_NOISY_RANDOM_PROB,
        help=f"probability of a uniformly random action (default: {PAPER_NOISY_RANDOM_PROB})",
    )
    noisy.add_argument(
        "--noise-std",
        type=_std,
        default=PAPER_NOISY_STD,
        help=f"σ of the noise on the other actions (default: {PAPER_NOISY_STD})",
    )
    noisy.add_argument("--out", required=True, help="the dataset folder to write")
    _add_common(noisy, "seed of the env and the noise")

    random = commands.add_parser(
        "random",
        help="Appendix B: a uniformly random policy",
        description="Appendix B: --size transitions of a uniformly random policy (paper: 5000 on Pendulum, Reacher).",
    )
    random.add_argument("--env", required=True, help="gymnasium env id with a bounded Box action space")
    random.add_argument(
        "--size", type=_count, default=PAPER_RANDOM_SIZE, help="number of transitions (default: paper's 5000)"
    )
    random.add_argument("--out", required=True, help="the dataset folder to write")
    _add_common(random, "seed of the env and the actions")

    discrete = commands.add_parser(
        "discrete",
        help="Discrete BCQ's batch: an SB3 DQN, low-noise episodes w.p. 0.2, else 0.2 random actions",
        description="Discrete BCQ's data (Fujimoto et al. 2019, Benchmarking Batch Deep RL Algorithms): train SB3's "
        "DQN for --steps env steps with the authors' settings (or load --expert), then collect --size transitions. "
        "Each episode is low-noise with probability --low-noise-prob (random actions only w.p. 0.001 on Atari, "
        "never elsewhere), the others take a uniformly random action with probability --random-prob. Needs a "
        "Discrete action space; LunarLander-v3 needs the box2d extra, Atari ids (BreakoutNoFrameskip-v4...) the "
        "atari extra, and get SB3's AtariWrapper and 4 stacked frames.",
    )
    discrete.add_argument(
        "--env", default=None, help="gymnasium env id (with --expert: default the env its dataset folder records)"
    )
    source = discrete.add_mutually_exclusive_group(required=True)
    source.add_argument("--steps", type=_count, help="env steps to train the behavioural DQN for")
    source.add_argument("--expert", help="an SB3 DQN .zip to collect with, instead of training one")
    discrete.add_argument(
        "--size", type=_count, default=PAPER_SIZE, help=f"transitions to collect (default: the authors' {PAPER_SIZE})"
    )
    discrete.add_argument(
        "--low-noise-prob",
        type=_probability,
        default=PAPER_LOW_NOISE_PROB,
        help=f"probability that an episode is low-noise (default: {PAPER_LOW_NOISE_PROB})",
    )
    discrete.add_argument(
        "--random-prob",
        type=_probability,
        default=PAPER_RANDOM_ACTION_PROB,
        help=f"random actions in the other episodes (default: {PAPER_RANDOM_ACTION_PROB})",
    )
    discrete.add_argument(
        "--n-eval-episodes",
        type=_non_negative_count,
        default=PAPER_EVAL_EPISODES,
        help=f"greedy episodes evaluating the DQN, in the provenance; 0 for none (default: {PAPER_EVAL_EPISODES})",
    )
    discrete.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    discrete.add_argument("--out", required=True, help="the dataset folder to write")
    _add_common(discrete, "seed of the DQN, the env and the noise; the evaluation env is seeded seed + 100")

    concurrent = commands.add_parser(
        "concurrent",
        help="Batch 2: offline learners train on a DDPG's growing buffer",
        description="Batch 2 (concurrent learning): a DDPG with N(0, 0.1) noise learns online while each learner "
        "trains on the same growing buffer, one gradient step per env step after each episode; all are evaluated "
        "every --eval-freq steps. Writes <out>/behavioral, <out>/<learner> (evaluations.npz, model.zip), "
        "<out>/dataset (the final buffer) and <out>/run.json.",
    )
    _add_training(concurrent, PAPER_EXPLORATION_STD, "Batch 2")
    concurrent.add_argument(
        "--learners",
        type=_learner_names,
        dest="learner_names",
        metavar="LEARNERS",
        default=["bcq"],
        help="comma-separated offline learners, among: "
        + ", ".join(sorted(offline_algorithms()))
        + " (default: bcq; the names of sb3_bcq.algorithms, as the zoo's --algo)",
    )
    concurrent.add_argument(
        "--eval-freq",
        type=_non_negative_count,
        default=PAPER_EVAL_FREQ,
        help=f"evaluate every this many env steps, 0 for never (default: {PAPER_EVAL_FREQ})",
    )
    concurrent.add_argument(
        "--n-eval-episodes",
        type=_count,
        default=PAPER_EVAL_EPISODES,
        help=f"episodes per evaluation (default: {PAPER_EVAL_EPISODES})",
    )
    concurrent.add_argument("--out", required=True, help="the run folder to write")
    _add_common(concurrent, "seed of the DDPG, env, noise and learners; evaluations use seed + 100 + k")

    convert = commands.add_parser(
        "convert",
        help="convert between SB3's replay_buffer.pkl and the pickle-free .npz",
        description="Convert a replay buffer between SB3's pickle and the pickle-free .npz, losslessly; a dataset "
        "folder gains the twin it lacks. " + PICKLE_WARNING,
    )
    convert.add_argument("source", help="a .pkl or .npz file, or a dataset folder holding one of them")
    convert.add_argument(
        "destination", nargs="?", default=None, help="the file to write (default: the source with the other suffix)"
    )
    convert.add_argument("--overwrite", action="store_true", help="replace the destination if it exists")

    subset = commands.add_parser(
        "subset",
        help="write a dataset's most recent transitions as a dataset folder of their own",
        description="Write the --last most recent transitions of a dataset folder (per env column, in chronological "
        "order, with their simulator states and the source's provenance and behavioural model) as a new dataset "
        "folder; its provenance names the source and the rows taken.",
    )
    subset.add_argument("folder", help="the source dataset folder")
    subset.add_argument("--last", type=_count, required=True, help="transitions to keep, counted back from the newest")
    subset.add_argument("--out", required=True, help="the dataset folder to write")
    subset.add_argument("--overwrite", action="store_true", help="replace an existing folder")

    info = commands.add_parser(
        "info",
        help="print a dataset folder's provenance",
        description="Print a dataset's provenance (without the per-episode lists).",
    )
    info.add_argument("folder", help="a dataset folder")

    verify = commands.add_parser(
        "verify",
        help="check a dataset folder's files against the SHA-256 its provenance records",
        description="Check every file that a dataset folder's provenance.json records (replay_buffer.npz, "
        "replay_buffer.pkl, behavioral_model.zip) against its SHA-256: prints each file's state, and fails (exit "
        "status 2) if one is missing or differs. load_dataset does the same check before it reads a folder.",
    )
    verify.add_argument("folder", help="a dataset folder")
    _add_exchange_commands(commands)
    return parser


def _add_reference_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--ref-min-score", type=number, default=None, help="reference score 0: a random policy's average return"
    )
    parser.add_argument(
        "--ref-max-score", type=number, default=None, help="reference score 100: an expert's average return"
    )


def _add_exchange_commands(commands: Any) -> None:
    """Data in and out of other formats: import-npz, export-minari, reference-scores."""
    imported = commands.add_parser(
        "import-npz",
        help="write logged (s, a, r, s') arrays of a .npz as a dataset folder (no env needed)",
        description="Read a .npz of named arrays (observations, actions in the env's units, rewards, "
        "next_observations, terminals; optional timeouts, action_low/action_high, observation_low/observation_high, "
        "and further per-transition arrays such as qpos/qvel) without unpickling anything, check it, and write a "
        "dataset folder. Without the action bounds, the actions are scaled from those of --env's env, else from the "
        "data's own bounds (with a warning). BCQ('MlpPolicy', None, "
        "replay_buffer=DIR) trains from it with no simulator.",
    )
    imported.add_argument("file", help="the .npz of named arrays")
    imported.add_argument("--out", required=True, help="the dataset folder to write")
    imported.add_argument("--env", default=None, help="the gymnasium id the data was recorded in, if any")
    _add_reference_arguments(imported)
    imported.add_argument("--overwrite", action="store_true", help="replace an existing folder")

    exported = commands.add_parser(
        "export-minari",
        help="write a dataset folder as a Minari dataset (the minari extra)",
        description="Write one of our dataset folders into the local Minari cache (MINARI_DATASETS_PATH) with "
        "minari.create_dataset_from_buffers: actions in the env's units, simulator states and other extras as "
        "per-step infos, the provenance as metadata (sb3_bcq_provenance), and reference scores (default: the "
        "folder's recorded ones, else the random policy's return measured by Minari and the data's mean episode "
        "return) so that minari.get_normalized_score works.",
    )
    exported.add_argument("folder", help="a dataset folder")
    exported.add_argument("--id", required=True, dest="dataset_id", help="the Minari id, <namespace>/<name>-v0")
    _add_reference_arguments(exported)
    exported.add_argument(
        "--ref-episodes", type=_count, default=100, help="episodes of Minari's random-policy score (default: 100)"
    )
    exported.add_argument("--author", default=None, help="Minari's author field")
    exported.add_argument("--author-email", default=None, help="Minari's author_email field")
    exported.add_argument("--code-permalink", default=None, help="Minari's code_permalink field")
    exported.add_argument("--description", default=None, help="Minari's description field")
    exported.add_argument("--overwrite", action="store_true", help="replace a Minari dataset of the same id")

    scores = commands.add_parser(
        "reference-scores",
        help="record reference scores (normalised returns) in a dataset folder's provenance",
        description="Record the two reference returns of the normalised score 100 x (R - min) / (max - min) in a "
        "dataset folder's provenance.json (the data files are untouched). Defaults: min, the average return of a "
        "uniformly random policy in the dataset's env; max, the behavioural policy's (the data's mean complete "
        "episode return). Evaluations of runs on the dataset then log eval/normalized_return.",
    )
    scores.add_argument("folder", help="a dataset folder")
    _add_reference_arguments(scores)
    scores.add_argument(
        "--episodes", type=_count, default=100, help="episodes of the random policy's measurement (default: 100)"
    )
    scores.add_argument("--seed", type=_count, default=0, help="seed of the random policy and its env (default: 0)")


def _training_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "exploration_std": args.noise_std,
        "paper": not args.stock,
        "learning_starts": args.learning_starts,
        "net_arch": args.net_arch,
        "checkpoint_freq": args.checkpoint_freq,
        "resume": not args.no_resume,
        "progress_bar": not args.no_progress,
        "device": args.device,
    }


def _summary(provenance: dict[str, Any]) -> str:
    episodes = provenance.get("episodes", {})
    count, mean, std = episodes.get("count", 0), episodes.get("mean_return"), episodes.get("std_return")
    returns = (
        "no complete episode"
        if not count or mean is None
        else f"{count} complete episodes, return {mean:.1f} ± {std:.1f}"
    )
    return (
        f"{provenance.get('kind')} dataset of {provenance.get('size')} transitions on {provenance.get('env_id')}: "
        f"{returns}"
    )


def run(args: argparse.Namespace) -> str:
    """
    Carry out one parsed command.

    :param args: the parsed arguments
    :return: a one-line summary to print
    """
    command = args.command
    if getattr(args, "num_threads", None):
        os.environ[THREADS_VARIABLE] = str(args.num_threads)  # every training run of the command keeps it
        th.set_num_threads(args.num_threads)
    if command == "behavioral":
        keep = args.n_seeds if args.keep is None else args.keep
        if args.eval_freq is not None and not args.keep_best:
            raise ValueError("--eval-freq is the frequency of --keep-best's evaluations: pass --keep-best too")
        common = {
            **_training_kwargs(args),
            "n_eval_episodes": args.n_eval_episodes,
            "keep_best": args.keep_best,
            "eval_freq": DEFAULT_EVAL_FREQ if args.eval_freq is None else args.eval_freq,
            "algo": args.algo,
        }
        if args.n_seeds == 1 and pathlib.Path(args.out).suffix == ".zip":
            trained = train_behavioral(
                args.env, args.steps, args.out, seed=args.seed, overwrite=args.overwrite, **common
            )
            mean, std = trained.evaluation["mean_return"], trained.evaluation["std_return"]
            kept = f" (kept step {trained.selection['step']})" if args.keep_best else ""
            return f"saved {trained.path}: evaluation return {mean:.1f} ± {std:.1f}{kept}"
        if pathlib.Path(args.out).suffix == ".zip":
            raise ValueError("with --n-seeds > 1, --out is the experts folder, not a .zip")
        experts = train_experts(
            args.env,
            args.steps,
            args.out,
            n_seeds=args.n_seeds,
            keep=keep,
            first_seed=args.seed,
            overwrite=args.overwrite,
            **common,
        )
        best = experts.ranking[0]
        return (
            f"ranked {len(experts.ranking)} seeds in {experts.path}; kept {len(experts.kept)}, best seed "
            f"{best['seed']} ({best['mean_return']:.1f})"
        )
    if command == "fixed":
        result = make_fixed(
            args.env, args.steps, args.out, seed=args.seed, overwrite=args.overwrite, **_training_kwargs(args)
        )
        return f"wrote {result.path}: {_summary(result.provenance)}"
    if command in ("imitation", "noisy-expert"):
        common = {
            "env_id": args.env,
            "seed": args.seed,
            "rank": args.rank,
            "overwrite": args.overwrite,
            "progress_bar": not args.no_progress,
        }
        if command == "imitation":
            result = make_imitation(args.expert, args.size, args.out, **common)
        else:
            result = make_noisy_expert(
                args.expert,
                args.size,
                args.out,
                random_action_prob=args.random_prob,
                noise_std=args.noise_std,
                **common,
            )
        return f"wrote {result.path}: {_summary(result.provenance)}"
    if command == "random":
        result = make_random(
            args.env, args.size, args.out, seed=args.seed, overwrite=args.overwrite, progress_bar=not args.no_progress
        )
        return f"wrote {result.path}: {_summary(result.provenance)}"
    if command == "discrete":
        path, provenance = make_discrete(
            args.out,
            args.env,
            steps=args.steps,
            expert=args.expert,
            size=args.size,
            seed=args.seed,
            low_noise_prob=args.low_noise_prob,
            random_action_prob=args.random_prob,
            n_eval_episodes=args.n_eval_episodes,
            overwrite=args.overwrite,
            progress_bar=not args.no_progress,
            device=args.device,
        )
        return f"wrote {path}: {_summary(provenance)}"
    if command == "concurrent":
        training_kwargs = _training_kwargs(args)
        factories = {
            name: OfflineLearner(offline_algorithms()[name], args.env, seed=args.seed, device=args.device)
            for name in args.learner_names
        }
        outcome = run_concurrent(
            args.env,
            args.steps,
            args.out,
            learners=factories,
            seed=args.seed,
            eval_freq=args.eval_freq,
            n_eval_episodes=args.n_eval_episodes,
            overwrite=args.overwrite,
            **training_kwargs,
        )
        finals = ", ".join(
            f"{name} {sum(history['results'][-1]) / len(history['results'][-1]):.1f}"
            for name, history in outcome.evaluations.items()
            if history["results"]
        )
        return f"wrote {outcome.path}" + (f": final evaluation returns {finals}" if finals else "")
    if command == "convert":
        return f"wrote {convert(args.source, args.destination, overwrite=args.overwrite)}"
    if command == "subset":
        folder = take_last(args.folder, args.out, args.last, overwrite=args.overwrite)
        return f"wrote {folder}: {_summary(load_provenance(folder))}"
    if command == "verify":
        results = verify_dataset(args.folder)
        report = "\n".join(f"{state:>8}  {name}" for name, state in results.items())
        if any(state != "ok" for state in results.values()):
            raise DatasetError(f"{args.folder!r} fails verification:\n{report}")
        return f"{report}\n{args.folder}: every recorded file has its recorded SHA-256"
    if command == "import-npz":
        folder = import_npz(args.file, args.out, args.env, args.ref_min_score, args.ref_max_score, args.overwrite)
        return f"wrote {folder}: {_summary(load_provenance(folder))}"
    if command == "export-minari":
        written = export_minari(
            args.folder,
            args.dataset_id,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            reference_episodes=args.ref_episodes,
            author=args.author,
            author_email=args.author_email,
            code_permalink=args.code_permalink,
            description=args.description,
            overwrite=args.overwrite,
        )
        scores = written.reference_scores
        shown = "no reference scores" if scores is None else f"reference scores {scores.min:.1f} / {scores.max:.1f}"
        return f"wrote Minari dataset {written.dataset_id} ({written.path}): {written.episodes} episodes, " + (
            f"{written.steps} steps, {shown}"
        )
    if command == "reference-scores":
        recorded = add_reference_scores(args.folder, args.ref_min_score, args.ref_max_score, args.episodes, args.seed)
        return f"{args.folder}: reference scores min {recorded.min:.2f}, max {recorded.max:.2f} ({recorded.source})"
    if command == "info":
        provenance = load_provenance(args.folder)
        summary = dict(provenance)
        summary["episodes"] = {
            key: value for key, value in provenance.get("episodes", {}).items() if key not in ("returns", "lengths")
        }
        return json.dumps(summary, indent=2)
    raise AssertionError(command)


def main(argv: Sequence[str] | None = None) -> int:
    """
    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        print(run(args))
    except (ValueError, FileExistsError, FileNotFoundError, DatasetError, OutputBusyError, ImportError) as error:
        parser.exit(2, f"{parser.prog} {args.command}: error: {error}\n")
    except KeyboardInterrupt:
        out = getattr(args, "out", None)
        hint = f"; rerun the same command to resume from the checkpoint in {out}.partial" if out else ""
        print(f"\ninterrupted{hint}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
