"""The `covariant reproduce` experiments as benchmark records: their summary rows and their wall time.

Runs ``covariant reproduce NAME --out TMP`` (a fresh interpreter each time, BLAS pinned to one thread, as the
README's commands) ``--repeats`` times, keeps the first run's ``summary.json`` (the experiments are deterministic:
the script checks that every repeat gives the same summary) and the wall time of every run, and writes the record
``benchmarks/results/reproduce_NAME.json`` from which RESULTS.md's tables are generated:

* ``two-state`` (what ``make run`` runs): one row per run of the paper's demonstration;
* ``lqr``: one row per run of Kakade's LQR comparison;
* ``memory``: one row per (benchmark, policy, mode): starts that reached 95 % of J_mem per method, and the
  vanilla/natural ratios of iterations where both did.

    python benchmarks/bench_reproduce.py two-state|lqr|memory [--repeats 1] [--out FILE] [-- EXTRA ARGS]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, machine_meta, write_results

EXPERIMENTS = ("two-state", "lqr", "memory")


def run_once(name: str, extra: list[str], folder: Path) -> tuple[float, dict]:
    """One ``covariant reproduce`` in a fresh interpreter: its wall time and its summary."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "src")}
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "covariant.cli", "reproduce", name, "--out", str(folder), "--overwrite",
                    "-q", *extra], check=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - started
    return wall, json.loads((folder / "summary.json").read_text(encoding="utf-8"))


def rows_of(name: str, summary: dict) -> list[dict]:
    if name == "memory":
        return [{**r, "reached_vanilla": r["reached"].get("vanilla"), "reached_natural": r["reached"].get("natural"),
                 "starts": summary["config"]["starts"]} for r in summary["ratios"]]
    return list(summary["runs"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("name", choices=EXPERIMENTS)
    parser.add_argument("--repeats", type=int, default=1, help="runs (the wall time of each is recorded)")
    parser.add_argument("--out", default=None, help="default benchmarks/results/reproduce_NAME.json")
    parser.add_argument("extra", nargs="*", help="further arguments of covariant reproduce NAME (after --)")
    args = parser.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats: must be >= 1")
    walls, first = [], None
    tmp = Path(tempfile.mkdtemp(prefix="covariant-reproduce-"))
    try:
        for k in range(args.repeats):
            wall, summary = run_once(args.name, args.extra, tmp / f"run{k}")
            walls.append(wall)
            if first is None:
                first = summary
            elif summary != first:
                raise SystemExit(f"repeat {k}: summary.json differs from the first run's")
            print(f"{args.name}: run {k + 1} took {wall:.1f} s", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    assert first is not None
    out = args.out or str(ROOT / "benchmarks" / "results" / f"reproduce_{args.name.replace('-', '_')}.json")
    meta = machine_meta(benchmark=f"reproduce {args.name}", wall_s=walls, config=first.get("config"),
                        load_average_1_5_15=os.getloadavg())
    write_results(out, meta, rows_of(args.name, first))


if __name__ == "__main__":
    main()
