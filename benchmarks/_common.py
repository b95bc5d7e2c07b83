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


def cpu_signature() -> str:
    """The CPU's family and model numbers and its widest vector extension (``/proc/cpuinfo``), e.g. ``family 26
    model 2 avx512f``: two machines of one model name (``AMD EPYC``) can differ in the BLAS kernels they run, and
    so in a run's last bits; empty where the file is not there."""
    try:
        info = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
    except OSError:
        return ""
    fields = dict(line.split(":", 1) for line in info.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = fields.get("flags", "").split()
    widest = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")
    return " ".join(p for p in (f"family {fields['cpu family']}" if "cpu family" in fields else "",
                                f"model {fields['model']}" if "model" in fields else "", widest) if p)


def library_versions(names: tuple[str, ...] = ("torch", "gymnasium", "mujoco", "ray", "numba")) -> dict[str, str]:
    """The installed versions of the libraries a run's numbers can depend on (package metadata, nothing imported);
    those not installed are left out."""
    from importlib.metadata import PackageNotFoundError, version
    found = {}
    for name in names:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            pass
    return found


def machine_meta(**extra: Any) -> dict[str, Any]:
    """Date (UTC), CPU model and signature, visible CPUs and library versions (scipy's None where it is not
    installed, as in the peers' venvs; :func:`library_versions`), plus ``extra``."""
    import numpy as np
    try:
        import scipy
        scipy_version: str | None = scipy.__version__
    except ImportError:
        scipy_version = None

    return {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d"), "cpu": cpu_model(),
            "cpu_signature": cpu_signature(), "cpus_visible": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy_version, "libraries": library_versions(),
            **provenance(), **extra}


def _is_flat(value: Any) -> bool:
    """Whether ``value`` is a scalar, or a list of scalars: what :func:`record_json` writes on one line."""
    if isinstance(value, (list, tuple)):
        return all(not isinstance(v, (list, tuple, dict)) for v in value)
    return not isinstance(value, dict)


def record_json(value: Any, indent: int = 2, _level: int = 0) -> str:
    """``value`` as JSON, objects and lists of objects indented ``indent`` per level as ``json.dumps(indent=…)``
    writes them, but a list of scalars, or of lists of scalars (a curve's ``[steps, return, episodes]`` points),
    on one line: the same document as ``json.dumps`` (``json.loads`` reads back the same value) at a third of the
    size of an indented record whose curves take a line per number."""
    pad, inner = " " * (indent * _level), " " * (indent * (_level + 1))
    if isinstance(value, dict):
        if not value:
            return "{}"
        # keys as json.dumps writes them: strings as they are, numbers, booleans and None by their JSON text
        items = [f"{inner}{json.dumps(k if isinstance(k, str) else json.dumps(k))}: "
                 f"{record_json(v, indent, _level + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, (list, tuple)) and value and not all(_is_flat(v) for v in value):
        items = [inner + record_json(v, indent, _level + 1) for v in value]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(value, separators=(", ", ": "))


def write_record(path: str | Path, document: dict[str, Any]) -> None:
    """Write ``document`` to ``path`` in :func:`record_json`'s form, creating its folder; whole or not at all (a
    temporary file beside it, then renamed), so a reader never sees half a record."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")
    partial.write_text(record_json(document) + "\n")
    os.replace(partial, out)


def write_results(path: str | Path, meta: dict[str, Any], rows: list[dict[str, Any]], quiet: bool = False) -> None:
    """Write ``{"meta": …, "rows": …}`` to ``path`` (:func:`write_record`) and print the meta line (not when
    ``quiet``)."""
    write_record(path, {"meta": meta, "rows": rows})
    if not quiet:
        print(json.dumps(meta))
