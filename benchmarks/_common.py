"""Shared bits of the benchmark scripts: what machine and commit a result came from, and writing the JSON record.

A record written under ``benchmarks/results/`` is committed: the tables of RESULTS.md between
``<!-- table: NAME -->`` markers are generated from it (``python benchmarks/results_tables.py``), and a test fails
when a table no longer matches its record, so a figure always carries the command, date, machine and commit it came
from."""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS_DIR = ROOT / "benchmarks" / "results"


def provenance() -> dict[str, Any]:
    """The command line (relative to the repository), the commit checked out and whether the sources differ from it
    (the code and the scripts: records, the markdown they feed and the Tetris weights that
    ``bench_tetris_learning.py`` rewrites are outputs, not sources)."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""
    script = Path(sys.argv[0]).resolve()
    try:
        script_text = str(script.relative_to(ROOT))
    except ValueError:
        script_text = str(script)
    return {"command": "python " + shlex.join([script_text, *sys.argv[1:]]), "commit": git("rev-parse", "HEAD"),
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--", "src", "benchmarks",
                              ":!benchmarks/results", ":!benchmarks/*.md", ":!src/covariant/tetris/weights"))}


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_meta(**extra: Any) -> dict[str, Any]:
    """Date (UTC), CPU model, visible CPUs and library versions (scipy's None where it is not installed, as in the
    peers' venvs), plus ``extra``."""
    import numpy as np
    try:
        import scipy
        scipy_version: str | None = scipy.__version__
    except ImportError:
        scipy_version = None

    return {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "cpu": cpu_model(), "cpus_visible": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy_version,
            **provenance(), **extra}


def write_results(path: str | Path, meta: dict[str, Any], rows: list[dict[str, Any]], quiet: bool = False) -> None:
    """Write ``{"meta": …, "rows": …}`` to ``path`` (creating its folder; whole or not at all: a temporary file
    beside it, then renamed) and print the meta line (not when ``quiet``)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    partial.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    os.replace(partial, out)
    if not quiet:
        print(json.dumps(meta))
