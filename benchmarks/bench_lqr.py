"""LQR learning benchmark (issue 6): covariant's natural / vanilla gradient vs MushroomRL 1.10 eNAC and GPOMDP.

The problem is MushroomRL's ``LQR.generate(dimensions=2, horizon=100, gamma=0.99)`` rebuilt in covariant
(:func:`covariant.lqr.mushroom_lqr`: A = B = I, Q = diag(0.9, 0.1), R = diag(0.1, 0.9), x₀ = (10, 10), no noise),
with a linear Gaussian policy u ~ N(Kx, σ²I) of fixed σ (``--sigma``) started at K = 0. Every iterate of every
learner — ours and the peer's — is scored by the *exact* discounted return of covariant's Lyapunov analysis, and a
run counts as converged at the first iterate within 1 % of the best stationary linear policy's return
(:func:`covariant.lqr.best_linear_gain`). Both sides get ``--episodes`` episodes per update and a small grid of step
sizes (ours: metric length ε of Δθ = ε d/√(dᵀĜd); MushroomRL: its AdaptiveOptimizer(eps), a Euclidean step of
length √eps), over ``--seeds`` seeds.

Ours is ``covariant.training.train(env="covariant/LQR-v0", env_kwargs={"problem": mushroom_lqr()},
objective="discounted", discount=0.99, horizon=100, num_envs=episodes, fixed_std=True, init_log_std=log σ,
step="metric-length:ε", method=natural|vanilla)`` — the same loop as ``covariant train --env covariant/LQR-v0``.

Speed: env-steps per second of the whole learning loop (sampling + estimation + step; the sum of the records'
``wall_time_iteration`` — the exact J of each iterate is not computed in these runs, ``no_exact``), ours at the same
batch and at ``--big-batch`` episodes per update, each with the compiled rollout (``rollout="auto"``,
:class:`covariant.samplers.lqr.LQRSampler`) and by stepping the native vector env ``covariant/LQR-v0``
(``rollout="gymnasium"``, the same numbers), the peer's through its Core, all measured in each repeat, the order
reversed every other repeat. Ratios are taken within a repeat. Rows ``{"speed": NAME, "unit": …, "values": [per
repeat], "median": …, "min": …, "max": …}``; with ``--speed-only --out benchmarks/results/lqr_speed.json`` the record
of RESULTS.md's table ``lqr-speed``.

    python benchmarks/bench_lqr.py [--seeds 2] [--episodes 20] [--budget 100] [--sigma 0.5] [--no-peer] [--out FILE]
    python benchmarks/bench_lqr.py --speed-only --speed-repeats 3 --out benchmarks/results/lqr_speed.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from _common import machine_meta, write_results

from covariant.lqr import best_linear_gain, lqr_value, mushroom_lqr
from covariant.policies import LinearGaussianPolicy
from covariant.training import train

HERE = Path(__file__).resolve().parent
PEER_PYTHON = HERE / ".venv-mushroom" / "bin" / "python"
PEER_SCRIPT = HERE / "peers" / "mushroom_lqr.py"


def ours(method: str, size: float, episodes: int, iterations: int, sigma: float, seed: int,
         track_exact: bool = True, rollout: str = "auto") -> dict:
    """One run of ``covariant.training.train`` on ``covariant/LQR-v0`` (``episodes`` copies side by side), through
    the compiled rollout (``auto``) or the vector env (``gymnasium``)."""
    result = train(env="covariant/LQR-v0", env_kwargs={"problem": mushroom_lqr()}, method=method,
                   objective="discounted", discount=0.99, horizon=100, iterations=iterations, episodes=episodes,
                   num_envs=episodes, fixed_std=True, init_log_std=math.log(sigma), step=f"metric-length:{size}",
                   seed=seed, no_exact=not track_exact, rollout=rollout)
    wall = sum(h["wall_time_iteration"] for h in result.history)
    steps = result.history[-1]["total_steps"]
    exact = [h.get("exact_J") for h in result.history] + [result.final_exact_J]
    if track_exact and all(J is None for J in exact):
        raise RuntimeError("no exact J was recorded: the LQR objective and the training objective differ")
    return {"exact_J": exact, "steps": steps, "seconds": wall, "steps_per_second": steps / wall}


def peer(algorithm: str, eps: float, episodes: int, fits: int, sigma: float, seed: int) -> dict:
    out = subprocess.run([str(PEER_PYTHON), str(PEER_SCRIPT), "--algorithm", algorithm, "--eps", str(eps),
                          "--episodes", str(episodes), "--fits", str(fits), "--sigma", str(sigma),
                          "--seed", str(seed)], check=True, capture_output=True, text=True)
    data = json.loads(out.stdout.strip().splitlines()[-1])
    policy = LinearGaussianPolicy(2, 2, learn_std=False, fixed_log_std=math.log(sigma))
    problem = mushroom_lqr()
    exact = []
    for w in data.pop("weights"):
        w = np.asarray(w, dtype=float)
        try:
            exact.append(lqr_value(problem, policy, w) if np.all(np.isfinite(w)) else None)
        except ValueError:
            exact.append(None)
    data["exact_J"] = exact
    return data


def _ours_name(episodes: int, rollout: str) -> str:
    return f"covariant natural N={episodes}" + (" compiled" if rollout == "auto" else " gymnasium")


def episodes_to(exact: list, target: float, episodes: int) -> int | None:
    """Episodes spent before the first iterate with exact J ≥ target (iterate k costs k updates)."""
    for k, J in enumerate(exact):
        if J is not None and J >= target:
            return k * episodes
    return None


def median_or_none(values: list) -> float | None:
    finite = [v if v is not None else math.inf for v in values]
    m = float(np.median(finite))
    return m if math.isfinite(m) else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per update, both sides")
    parser.add_argument("--budget", type=int, default=100, help="updates per run")
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--sizes", default="0.1,0.2,0.5,1.0", help="our metric lengths ε")
    parser.add_argument("--peer-eps", default="0.001,0.01,0.1", help="MushroomRL AdaptiveOptimizer eps")
    parser.add_argument("--big-batch", type=int, default=1000, help="episodes per update of the speed run")
    parser.add_argument("--no-peer", action="store_true")
    parser.add_argument("--speed-only", action="store_true", help="skip the learning comparison")
    parser.add_argument("--speed-repeats", type=int, default=3)
    parser.add_argument("--speed-iterations", type=int, default=200,
                        help="our updates per speed run at --episodes (10 at --big-batch)")
    parser.add_argument("--out", default="benchmarks/results/lqr.json")
    args = parser.parse_args()

    policy = LinearGaussianPolicy(2, 2, learn_std=False, fixed_log_std=math.log(args.sigma))
    problem = mushroom_lqr()
    gain, J_best = best_linear_gain(problem, policy)
    target = J_best - 0.01 * abs(J_best)
    print(f"best stationary linear policy: J = {J_best:.4f} (gain {np.round(gain, 4).tolist()}); "
          f"target J >= {target:.4f}; start J = {lqr_value(problem, policy, np.zeros(4)):.4f}")
    rows = []
    if not args.speed_only:
        print(f"episodes to within 1 % ({args.episodes} episodes/update, budget {args.budget} updates, "
              f"{args.seeds} seeds; None = not within the budget)")
    learners = [("covariant", m, float(s)) for m in ("natural", "vanilla") for s in args.sizes.split(",")]
    if not args.no_peer and not PEER_PYTHON.exists():
        print(f"note: {PEER_PYTHON} is missing, so MushroomRL is skipped (bash benchmarks/peers/setup_mushroom.sh)")
        args.no_peer = True
    if not args.no_peer:
        learners += [("mushroom", a, float(e)) for a in ("enac", "gpomdp") for e in args.peer_eps.split(",")]
    for lib, method, size in ([] if args.speed_only else learners):
        hits, speeds = [], []
        for seed in range(args.seeds):
            run = ours(method, size, args.episodes, args.budget, args.sigma, seed) if lib == "covariant" else \
                peer(method, size, args.episodes, args.budget, args.sigma, seed)
            hits.append(episodes_to(run["exact_J"], target, args.episodes))
            speeds.append(run["steps_per_second"])
        row = {"library": lib, "method": method, "step_size": size, "episodes_to_1pct": hits,
               "median_episodes": median_or_none(hits), "learning_steps_per_second": float(np.median(speeds))}
        rows.append(row)
        print(f"{lib:>10} {method:>8} {size:>6g}  episodes {hits}  median {row['median_episodes']}  "
              f"({row['learning_steps_per_second']:,.0f} env-steps/s while learning)", flush=True)

    # Throughput, interleaved so that all sides see the same machine load: per repeat, MushroomRL eNAC and GPOMDP
    # (20 fits of --episodes episodes, eps = 0.01), then our natural loop without exact scoring at --episodes and at
    # --big-batch episodes per update, compiled and through the vector env; every other repeat in reverse order.
    # Ratios are taken within a repeat; the record keeps every repeat, the median and the range.
    sides: list[tuple[str, Callable[[], float]]] = []
    if not args.no_peer:
        for algorithm in ("enac", "gpomdp"):
            sides.append((f"mushroom {algorithm}", lambda a=algorithm: peer(a, 0.01, args.episodes, 20, args.sigma,
                                                                             0)["steps_per_second"]))
    for n in (args.episodes, args.big_batch):
        for rollout in ("auto", "gymnasium"):
            iterations = args.speed_iterations if n <= 100 else 10
            sides.append((_ours_name(n, rollout), lambda n=n, r=rollout, k=iterations: ours(
                "natural", 0.2, n, k, args.sigma, 0, track_exact=False, rollout=r)["steps_per_second"]))
    for n in (args.episodes, args.big_batch):  # warm-up: imports, the compiled loop's cache, first allocations
        for rollout in ("auto", "gymnasium"):
            ours("natural", 0.2, n, 2, args.sigma, 0, track_exact=False, rollout=rollout)
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    speed: dict[str, list[float]] = {}
    for repeat in range(args.speed_repeats):
        now = {name: measure() for name, measure in (sides if repeat % 2 == 0 else sides[::-1])}
        for n in (args.episodes, args.big_batch):
            compiled, stepped = _ours_name(n, "auto"), _ours_name(n, "gymnasium")
            now[f"{compiled} / {stepped}"] = now[compiled] / now[stepped]
            if not args.no_peer:
                for name in (compiled, stepped):
                    for algorithm in ("enac", "gpomdp"):
                        now[f"{name} / mushroom {algorithm}"] = now[name] / now[f"mushroom {algorithm}"]
        print(f"repeat {repeat + 1}: " + ", ".join(f"{k} {v:,.1f}" for k, v in now.items()), flush=True)
        for key, value in now.items():
            speed.setdefault(key, []).append(value)
    for key, values in speed.items():
        unit = "ratio" if "/" in key else "env-steps/s"
        rows.append({"speed": key, "unit": unit, "values": values, "median": float(np.median(values)),
                     "min": float(min(values)), "max": float(max(values))})
        shown = "×" if unit == "ratio" else " env-steps/s"
        print(f"{key:>70}: median {np.median(values):,.1f}{shown}  ({', '.join(f'{v:,.1f}' for v in values)})")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    meta = machine_meta(**vars(args), J_best=J_best, target=target, time=time.strftime("%H:%M:%S"),
                        load_average_before=None if load_before is None else [round(x, 2) for x in load_before],
                        load_average_after=None if load is None else [round(x, 2) for x in load])
    write_results(args.out, meta, rows)


if __name__ == "__main__":
    main()
