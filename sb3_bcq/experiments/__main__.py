"""``python -m sb3_bcq.experiments``: one command per figure, grids, plots, tables and status.

::

    python -m sb3_bcq.experiments figure3 --env Hopper-v5 --scale small      # runs what is missing, then plots
    python -m sb3_bcq.experiments figure2 --env Hopper-v5 --scale small      # shares figure3's finished runs
    python -m sb3_bcq.experiments figure4 --env Hopper-v5 --scale small
    python -m sb3_bcq.experiments figure5 --scale small                      # Pendulum-v1 and Reacher-v5
    python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/hopper_small.yml --out runs/experiments/small \
        --author-code ../BCQ          # or SB3_BCQ_AUTHOR_CODE=../BCQ: the author's code, a copy outside this repo
    python -m sb3_bcq.experiments grid sb3_bcq/experiments/grids/noisy_medium.yml --out runs/experiments/medium
    python -m sb3_bcq.experiments status runs/experiments/small
    python -m sb3_bcq.experiments plot runs/experiments/small --figure figure3
    python -m sb3_bcq.experiments table runs/experiments/small --figure figure3

A stopped grid (a killed process, a restarted machine) continues where it stopped when the same command runs again.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from collections.abc import Sequence

from sb3_bcq.common.arguments import command_line, non_negative_int, positive_int
from sb3_bcq.experiments.figure_data import FIGURES
from sb3_bcq.experiments.figures import plot_figure
from sb3_bcq.experiments.folders import is_done
from sb3_bcq.experiments.grid import format_status, grid_status, run_grid
from sb3_bcq.experiments.planning import (
    AUTHOR_ALGO,
    AUTHOR_CODE_VARIABLE,
    GridError,
    GridSpec,
    critical_path_seconds,
    estimate_wall_seconds,
    plan,
)
from sb3_bcq.experiments.scales import SCALES
from sb3_bcq.experiments.tables import write_table
from sb3_bcq.experiments.task import run_task

FIGURE_HELP = {
    "figure2": "DDPG in the fixed, concurrent and imitation settings (Section 3.2)",
    "figure3": "BCQ, DDPG, DQN, BC and VAE-BC in the fixed, concurrent and imitation settings (Section 5)",
    "figure4": "the same algorithms on imperfect demonstrations (Batch 4)",
    "figure5": "BCQ and DDPG on 5000 random transitions of Pendulum-v1 and Reacher-v5 (Appendix B)",
}
DEFAULT_ENVS = {"figure2": ["Hopper-v5"], "figure3": ["Hopper-v5"], "figure4": ["Hopper-v5"]}


_positive = command_line(positive_int)
_non_negative = command_line(non_negative_int)


def _add_runner(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="where tasks run (default: local)")
    parser.add_argument(
        "--workers",
        type=_positive,
        default=None,
        help="local: parallel tasks (default: CPUs / num_cpus); ray: most tasks in flight (default: no limit)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="ray: the cluster to join, e.g. auto or ray://head:10001 (default: start a local instance); the grid "
        "folder must be on a file system every node sees",
    )
    parser.add_argument(
        "--max-retries", type=_non_negative, default=None, help="retries of a crashed task (default: the grid's, 1)"
    )
    parser.add_argument("--dry-run", action="store_true", help="list the tasks and the estimated time, run nothing")


def build_parser() -> argparse.ArgumentParser:
    """:return: the command-line parser"""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_bcq.experiments",
        description="The BCQ paper's experiments: Appendix C's protocol, resumable grids of runs (local or Ray), "
        "and Figures 2-5 with a summary table. Results live in one folder per scale; figures share its finished "
        "runs.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for figure, text in FIGURE_HELP.items():
        sub = commands.add_parser(figure, help=text, description=f"Run (or continue) and plot {figure}: {text}.")
        sub.add_argument(
            "--env",
            action="append",
            default=None,
            help=f"env id, repeatable (default: {', '.join(DEFAULT_ENVS.get(figure, ['Pendulum-v1', 'Reacher-v5']))})",
        )
        sub.add_argument(
            "--scale",
            choices=sorted(SCALES),
            default="small",
            help="paper: Appendix C's sizes; small: the stated reduction (see sb3_bcq.experiments.scales); medium: "
            "small's data with 45k iterations, sized for one Hopper-v5 setting in 3 h on 2 cores; tiny: seconds "
            "(default: small)",
        )
        sub.add_argument("--seeds", type=_positive, default=None, help="number of seeds (default: the scale's)")
        sub.add_argument(
            "--out", default=None, help="the results folder (default: runs/experiments/<scale>, shared by all figures)"
        )
        sub.add_argument("--plot-only", action="store_true", help="plot the finished runs, run nothing")
        sub.add_argument(
            "--author-code",
            default=os.environ.get(AUTHOR_CODE_VARIABLE) or None,
            help="a folder with the author's BCQ.py and utils.py (a copy of github.com/sfujim/BCQ at 115f77d): also "
            f"run it, as {AUTHOR_ALGO!r}, beside BCQ on the same fixed batches (default: ${AUTHOR_CODE_VARIABLE} "
            "when set)",
        )
        _add_runner(sub)

    grid = commands.add_parser(
        "grid", help="run a grid file", description="Run (or continue) the tasks of a grid file."
    )
    grid.add_argument("spec", help="the grid file (YAML), e.g. sb3_bcq/experiments/grids/hopper_small.yml")
    grid.add_argument("--out", required=True, help="the results folder")
    grid.add_argument(
        "--author-code",
        default=None,
        help=f"the folder of the author's code for the grid's {AUTHOR_ALGO!r} (a copy of github.com/sfujim/BCQ at "
        f"115f77d, outside this repository), in place of the file's author_code (the shipped grids read "
        f"${AUTHOR_CODE_VARIABLE})",
    )
    _add_runner(grid)

    for name, text in (("plot", "draw a figure"), ("table", "write a figure's summary table (markdown)")):
        sub = commands.add_parser(name, help=text, description=f"{text.capitalize()} from a results folder.")
        sub.add_argument("root", help="the results folder")
        sub.add_argument("--figure", choices=sorted(FIGURE_HELP), default="figure3", help="which (default: figure3)")
        sub.add_argument("--env", action="append", default=None, help="env id, repeatable (default: the grid's)")
        sub.add_argument("--output", default=None, help="output folder (plot) or file (table)")
        sub.add_argument("--settings", nargs="+", default=None, help="show these settings instead of the figure's")
        sub.add_argument(
            "--algorithms", nargs="+", default=None, help="show these algorithms instead of the figure's (variants too)"
        )

    status = commands.add_parser("status", help="what is finished, running and left", description="Grid status.")
    status.add_argument("root", help="the results folder")
    status.add_argument("--verbose", "-v", action="store_true", help="list every task")

    task = commands.add_parser("task", help="(internal) run one task folder", description="Run one planned task.")
    task.add_argument("folder", help="a task folder holding task.json")
    return parser


def _print_plan(report_tasks: list, root: str, workers: int | None = None) -> None:
    left = [task for task in report_tasks if not is_done(pathlib.Path(root), task.path)]
    kinds: dict[str, int] = {}
    for task in left:
        kinds[task.kind] = kinds.get(task.kind, 0) + 1
    print(
        f"{len(left)} of {len(report_tasks)} tasks to run: " + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items()))
    )
    print(f"estimated: {sum(task.estimate_s for task in left) / 3600:.1f} CPU-hours (single-core sum)")
    if left:
        wall = "" if workers is None else f"{estimate_wall_seconds(left, workers) / 3600:.1f} h on {workers} workers; "
        print(
            f"estimated wall clock: {wall}longest chain of dependent tasks {critical_path_seconds(left) / 3600:.1f} h"
        )
    for task in left:
        print(f"  {task.path}  (~{task.estimate_s / 60:.0f} min)")


def _dry_run_workers(spec: GridSpec, args: argparse.Namespace) -> int | None:
    """The parallel tasks the run would have: --workers, else the local backend's default (None: Ray, no limit)."""
    if args.workers is not None:
        return args.workers
    if args.backend == "ray":
        return None
    return max(1, int((os.cpu_count() or 1) // max(spec.num_cpus, 1.0)))


def _run(spec: GridSpec, root: str, args: argparse.Namespace) -> bool:
    if args.dry_run:
        _print_plan(plan(spec), root, _dry_run_workers(spec, args))
        return True
    report = run_grid(spec, root, args.backend, args.workers, args.address, args.max_retries)
    print(report.summary())
    return report.ok


def main(argv: Sequence[str] | None = None) -> int:
    """
    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "task":
        run_task(args.folder)
        return 0

    try:
        if args.command in FIGURE_HELP:
            figure = FIGURES[args.command]
            envs = args.env or DEFAULT_ENVS.get(args.command) or figure["envs"]
            root = args.out or f"runs/experiments/{args.scale}"
            ok = True
            if not args.plot_only:
                data = {
                    "name": f"{args.command}-{args.scale}",
                    "scale": args.scale,
                    "envs": envs,
                    "settings": figure["settings"],
                    "algorithms": [
                        algo for algo in figure["algorithms"] if algo != AUTHOR_ALGO or args.author_code is not None
                    ],
                    **({"author_code": args.author_code} if args.author_code else {}),
                }
                if args.seeds is not None:
                    data["seeds"] = args.seeds
                ok = _run(GridSpec.from_dict(data, where=args.command), root, args)
                if args.dry_run:
                    return 0
            for path in plot_figure(root, args.command, envs):
                print(f"wrote {path}")
            path, text = write_table(root, args.command, envs)
            print(f"wrote {path}\n\n{text}")
            return 0 if ok else 1
        if args.command == "grid":
            return 0 if _run(GridSpec.from_yaml(args.spec, author_code=args.author_code), args.out, args) else 1
        if args.command == "plot":
            for path in plot_figure(
                args.root, args.figure, args.env, args.output, settings=args.settings, algorithms=args.algorithms
            ):
                print(f"wrote {path}")
            return 0
        if args.command == "table":
            path, text = write_table(args.root, args.figure, args.env, args.output, args.settings, args.algorithms)
            print(f"wrote {path}\n\n{text}")
            return 0
        if args.command == "status":
            print(format_status(grid_status(args.root), args.verbose))
            return 0
    except GridError as error:
        parser.exit(2, f"{parser.prog} {args.command}: error: {error}\n")
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to continue where it stopped", file=sys.stderr)
        return 130
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
