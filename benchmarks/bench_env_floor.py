"""The env-stepping floor of the deep-RL comparison (issue 12): how long the environments alone take for each task's
env-step budget, beside sb3-contrib TRPO's wall time to that budget.

Every learner of ``bench_deeprl.py`` steps the same Gymnasium environment (``gymnasium.make(TASK)`` with its default
wrappers: sb3 through its DummyVecEnv, ours through a SyncVectorEnv) the same number of times, so the time those steps
take is a floor under every learner's wall time. If the floor alone is more than half of TRPO's wall time, no learner
can reach the issue's "wall ≤ 0.5× TRPO's" on that task without stepping the environment faster than TRPO does (in
parallel processes, or a compiled environment: neither is equal resources at one thread).

For each task this times ``--steps`` steps of one environment with uniformly random actions (the action space's
sampler, seeded), resetting at each episode's end, ``--repeats`` times with BLAS/OpenMP and torch threads at 1; the
floor is the median time per step × the task's budget. Random actions end Hopper's and Walker2d's episodes early, so
they reset more often than a learned gait does; a reset costs about as much as a few steps, so the floor is a little
high there, not low (the column ``resets`` says how many). TRPO's wall time is the median over the seeds of
``--deeprl`` (default benchmarks/results/deeprl.json); its commit and load are that record's. Writes
benchmarks/results/env_floor.json.

    OMP_NUM_THREADS=1 python benchmarks/bench_env_floor.py [--tasks Hopper-v5 …] [--steps 20000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_meta, write_results  # noqa: E402
from bench_deeprl import TASKS  # noqa: E402


def time_steps(task: str, steps: int, seed: int) -> tuple[float, int]:
    """Seconds of ``steps`` random-action steps of ``gymnasium.make(task)`` (resets included) and the resets."""
    env = gymnasium.make(task)
    try:
        env.action_space.seed(seed)
        env.reset(seed=seed)
        resets = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
                resets += 1
        return time.perf_counter() - t0, resets
    finally:
        env.close()


def trpo_walls(path: Path) -> tuple[dict[str, list[float]], str | None]:
    """sb3 TRPO's wall times per task in a bench_deeprl record, and that record's commit."""
    if not path.exists():
        return {}, None
    data = json.loads(path.read_text())
    walls: dict[str, list[float]] = {}
    for row in data["rows"]:
        if row["learner"] == "sb3-trpo":
            walls[row["task"]] = [run["seconds"] for run in row["runs"]]
    return walls, data["meta"].get("commit")


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--steps", type=int, default=20_000, help="env-steps per repetition")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--deeprl", default=str(RESULTS_DIR / "deeprl.json"), help="the record of TRPO's wall times")
    ap.add_argument("--out", default=str(RESULTS_DIR / "env_floor.json"))
    args = ap.parse_args(argv)
    walls, deeprl_commit = trpo_walls(Path(args.deeprl))
    rows: list[dict[str, Any]] = []
    for task in args.tasks:
        per_step, resets = [], []
        for repeat in range(args.repeats):
            seconds, count = time_steps(task, args.steps, seed=repeat)
            per_step.append(seconds / args.steps)
            resets.append(count)
        budget = TASKS[task].budget
        floor = statistics.median(per_step) * budget
        trpo = statistics.median(walls[task]) if walls.get(task) else None
        rows.append({"task": task, "budget": budget, "steps": args.steps, "repeats": args.repeats,
                     "us_per_step": [1e6 * s for s in per_step], "resets_median": statistics.median(resets),
                     "floor_s": floor, "trpo_wall_median_s": trpo, "trpo_runs": len(walls.get(task, [])),
                     "floor_over_trpo": None if trpo is None else floor / trpo})
        print(f"{task:15s} {1e6 * statistics.median(per_step):7.1f} µs/step  floor {floor:7.1f} s  TRPO "
              f"{trpo if trpo is None else round(trpo, 1)} s", flush=True)
    write_results(args.out, machine_meta(tasks=args.tasks, steps=args.steps, repeats=args.repeats,
                                         gymnasium=gymnasium.__version__,
                                         deeprl_record=str(Path(args.deeprl).name), deeprl_commit=deeprl_commit),
                  rows)


if __name__ == "__main__":
    main(sys.argv[1:])
