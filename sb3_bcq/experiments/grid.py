"""Running a grid: each planned task in its own subprocess and folder, resumably, on local workers or on Ray.

**Resuming.** A task is finished only when its folder holds ``done.json``, written atomically last (command, wall
time, commit, attempt, config hash) after the task's process exited 0 and its outputs were found
(:mod:`sb3_bcq.experiments.folders`). Anything else is incomplete: it is cleared and run again, keeping only the
datasets module's ``*.partial`` checkpoints and the protocol logs they resume with (a behavioural DDPG continues
from its last checkpoint; an offline run restarts). Every task is its own subprocess (``python -m
sb3_bcq.experiments task FOLDER``, :mod:`sb3_bcq.experiments.task`) that dies with its parent, holds the folder's
lock while it runs, and writes only in its folder, so a crash affects that folder alone; attempts are counted in
``attempts.json``. A finished task whose outputs are gone while an unfinished task needs them (a copy of the grid
that keeps only the small files of finished runs, as a git repository does: ``results/.gitignore``) is run again
first (:func:`outputs_to_remake`). A finished task whose settings differ from the grid's (another scale, edited zoo
configs) is an error, never silently mixed in; so is one whose datasets were remade with other contents (``done.json``
records the digests of the datasets a task ran on: :func:`check_inputs`, :func:`remade_differently`).

**Backends.** ``local``: N worker threads, each running one task subprocess at a time (N = CPUs / num_cpus).
``ray``: each task a Ray task with its ``num_cpus``/``num_gpus``; ``--address`` joins a cluster (the grid folder
must then be on a file system every node sees, and ``sb3_bcq`` installed on each). Ray is imported only then.

**Status.** :func:`grid_status` reads every planned task's folder: done, running, incomplete, pending or stale (other
settings, or a dataset since remade with other contents).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import os
import pathlib
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sb3_bcq.common.files import exclusive_lock, write_json
from sb3_bcq.datasets.io import utc_now
from sb3_bcq.experiments.folders import (
    DONE_NAME,
    GRID_LOCK_NAME,
    LOCK_NAME,
    LOG_NAME,
    TASK_NAME,
    changed_inputs,
    clear_folder,
    done_record,
    input_digests,
    is_running,
    missing_outputs,
    read_attempts,
    record_attempt,
)
from sb3_bcq.experiments.lifetime import PARENT_PID_VARIABLE
from sb3_bcq.experiments.planning import GridError, GridSpec, Task, plan, planned_tasks, record_plan
from sb3_bcq.experiments.task import zoo_argv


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


def task_command(folder: pathlib.Path) -> list[str]:
    """The subprocess that runs a task."""
    return [sys.executable, "-m", "sb3_bcq.experiments", "task", str(folder)]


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
    with exclusive_lock(folder / LOCK_NAME) as fd:
        if fd is None:
            return {**result, "reason": "busy: another process runs this task"}
        clear_folder(task, folder)
        write_json(folder / TASK_NAME, task.to_json())
        command = task_command(folder)
        attempt = record_attempt(folder, {"started": utc_now(), "host": socket.gethostname(), "pid": os.getpid()})
        result["attempt"] = attempt
        threads = str(max(1, int(task.num_cpus)))
        env = {
            **os.environ,
            "OMP_NUM_THREADS": threads,
            "MKL_NUM_THREADS": threads,
            "PYTHONUNBUFFERED": "1",
            PARENT_PID_VARIABLE: str(os.getpid()),
        }
        start = time.perf_counter()
        with open(folder / LOG_NAME, "a") as log:
            log.write(f"\n===== attempt {attempt}, {utc_now()}, {socket.gethostname()}: {' '.join(command)}\n")
            log.flush()
            # The lock's descriptor goes to the child: the folder stays locked while it lives, even if we die.
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, pass_fds=(fd,))
            record_attempt(folder, {"task_pid": process.pid}, update=True)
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
        record_attempt(folder, {"finished": utc_now(), "rc": rc, "wall_s": round(wall, 1), "reason": reason}, True)
        result.update(rc=rc, wall_s=wall, reason=reason)
        if not ok:
            return result
        record = {
            "path": task.path,
            "kind": task.kind,
            "command": command,
            "wall_time_s": round(wall, 2),
            "finished": utc_now(),
            "attempt": attempt,
            "host": socket.gethostname(),
            "config_hash": task.config_hash,
            **source_commit(),
        }
        inputs = input_digests(root_path, task)
        if inputs:
            record["inputs"] = inputs
        if task.kind == "train":
            record["zoo_command"] = [sys.executable, "-m", "sb3_bcq.train", *zoo_argv(task, folder, root_path)]
        write_json(folder / DONE_NAME, record)
        result["ok"] = True
        return result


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
            # The ray extra, imported only for this backend: the local one and every other command run without it.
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


def changed_runs(root: pathlib.Path, tasks: list[Task], finished: list[str], dep: str | None = None) -> dict[str, str]:
    """
    :param dep: only the tasks that depend on this one (None: every finished task)
    :return: for each finished task (of ``tasks``) whose datasets have since been replaced by others, the first of
        its changed files, named with both digests (:func:`~sb3_bcq.experiments.folders.changed_inputs`)
    """
    changed = {}
    for task in tasks:
        record = done_record(root, task) if task.path in finished and dep in (None, *task.deps) else None
        if record is not None and (found := changed_inputs(root, task, record)):
            changed[task.path] = found[0]
    return changed


def check_inputs(root: pathlib.Path, tasks: list[Task], finished: list[str]) -> None:
    """
    :raises GridError: for a finished task whose datasets were since replaced by others (a dataset remade on
        another machine: :func:`remade_differently`)
    """
    changed = changed_runs(root, tasks, finished)
    if changed:
        path, found = next(iter(changed.items()))
        raise GridError(
            f"{len(changed)} finished task(s) in {root} ran on datasets that have since been replaced by others, e.g. "
            f"{path}: {found}. Runs on the new data would sit beside them as if on the same data: remove those "
            "task folders to rerun them on it, or put the datasets they ran on back"
        )


def record_inputs(root: pathlib.Path, finished: list[Task]) -> None:
    """Write into finished tasks' ``done.json`` the datasets they ran on, where a record made before ``inputs``
    were recorded lacks them: what their dependencies' provenance says now, before a remake replaces it."""
    for task in finished:
        record = done_record(root, task)
        if record is not None and "inputs" not in record and (inputs := input_digests(root, task)):
            write_json(root / task.path / DONE_NAME, {**record, "inputs": inputs})


def remade_differently(root: pathlib.Path, tasks: list[Task], path: str, finished: list[str]) -> str:
    """
    :return: why the remake of ``path`` cannot stand beside the finished tasks that ran on its first outputs (its
        datasets' digests differ from theirs: float rounding on another CPU, another library version), or ``""``
    """
    changed = changed_runs(root, tasks, finished, dep=path)
    if not changed:
        return ""
    first, found = next(iter(changed.items()))
    return (
        f"the remade dataset differs from the one {len(changed)} finished task(s) ran on ({first} ran on "
        f"{found}); its unfinished dependents are not run: remove the finished ones to rerun them on the new data"
    )


def outputs_to_remake(root: pathlib.Path, tasks: list[Task], finished: list[str]) -> dict[str, list[str]]:
    """
    The finished tasks to run again because an unfinished task needs outputs they no longer hold: a copy of a grid
    that keeps only the small files of its finished runs (a git repository: see ``results/.gitignore``) has their
    records, not their datasets; the dataset of a finished run that nothing unfinished needs is not remade.

    :param root: the grid folder
    :param tasks: the planned tasks
    :param finished: the paths of the finished ones (:func:`check_finished`)
    :return: for each task to remake, the outputs it lacks
    """
    by_path = {task.path: task for task in tasks}
    done = set(finished)
    remake: dict[str, list[str]] = {}
    wanted = [task for task in tasks if task.path not in done]
    while wanted:
        for dep in wanted.pop().deps:
            if dep in done and dep not in remake and dep in by_path:
                missing = missing_outputs(by_path[dep], root / dep)
                if missing:
                    remake[dep] = missing
                    wanted.append(by_path[dep])
    return remake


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
    with exclusive_lock(root / GRID_LOCK_NAME) as grid_fd:
        if grid_fd is None:
            raise GridError(f"another grid process is running in {root}; wait for it or stop it first")
        finished_before = check_finished(root, tasks)
        check_inputs(root, tasks, finished_before)
        remake = outputs_to_remake(root, tasks, finished_before)
        for path, missing in sorted(remake.items()):
            log(f"  remake  {path}: an unfinished task needs its {', '.join(missing)}, absent from this copy")
            record_inputs(root, [task for task in tasks if path in task.deps and task.path in finished_before])
            (root / path / DONE_NAME).unlink()
        report = GridReport(root, tasks, skipped=[path for path in finished_before if path not in remake])
        record_plan(root, tasks, spec)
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
                    remade = outcome["ok"] and task.path in remake
                    changed = remade_differently(root, tasks, task.path, finished_before) if remade else ""
                    if changed:
                        # Its dependents would train on other data than the finished runs beside them did.
                        report.failed[task.path] = changed
                        log(f"  DIFFERS {task.path}: {changed}")
                    elif outcome["ok"]:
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
        started) or ``stale`` (finished with other settings than the latest plan's, or on a dataset its dependency
        has since remade with other contents)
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
        n_attempts = len(read_attempts(folder))
        record = done_record(root, task)
        if record is not None:
            same = record.get("config_hash") == task.config_hash and not changed_inputs(root, task, record)
            state = "done" if same else "stale"
        elif not folder.exists():
            state = "pending"
        elif is_running(folder):
            state = "running"
        else:
            state = "incomplete"
        statuses.append(TaskStatus(task, state, n_attempts, record))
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
    "GridReport",
    "LocalBackend",
    "RayBackend",
    "TaskStatus",
    "execute_task",
    "format_status",
    "grid_status",
    "make_backend",
    "outputs_to_remake",
    "run_grid",
    "run_tasks",
    "task_command",
]
