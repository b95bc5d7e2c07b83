"""Learning benchmark: sampled natural vs vanilla policy gradient on the two-state MDP (issue 3).

Average reward, the paper's start policy π(stay|0) = 0.8, π(stay|1) = 0.1, GPOMDP with the β trace and a mean
baseline, per-step metric; both methods get the same samples per iteration (``--episodes`` paths of
``--horizon`` steps) and the same step rule. Reports, over ``--seeds`` seeds, the iterations (and env-steps)
until the exact J of the iterate first reaches 1.9. Each run is ``covariant.training.train(model="two-state",
objective="average", horizon=…, episodes=…, step="constant:0.05" | "backtracking:0.1", theta=…, seed=…)`` — the
loop of ``covariant train two-state`` (β = 0.95, the average objective's default).

    python benchmarks/bench_two_state_sampled.py [--seeds 5] [--iterations 400] [--episodes 10] [--horizon 100]
        [--out FILE]
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import machine_meta, write_results

from covariant import TabularSoftmaxPolicy
from covariant.training import train

START = np.log([[0.8, 0.2], [0.1, 0.9]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=400)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--out", default="benchmarks/results/two_state_sampled.json")
    args = parser.parse_args()
    theta0 = TabularSoftmaxPolicy(2, 2).theta_from_logits(START).tolist()
    rules = [("constant", 0.05), ("backtracking", 0.1)]
    rows = []
    print(f"iterations until exact J >= 1.9 ({args.episodes} paths x {args.horizon} steps per iteration, "
          f"budget {args.iterations} iterations; 'never' = not within the budget)")
    print(f"{'rule':>16} {'method':>8} " + " ".join(f"{'seed ' + str(s):>8}" for s in range(args.seeds))
          + f" {'median':>8}")
    for rule, size in rules:
        for method in ("natural", "vanilla"):
            hits = []
            for seed in range(args.seeds):
                result = train(model="two-state", method=method, objective="average", horizon=args.horizon,
                               iterations=args.iterations, episodes=args.episodes, step=f"{rule}:{size}",
                               seed=seed, theta=theta0)
                exact = np.array([h["exact_J"] for h in result.history])
                reached = np.flatnonzero(exact >= 1.9)
                hits.append(int(reached[0]) if reached.size else None)
            finite = [h if h is not None else np.inf for h in hits]
            median = float(np.median(finite))
            rows.append({"rule": rule, "step_size": size, "method": method, "iterations_to_1.9": hits,
                         "median": None if not np.isfinite(median) else median,
                         "steps_per_iteration": args.episodes * args.horizon})
            cells = " ".join(f"{('never' if h is None else str(h)):>8}" for h in hits)
            print(f"{rule + ' ' + str(size):>16} {method:>8} {cells} "
                  f"{('never' if not np.isfinite(median) else f'{median:g}'):>8}")
    write_results(args.out, machine_meta(**vars(args)), rows)


if __name__ == "__main__":
    main()
