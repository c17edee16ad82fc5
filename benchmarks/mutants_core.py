"""Hand-made mutants of the one training loop, the dataset path and the thread choice (issue 29, item 7).

mutmut reaches these functions too, but each of their mutants runs most of the suite (every test trains), so a
complete run does not fit in a session on 2 cores; here each mutant runs only the tests that pin its code. Each
mutant replaces one exact piece of source text (which must occur once) in a copy of the tree, runs its tests there,
and is killed when they fail. The copy is the working tree's tracked files, so uncommitted changes are included.

    python benchmarks/mutants_core.py [--only NAME ...] [--output docs/testing.md]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OFFLINE = "sb3_bcq/common/offline.py"
THREADS = "sb3_bcq/common/threads.py"
BUFFERS = "sb3_bcq/common/buffers.py"
GUARDED = "sb3_bcq/common/guarded_updates.py"
FQE = "sb3_bcq/evaluation/fqe.py"
GRID = "sb3_bcq/experiments/grid.py"
REMADE = "tests/test_experiments.py::test_a_dataset_remade_with_other_contents_is_not_mixed_with_the_runs_on_the_first"
ARGUMENTS = "sb3_bcq/common/offline_arguments.py"
EQUIVALENCE = "tests/test_equivalence.py"
USER = "tests/test_user_data.py"

# (name, file, the source text, its mutant, the tests that should kill it)
MUTANTS: list[tuple[str, str, str, str, list[str]]] = [
    ("loop: _n_updates not counted", OFFLINE, "            self._n_updates += 1\n", "", [EQUIVALENCE]),
    (
        "loop: no learning-rate schedule",
        OFFLINE,
        "        self._update_learning_rate(self._optimizers)\n",
        "",
        ["tests/test_fqe_cache.py"],
    ),
    (
        "loop: networks left in eval mode",
        OFFLINE,
        "        self.policy.set_training_mode(True)\n        self._update_learning_rate",
        "        self.policy.set_training_mode(False)\n        self._update_learning_rate",
        [EQUIVALENCE, "tests/test_new_algorithm.py", "tests/test_bcq.py"],
    ),
    (
        "loop: losses logged under each other's names",
        OFFLINE,
        "        self._loss_names = list(losses)\n",
        "        self._loss_names = list(losses)[::-1]\n",
        [EQUIVALENCE],
    ),
    (
        "dataset: recorded env not compared",
        OFFLINE,
        "if dataset.env_id is not None and env_id is not None and dataset.env_id != env_id:",
        "if False:",
        [USER],
    ),
    (
        "dataset: action bounds not checked",
        OFFLINE,
        "        check_action_bounds(dataset.buffer, self.action_space)\n",
        "",
        [USER],
    ),
    (
        "dataset: content not checked at attach",
        OFFLINE,
        "        if dataset.buffer.full or dataset.buffer.pos > 0:\n            self._check_data()\n",
        "",
        ["tests/test_buffers.py", "tests/test_baselines.py"],
    ),
    (
        "dataset: a grown buffer not checked again at learn()",
        OFFLINE,
        "        if version == self._checked_version:",
        "        if self._checked_version is not None:",
        [USER, "tests/test_buffers.py", "tests/test_baselines.py"],
    ),
    (
        "dataset: the env never read",
        OFFLINE,
        '        spec = env.get_attr("spec", [0])[0]\n',
        "        spec = None\n",
        [USER],
    ),
    (
        "dataset: bounds compared on high only",
        BUFFERS,
        "    if np.allclose(ours.low, action_space.low) and np.allclose(ours.high, action_space.high):",
        "    if np.allclose(ours.high, action_space.high):",
        [USER, "tests/test_buffers.py"],
    ),
    (
        "learn: no last dump",
        OFFLINE,
        "            self._dump_last_logs(log_interval)\n",
        "",
        [USER, "tests/test_fqe.py"],
    ),
    (
        "learn: last dump after a whole interval too",
        OFFLINE,
        "if log_interval > 0 and self.num_timesteps % log_interval and self.num_timesteps",
        "if log_interval > 0 and self.num_timesteps",
        [USER],
    ),
    (
        "learn: SB3's progress bar (env steps)",
        OFFLINE,
        "            callback = CallbackList([callback, GradientStepProgressBar()])",
        "            callback = CallbackList([callback, GradientStepProgressBar.__bases__[0]()])",
        [USER],
    ),
    (
        "save: sampler state not saved",
        OFFLINE,
        "            self._sampler_state = self._dataset_generator.get_state()\n",
        "            pass\n",
        ["tests/test_fqe_cache.py"],
    ),
    (
        "construction: online arguments accepted",
        OFFLINE,
        "        reject_online_arguments(cls.__name__, kwargs)\n",
        "",
        ["tests/test_buffers.py", "tests/test_new_algorithm.py"],
    ),
    (
        "construction: the error names no reason",
        ARGUMENTS,
        '        reasons = "; ".join(f"{name}: {ONLINE_ONLY_ARGUMENTS[name]}" for name in given)\n',
        '        reasons = ""\n',
        [USER, "tests/test_buffers.py", "tests/test_new_algorithm.py"],
    ),
    (
        "load: the dataset given to load() dropped",
        OFFLINE,
        "        if dataset is not None:\n            model.set_dataset(dataset)\n",
        "",
        ["tests/test_new_algorithm.py", "tests/test_save_load.py"],
    ),
    (
        "threads: SB3_BCQ_THREADS ignored",
        THREADS,
        "        if variable:\n",
        "        if False:\n",
        ["tests/test_threads.py"],
    ),
    (
        "threads: more threads than cores",
        THREADS,
        "    return max(1, min(idle, available_cores()))",
        "    return max(1, idle)",
        ["tests/test_threads.py"],
    ),
    (
        "threads: zero idle cores gives zero threads",
        THREADS,
        "    return max(1, min(idle, available_cores()))",
        "    return min(idle, available_cores())",
        ["tests/test_threads.py"],
    ),
    (
        "threads: OMP_NUM_THREADS ignored",
        THREADS,
        " or _OPENMP_VARIABLE in os.environ:",
        ":",
        ["tests/test_threads.py"],
    ),
    (
        "threads: torch's count not restored",
        THREADS,
        "        _IN_TRAINING.reset(token)\n        th.set_num_threads(previous)\n",
        "        _IN_TRAINING.reset(token)\n",
        ["tests/test_threads.py"],
    ),
    (
        "threads: never re-chosen while training",
        OFFLINE,
        "                rebalance_threads()\n",
        "",
        ["tests/test_threads.py"],
    ),
    (
        "threads: re-chosen from the idle cores alone",
        THREADS,
        "    return max(1, min(cores, int(idle + own + 0.5)))",
        "    return max(1, min(cores, int(idle + 0.5)))",
        ["tests/test_threads.py"],
    ),
    (
        "threads: a chosen count re-chosen",
        THREADS,
        "    balance = _BALANCE.set(None if fixed else _Balance(threads))",
        "    balance = _BALANCE.set(_Balance(threads))",
        ["tests/test_threads.py"],
    ),
    (
        "threads: the behavioural DDPG never re-chooses",
        "sb3_bcq/datasets/behavioral_run.py",
        "callback=[_BehavioralCallback(self), RebalanceThreads(), *callbacks, *bar],",
        "callback=[_BehavioralCallback(self), *callbacks, *bar],",
        ["tests/test_threads.py"],
    ),
    (
        "threads: the behavioural DQN never re-chooses",
        "sb3_bcq/datasets/discrete.py",
        "callback=[RebalanceThreads(), *([ProgressBar()] if progress_bar else [])]",
        "callback=[*([ProgressBar()] if progress_bar else [])]",
        ["tests/test_threads.py"],
    ),
    (
        "threads: a compiled step re-chosen",
        THREADS,
        "    fixed = not rebalance or chosen_threads(requested) is not None\n",
        "    fixed = chosen_threads(requested) is not None\n",
        ["tests/test_threads.py"],
    ),
    (
        "threads: the flush restored on the current pool only",
        "sb3_bcq/common/utils.py",
        "    _LARGEST_TEAM = max(_LARGEST_TEAM, th.get_num_threads())",
        "    _LARGEST_TEAM = th.get_num_threads()",
        ["tests/test_threads.py"],
    ),
    (
        "updates: mean of a call's losses logged as its last",
        GUARDED,
        'self.logger.record_mean(f"train/{name}", float(row_values.mean()))',
        'self.logger.record_mean(f"train/{name}", float(row_values[-1]))',
        [EQUIVALENCE, "tests/test_bcq.py", "tests/test_stacked.py"],
    ),
    (
        "updates: the step before a non-finite loss not applied",
        GUARDED,
        "                    self._optimize_jointly(updates[:i])",
        "                    pass",
        ["tests/test_bcq.py"],
    ),
    (
        "updates: soft target update rate 1 - tau",
        GUARDED,
        "                th._foreach_lerp_(targets, params, tau)",
        "                th._foreach_lerp_(targets, params, 1 - tau)",
        [EQUIVALENCE],
    ),
    (
        "FQE: pi read at s instead of s'",
        FQE,
        "        return data, self.next_actions(dataset, index, data.next_observations)",
        "        return data, self.next_actions(dataset, index, data.observations)",
        [EQUIVALENCE, "tests/test_fqe.py"],
    ),
    (
        "FQE: the cache ignores the dataset's version",
        FQE,
        "        key = (dataset, dataset.version)",
        "        key = (dataset, None)",
        ["tests/test_fqe_cache.py"],
    ),
    (
        "grid: a remade dataset that differs is used",
        GRID,
        'remade = outcome["ok"] and task.path in remake',
        "remade = False",
        [REMADE],
    ),
    (
        "grid: finished runs' inputs never checked",
        GRID,
        "        check_inputs(root, tasks, finished_before)\n",
        "",
        [REMADE],
    ),
    (
        "grid: an old record's inputs not filled before a remake",
        GRID,
        "            record_inputs(root, [task for task in tasks if path in task.deps",
        "            (root, [task for task in tasks if path in task.deps",
        [REMADE],
    ),
    (
        "grid: done.json without its inputs",
        GRID,
        '            record["inputs"] = inputs',
        "            pass",
        ["tests/test_experiments.py::test_two_run_grid_on_the_local_backend"],
    ),
    (
        "datasets: the expert acts in float32",
        "sb3_bcq/datasets/collected.py",
        "        self._mu = copy.deepcopy(actor.mu).double().eval() if isinstance(actor, TD3Actor) and flat else None",
        "        self._mu = None",
        ["tests/test_datasets.py::test_expert_actions_are_computed_in_float64_and_rounded_once"],
    ),
]


def tracked_copy(destination: Path) -> None:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        if (ROOT / name).is_file():
            (destination / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, destination / name)


def run_mutant(copy: Path, name: str, file: str, old: str, new: str, tests: list[str]) -> tuple[str, float]:
    path = copy / file
    original = path.read_text()
    if original.count(old) != 1:
        raise SystemExit(f"{name}: the source text occurs {original.count(old)} times in {file}, not once")
    path.write_text(original.replace(old, new))
    start = time.perf_counter()
    try:
        command = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
        env = {**os.environ, "PYTHONPATH": str(copy)}
        result = subprocess.run(command, cwd=copy, env=env, capture_output=True, text=True)
    finally:
        path.write_text(original)
    return ("killed" if result.returncode != 0 else "survived"), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="*", help="names of mutants to run (substrings)")
    parser.add_argument("--output", default=None, help="append the table to this markdown file")
    args = parser.parse_args()
    chosen = [m for m in MUTANTS if not args.only or any(part in m[0] for part in args.only)]
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder)
        tracked_copy(copy)
        rows = []
        for name, file, old, new, tests in chosen:
            outcome, seconds = run_mutant(copy, name, file, old, new, tests)
            rows.append((name, file, outcome, seconds, tests))
            print(f"{outcome:8s} {seconds:6.1f} s  {name}", flush=True)
    killed = sum(outcome == "killed" for _, _, outcome, _, _ in rows)
    lines = [
        "| mutant | file | outcome | tests run |",
        "|---|---|---|---|",
        *(f"| {n} | `{f}` | {o} | {', '.join(f'`{Path(t).name}`' for t in ts)} |" for n, f, o, _, ts in rows),
        "",
        f"{killed} of {len(rows)} killed.",
    ]
    print("\n".join(lines))
    if args.output:
        with open(args.output, "a") as handle:
            handle.write("\n" + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
