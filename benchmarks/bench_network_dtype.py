"""Wall time of ours' 64-64 network learner in float64 against float32 (``--network-dtype``), the same task, seed and
budget, alternating.

Each repeat runs ``bench_deeprl.py``'s covariant-mlp learner (its MuJoCo recipe, or the task's classic-control
settings) once with ``network-dtype float64`` and once with ``float32``, each in its own process with torch and BLAS
pinned to ``--threads``, the order alternating between repeats (float64 first on even repeats) so that a drift of the
machine's load hits both alike. The policy network and V compute in the dtype; θ, CG and the records stay float64.
It records per run the wall time, the final return (bench_deeprl's measure), the updates, and CG's median products
per update, and per task the float32/float64 wall ratio of each repeat, their median and range. The returns are
not expected to agree to the bit (float32 rounds the actions' means, and the runs part from there); they are the
same learner.

Usage:
    python benchmarks/bench_network_dtype.py --tasks HalfCheetah-v5 --budget 100000 --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_deeprl  # noqa: E402
from _common import machine_meta, write_results  # noqa: E402

DTYPES = ("float64", "float32")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["HalfCheetah-v5"], choices=list(bench_deeprl.TASKS))
    ap.add_argument("--budget", type=int, default=100_000, help="env-steps per run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch and BLAS threads of each run")
    ap.add_argument("--out", default=str(HERE / "results" / "network_dtype.json"))
    args = ap.parse_args(argv)
    rows = []
    for task in args.tasks:
        runs: list[dict[str, Any]] = []
        for repeat in range(args.repeats):
            for dtype in (DTYPES if repeat % 2 == 0 else DTYPES[::-1]):
                deeprl_args = bench_deeprl.parser().parse_args(["--threads", str(args.threads),
                                                                "--network-dtype", dtype])
                run = bench_deeprl.run_one("covariant-mlp", task, args.seed, args.budget, deeprl_args)
                runs.append({"repeat": repeat, "dtype": dtype, **{k: run.get(k) for k in (
                    "seconds", "final_return", "updates", "accepted", "cg_iterations_median", "train_steps")}})
                print(f"{task} repeat {repeat} {dtype}: {run['seconds']:.1f} s, final return "
                      f"{run['final_return']}", flush=True)
        seconds = {(r["repeat"], r["dtype"]): r["seconds"] for r in runs}
        ratios = [seconds[(k, "float32")] / seconds[(k, "float64")] for k in range(args.repeats)]
        for dtype in DTYPES:
            mine = [r for r in runs if r["dtype"] == dtype]
            rows.append({"task": task, "dtype": dtype, "budget": args.budget, "seed": args.seed,
                         "repeats": args.repeats,
                         "wall_median": statistics.median(r["seconds"] for r in mine),
                         "final_returns": [r["final_return"] for r in mine],
                         "updates": [r["updates"] for r in mine],
                         "cg_iterations_median": statistics.median(r["cg_iterations_median"] for r in mine),
                         "ratios_over_float64": ratios if dtype == "float32" else None, "runs": mine})
    write_results(args.out, machine_meta(tasks=args.tasks, budget=args.budget, seed=args.seed, repeats=args.repeats,
                                         threads=args.threads), rows)


if __name__ == "__main__":
    main()
