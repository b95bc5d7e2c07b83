"""Benchmark (issue 16): env-steps per second of the whole CartPole-v1 learning loop against Gymnasium's vector
CartPole stepped alone with random actions.

Ours: ``covariant.training.train(env="CartPole-v1", num_envs=E, episodes=…, iterations=…, seed=…)`` with the default
settings (linear softmax over the raw observation, GPOMDP, natural step with backtracking, no evaluations), whose
episodes run in the compiled rollout (:mod:`covariant.samplers.cartpole`, ``rollout="auto"``). Its rate is the
env-steps of all iterations over the sum of the records' ``wall_time_iteration`` (sampling, estimator, solve, step
check and bookkeeping of every iteration; building the run once is left out and reported apart as the wall clock of
the whole call). The reference: ``gymnasium.make_vec("CartPole-v1", num_envs=E, vectorization_mode=
"vector_entry_point")`` (Gymnasium's numpy-vectorized CartPole, autoreset as it comes) stepped with uniformly random
actions (``Generator.integers(0, 2, E)`` per step, drawn inside the timed loop) for the same number of env-steps as
our run took; timed from after its reset. For context, the same loop with ``rollout="gymnasium"`` (episodes stepped
through Gymnasium's ``SyncVectorEnv`` of E copies): the same numbers, checked here.

The three sides alternate within each repeat (order reversed every other repeat); a warm-up run of each goes first
(ours in full, which also gives the step count). BLAS and numba run one thread each (set before numpy loads), so both sides use one core. The ratio is taken
per repeat (loop rate over the reference's rate in the same repeat) and reported as min / median / max; the load
average is recorded before and after.

    python benchmarks/bench_cartpole_loop.py [--configs 8:100,64:200] [--iterations 40] [--repeats 3]
        [--seed 0] [--out benchmarks/results/cartpole_loop.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
from _common import machine_meta, write_results  # noqa: E402

from covariant.training import train  # noqa: E402


def loop_run(num_envs: int, episodes: int, iterations: int, seed: int, rollout: str) -> dict:
    """One training run: its env-steps, the summed iteration wall time, the call's wall clock, and its J curve."""
    t0 = time.perf_counter()
    result = train(env="CartPole-v1", num_envs=num_envs, episodes=episodes, iterations=iterations, seed=seed,
                   rollout=rollout)
    wall = time.perf_counter() - t0
    steps = int(sum(h["steps"] for h in result.history))
    seconds = float(sum(h["wall_time_iteration"] for h in result.history))
    return {"steps": steps, "seconds": seconds, "wall_s": wall, "rate": steps / seconds,
            "J": [h["J"] for h in result.history], "theta": result.theta.tolist()}


def gym_run(num_envs: int, steps: int, seed: int) -> dict:
    """Gymnasium's vector CartPole stepped with random actions for at least ``steps`` env-steps."""
    envs = gymnasium.make_vec("CartPole-v1", num_envs=num_envs, vectorization_mode="vector_entry_point")
    envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    calls = -(-steps // num_envs)
    t0 = time.perf_counter()
    for _ in range(calls):
        envs.step(rng.integers(0, 2, num_envs))
    seconds = time.perf_counter() - t0
    envs.close()
    return {"steps": calls * num_envs, "seconds": seconds, "rate": calls * num_envs / seconds}


def spread(values: list[float]) -> dict:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="8:100,64:200", help="NUM_ENVS:EPISODES pairs")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/cartpole_loop.json")
    args = parser.parse_args()
    configs = [tuple(int(x) for x in c.split(":")) for c in args.configs.split(",")]
    load_before = os.getloadavg()
    rows = []
    for E, episodes in configs:
        steps = loop_run(E, episodes, args.iterations, args.seed, "auto")["steps"]  # warm-up, and the step count
        loop_run(E, episodes, 2, args.seed, "gymnasium")
        gym_run(E, steps // 10, args.seed)
        runs: dict[str, list[dict]] = {"loop": [], "gym": [], "loop_gymnasium": []}
        sides = {"loop": lambda: loop_run(E, episodes, args.iterations, args.seed, "auto"),
                 "gym": lambda r: gym_run(E, steps, args.seed + r),
                 "loop_gymnasium": lambda: loop_run(E, episodes, args.iterations, args.seed, "gymnasium")}
        for r in range(args.repeats):
            order = ["loop", "gym", "loop_gymnasium"]
            for side in (order if r % 2 == 0 else order[::-1]):
                runs[side].append(sides[side](r) if side == "gym" else sides[side]())
        identical = all(run["J"] == runs["loop"][0]["J"] and run["theta"] == runs["loop"][0]["theta"]
                        for run in runs["loop"] + runs["loop_gymnasium"])
        ratios = [a["rate"] / b["rate"] for a, b in zip(runs["loop"], runs["gym"], strict=True)]
        context = [a["rate"] / b["rate"] for a, b in zip(runs["loop_gymnasium"], runs["gym"], strict=True)]
        row = {"num_envs": E, "episodes": episodes, "iterations": args.iterations, "repeats": args.repeats,
               "env_steps": runs["loop"][0]["steps"], "final_J": runs["loop"][0]["J"][-1],
               "loop_steps_per_s": statistics.median(x["rate"] for x in runs["loop"]),
               "gym_steps_per_s": statistics.median(x["rate"] for x in runs["gym"]),
               "loop_gymnasium_steps_per_s": statistics.median(x["rate"] for x in runs["loop_gymnasium"]),
               "ratio": spread(ratios), "ratio_gymnasium_rollout": spread(context),
               "loop_wall_s": [x["wall_s"] for x in runs["loop"]],
               "per_repeat": {side: [{k: v for k, v in x.items() if k not in ("J", "theta")} for x in xs]
                              for side, xs in runs.items()},
               "identical_histories": identical}
        rows.append(row)
        print(f"E={E:3d} episodes={episodes} steps={row['env_steps']} loop {row['loop_steps_per_s']:,.0f}/s "
              f"gym {row['gym_steps_per_s']:,.0f}/s ratio {row['ratio']['min']:.2f}-{row['ratio']['max']:.2f} "
              f"(median {row['ratio']['median']:.2f}); rollout=gymnasium {row['loop_gymnasium_steps_per_s']:,.0f}/s "
              f"identical={identical}", flush=True)
    write_results(args.out, machine_meta(threads=1, load_average_before=list(load_before),
                                         load_average_after=list(os.getloadavg()),
                                         gymnasium=gymnasium.__version__), rows)


if __name__ == "__main__":
    main()
