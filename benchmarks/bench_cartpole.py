"""CartPole-v1 benchmark (issue 6): episodes and wall time to solve, natural vs vanilla, beside sb3-contrib TRPO.

Solved means a mean return ≥ 475 over 100 fresh evaluation episodes of the stochastic policy. Ours: a linear
softmax over the raw observation (4 features, no bias) from zero weights (the uniform policy), GPOMDP with its
per-time baseline, the per-step path metric, and a fixed metric-length step Δθ = ε d/√(dᵀĜd) with
d = (Ĝ + δI)⁻¹g (natural; δ = ``--damping``, default 1) or g (vanilla); ``--episodes`` episodes per update, an
evaluation every ``--eval-every`` updates. The peer: sb3-contrib 2.9 TRPO with its default MlpPolicy and
hyperparameters (2048 env-steps per update), evaluated the same way after an update whose own episodes average
≥ 380 (benchmarks/peers/sb3_trpo_cartpole.py, its own venv). Wall times include the evaluations, which are also
reported apart.

Ours runs ``covariant.training.train(env="CartPole-v1", method=…, episodes=…, num_envs=episodes,
step="metric-length:ε", damping=δ, eval_episodes=100, eval_every=…, target_return=475, seed=…)`` — the loop of
``covariant train --env CartPole-v1`` (objective: the finite horizon of the 500-step time limit); its seconds are
the wall time of the whole call (environments built, training, evaluations).

    python benchmarks/bench_cartpole.py [--seeds 5] [--natural 4] [--vanilla 2] [--episodes 10] [--budget 300]
        [--eval-every 5] [--only natural|vanilla|peer] [--no-peer] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np
from _common import machine_meta, write_results

from covariant.training import train

HERE = Path(__file__).resolve().parent
PEER_PYTHON = HERE / ".venv-sb3" / "bin" / "python"
PEER_SCRIPT = HERE / "peers" / "sb3_trpo_cartpole.py"


def ours(method: str, size: float, episodes: int, budget: int, eval_every: int, seed: int,
         damping: float = 0.0) -> dict:
    t0 = time.perf_counter()
    result = train(env="CartPole-v1", method=method, iterations=budget, episodes=episodes,
                   step=f"metric-length:{size}", damping=damping, seed=seed, num_envs=episodes, eval_episodes=100,
                   eval_every=eval_every, target_return=475.0)
    seconds = time.perf_counter() - t0
    solved = result.solved_at is not None
    done = result.history[-1]
    return {"solved": solved, "updates": len(result.history),
            "train_episodes": sum(h["episodes"] for h in result.history) if solved else None,
            "train_steps": done["total_steps"] if solved else None, "seconds": seconds,
            "eval_seconds": sum(e["seconds"] for e in result.evaluations),
            "final_eval": result.evaluations[-1]["mean_return"] if result.evaluations else None}


def peer(seed: int, max_steps: int) -> dict:
    out = subprocess.run([str(PEER_PYTHON), str(PEER_SCRIPT), "--seed", str(seed), "--max-steps", str(max_steps)],
                         check=True, capture_output=True, text=True)
    data = json.loads(out.stdout.strip().splitlines()[-1])
    solved = data["solved"]
    return {"solved": solved is not None, "train_episodes": solved["episodes"] if solved else None,
            "train_steps": solved["steps"] if solved else None, "seconds": data["seconds"],
            "eval_seconds": data["eval_seconds"], "versions": {k: data[k] for k in
                                                               ("version", "stable_baselines3", "torch")}}


def summarize(runs: list[dict]) -> dict:
    def med(key: str) -> float | None:
        vals = [r[key] if r[key] is not None else math.inf for r in runs]
        m = float(np.median(vals))
        return m if math.isfinite(m) else None

    return {"solved": sum(r["solved"] for r in runs), "median_episodes": med("train_episodes"),
            "median_steps": med("train_steps"), "median_seconds": float(np.median([r["seconds"] for r in runs])),
            "median_train_seconds": float(np.median([r["seconds"] - r["eval_seconds"] for r in runs]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--natural", default="4", help="metric lengths ε of the natural runs")
    parser.add_argument("--vanilla", default="2", help="metric lengths ε of the vanilla runs")
    parser.add_argument("--damping", type=float, default=1.0,
                        help="natural runs: solve (Ĝ + δI)d = g (0: the minimum-norm Ĝ⁺g)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per update")
    parser.add_argument("--only", choices=("natural", "vanilla", "peer"), default=None, help="run one learner only")
    parser.add_argument("--budget", type=int, default=300, help="updates per run")
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--peer-max-steps", type=int, default=300_000)
    parser.add_argument("--no-peer", action="store_true")
    parser.add_argument("--out", default="benchmarks/results/cartpole.json")
    args = parser.parse_args()
    learners = [("covariant", "natural", float(s)) for s in args.natural.split(",") if s] + \
        [("covariant", "vanilla", float(s)) for s in args.vanilla.split(",") if s]
    if not args.no_peer and not PEER_PYTHON.exists():
        print(f"note: {PEER_PYTHON} is missing, so sb3-contrib TRPO is skipped (bash benchmarks/peers/setup_sb3.sh)")
        args.no_peer = True
    if not args.no_peer:
        learners.append(("sb3-contrib", "TRPO", math.nan))
    if args.only is not None:
        learners = [entry for entry in learners if (entry[1] if entry[0] == "covariant" else "peer") == args.only]
    rows = []
    print(f"CartPole-v1 until the mean of 100 evaluation episodes >= 475, {args.seeds} seeds")
    for lib, method, size in learners:
        runs = []
        for seed in range(args.seeds):
            run = ours(method, size, args.episodes, args.budget, args.eval_every, seed,
                       args.damping if method == "natural" else 0.0) if lib == "covariant" \
                else peer(seed, args.peer_max_steps)
            runs.append(run)
            print(f"  {lib} {method} {size:g} seed {seed}: solved={run['solved']} episodes={run['train_episodes']} "
                  f"steps={run['train_steps']} {run['seconds']:.1f}s (eval {run['eval_seconds']:.1f}s)", flush=True)
        row = {"library": lib, "method": method, "step_size": None if math.isnan(size) else size,
               "damping": args.damping if method == "natural" else None,
               "episodes_per_update": args.episodes if lib == "covariant" else None, "runs": runs,
               **summarize(runs)}
        rows.append(row)
        print(f"{lib:>12} {method:>8} {'' if math.isnan(size) else size:>4}: solved {row['solved']}/{args.seeds}, "
              f"median {row['median_episodes']} episodes / {row['median_steps']} steps, "
              f"{row['median_seconds']:.1f}s ({row['median_train_seconds']:.1f}s without evaluation)", flush=True)
    write_results(args.out, machine_meta(**vars(args), time=time.strftime("%H:%M:%S")), rows)


if __name__ == "__main__":
    main()
