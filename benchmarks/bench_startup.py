"""Benchmark: start-up time of the ``covariant`` command (issue 15).

Wall time of ``python -m covariant.cli --help`` and ``--version`` (a fresh interpreter each time, output
discarded) for two source trees side by side, alternating, repeated: this tree and a reference commit exported with
``git archive`` into a temporary folder (default 388a24d, main before the lazy imports). Also the cumulative import
time of ``covariant.cli`` from ``python -X importtime`` and the heavy modules it loads (numpy, scipy, numba,
matplotlib, gymnasium, rich).

Usage:

    python benchmarks/bench_startup.py [--reference 388a24d] [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

from _common import machine_meta, write_results

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("numpy", "scipy", "numba", "matplotlib", "gymnasium", "rich", "torch", "ray")


def export(commit: str, into: Path) -> Path:
    """The ``src`` folder of ``commit``, extracted under ``into``."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "src"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def wall(src: Path, argv: list[str]) -> float:
    env = {**os.environ, "PYTHONPATH": str(src)}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "covariant.cli", *argv], env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def importtime(src: Path) -> tuple[float, list[str]]:
    """Cumulative import time of covariant.cli in seconds, and the heavy top-level modules it imported."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    err = subprocess.run([sys.executable, "-X", "importtime", "-c", "import covariant.cli"], env=env, check=True,
                         capture_output=True, text=True).stderr
    total, heavy = 0.0, set()
    for line in err.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cumulative, name = (part.strip() for part in line.split("|"))
        if cumulative.isdigit() and name == "covariant.cli":
            total = int(cumulative) / 1e6
        if name in HEAVY:
            heavy.add(name)
    return total, sorted(heavy)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", default="388a24d", help="commit to compare against")
    parser.add_argument("--repeats", type=int, default=10, help="runs per tree and command, alternating")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "startup.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"reference": export(args.reference, Path(tmp)), "this tree": ROOT / "src"}
        for src in trees.values():  # warm the byte-code caches and the file system
            wall(src, ["--version"])
        times: dict[tuple[str, str], list[float]] = {(t, c): [] for t in trees for c in ("--help", "--version")}
        for _ in range(args.repeats):
            for command in ("--help", "--version"):
                for name, src in trees.items():
                    times[name, command].append(wall(src, [command]))
        imports = {name: importtime(src) for name, src in trees.items()}
    rows = []
    for command in ("--help", "--version"):
        ref, new = times["reference", command], times["this tree", command]
        ratios = [r / n for r, n in zip(ref, new)]
        for name in trees:
            t = times[name, command]
            rows.append({"tree": name, "command": command, "median_s": statistics.median(t), "min_s": min(t),
                         "max_s": max(t), "import_covariant_cli_s": imports[name][0], "heavy_modules": imports[name][1]})
        print(f"covariant {command}: reference median {statistics.median(ref):.3f} s (range {min(ref):.3f}–"
              f"{max(ref):.3f}), this tree {statistics.median(new):.3f} s ({min(new):.3f}–{max(new):.3f}); "
              f"ratio {min(ratios):.1f}–{max(ratios):.1f}×")
    for name in trees:
        print(f"{name}: import covariant.cli {imports[name][0]:.3f} s, heavy modules: "
              f"{', '.join(imports[name][1]) or 'none'}")
    write_results(args.out, machine_meta(benchmark="startup", reference=args.reference, repeats=args.repeats), rows)


if __name__ == "__main__":
    main()
