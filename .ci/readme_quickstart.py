#!/usr/bin/env python3
"""Run the README's "Quick start" as a newcomer would: its fenced code blocks, in order, as written.

The blocks are read from README.md itself (never copied), so the README cannot drift from the code: a ``bash``
block runs in bash (``set -euo pipefail``), a ``python`` block in the chosen interpreter, each in the same folder,
which starts empty. The interpreter's folder comes first on PATH, so that ``python`` in a bash block is the same
environment. Any block that fails fails the run; a section without blocks, or with a block in another language, too.

    python3 .ci/readme_quickstart.py [--python PYTHON] [--readme README.md] [--workdir DIR]

``--workdir`` keeps the folder (it must not exist, or be empty) for later checks; otherwise a temporary one is
removed at the end. Standard library only: it runs with any Python 3.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time

SECTION = "Quick start"
RUNNERS = {"bash": "bash", "sh": "bash", "python": "python", "py": "python"}
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*$")
_FENCE = re.compile(r"^(```+|~~~+)\s*([\w+-]*)")


def quickstart_blocks(markdown: str, section: str = SECTION) -> list[tuple[str, str]]:
    """The (language, code) of each fenced block under the heading ``section``, up to the next heading of its level."""
    blocks: list[tuple[str, str]] = []
    level = None
    fence = language = None
    code: list[str] = []
    for line in markdown.splitlines():
        if fence is not None:  # inside a block: only its closing fence ends it
            if line.strip() == fence:
                if level is not None:
                    blocks.append((language or "", "\n".join(code) + "\n"))
                fence, code = None, []
            else:
                code.append(line)
            continue
        opening = _FENCE.match(line)
        if opening:
            fence, language = opening.group(1), opening.group(2).lower()
            continue
        heading = _HEADING.match(line)
        if heading:
            depth = len(heading.group(1))
            if level is not None and depth <= level:
                break
            if heading.group(2) == section:
                level = depth
    if level is None:
        raise SystemExit(f"README has no section titled {section!r}")
    return blocks


def run_blocks(blocks: list[tuple[str, str]], python: str, workdir: pathlib.Path) -> float:
    """Run the blocks in ``workdir``; return the total wall time in seconds."""
    python = os.path.abspath(python)  # absolute, not resolved: a venv's python is a link that must stay one
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(pathlib.Path(python).parent), env.get("PATH", "")])
    env.setdefault("MPLBACKEND", "Agg")
    total = 0.0
    for number, (language, code) in enumerate(blocks, start=1):
        runner = RUNNERS.get(language)
        if runner is None:
            raise SystemExit(f"Quick start block {number} is {language or 'unlabelled'!r}: label it bash or python")
        print(f"--- Quick start block {number} ({language}):\n{code}", flush=True)
        with tempfile.TemporaryDirectory(prefix="sb3_bcq-quickstart-block.") as scripts:
            script = pathlib.Path(scripts) / f"block{number}.{'sh' if runner == 'bash' else 'py'}"
            script.write_text(code)
            command = ["bash", "-euo", "pipefail", str(script)] if runner == "bash" else [python, str(script)]
            start = time.perf_counter()
            result = subprocess.run(command, cwd=workdir, env=env, check=False)
            elapsed = time.perf_counter() - start
        total += elapsed
        print(f"--- block {number}: exit {result.returncode}, {elapsed:.1f} s", flush=True)
        if result.returncode != 0:
            raise SystemExit(f"Quick start block {number} failed (exit {result.returncode})")
    return total


def main(argv: list[str] | None = None) -> int:
    root = pathlib.Path(__file__).resolve().parent.parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--python", default=sys.executable, help="interpreter of the installed package")
    parser.add_argument("--readme", type=pathlib.Path, default=root / "README.md")
    parser.add_argument("--workdir", type=pathlib.Path, help="the folder to run in (kept; must be new or empty)")
    args = parser.parse_args(argv)
    blocks = quickstart_blocks(args.readme.read_text())
    if not blocks:
        raise SystemExit(f"the README's {SECTION!r} section has no code block")
    if args.workdir is None:
        with tempfile.TemporaryDirectory(prefix="sb3_bcq-quickstart.") as folder:
            total = run_blocks(blocks, args.python, pathlib.Path(folder))
    else:
        args.workdir.mkdir(parents=True, exist_ok=True)
        if any(args.workdir.iterdir()):
            raise SystemExit(f"{args.workdir} is not empty: the Quick start runs from an empty folder")
        total = run_blocks(blocks, args.python, args.workdir.resolve())
    print(f"the README's Quick start ran: {len(blocks)} blocks in {total:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
