"""Sweep: the default step of ``covariant train MODEL`` (issue 15).

``covariant train two-state --out DIR`` with no step options runs the backtracking rule: the metric-length step ε,
halved until the sampled KL ≤ ``max-kl`` and the surrogate improves. This sweeps ε and the KL bound (as a multiple
of ε², the schema's default being 1·ε²) with every other setting at its default (average reward, 100 iterations ×
100 paths, GPOMDP, per-step metric, θ = 0), over seeds, and reports for each pair the fraction of steps accepted,
the first iteration whose exact J reaches 1.9, and the final exact J (the optimum is 2). Each run is
``covariant.training.train(model=..., step=f"backtracking:{ε}", max_kl=m·ε², seed=s)`` — the loop of the command.

    python benchmarks/bench_defaults.py [--sizes 0.02,0.05,0.1,0.2] [--kl-multiples 1,4,16] [--seeds 3]
        [--model two-state] [--iterations 100]
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import machine_meta, write_results

from covariant.training import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="0.02,0.05,0.1,0.2")
    parser.add_argument("--kl-multiples", default="1,4,16")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--model", default="two-state")
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--level", type=float, default=1.9, help="J level whose first iteration is reported")
    parser.add_argument("--out", default="benchmarks/results/defaults.json")
    args = parser.parse_args()
    sizes = [float(x) for x in args.sizes.split(",")]
    multiples = [float(x) for x in args.kl_multiples.split(",")]
    rows = []
    print(f"{args.model}: backtracking:ε with max-kl = m·ε², {args.iterations} iterations, seeds 0..{args.seeds - 1}")
    print(f"{'ε':>6} {'m':>4} {'accepted (per seed)':>26} {f'→{args.level:g} (per seed)':>22} "
          f"{'final exact J (min)':>20} {'s/run':>6}")
    for eps in sizes:
        for m in multiples:
            acc, hit, final, wall = [], [], [], []
            for seed in range(args.seeds):
                t0 = time.perf_counter()
                r = train(model=args.model, iterations=args.iterations, step=f"backtracking:{eps}",
                          max_kl=m * eps * eps, seed=seed)
                wall.append(time.perf_counter() - t0)
                acc.append(sum(bool(h["accepted"]) for h in r.history) / len(r.history))
                hit.append(next((h["iteration"] for h in r.history if h["exact_J"] >= args.level), None))
                final.append(r.final_exact_J)
                rows.append({"model": args.model, "step_size": eps, "kl_multiple": m, "max_kl": m * eps * eps,
                             "seed": seed, "accepted_fraction": acc[-1], "iterations_to_level": hit[-1],
                             "level": args.level, "final_exact_J": final[-1], "wall_s": wall[-1]})
            print(f"{eps:>6g} {m:>4g} {' '.join(f'{a:.2f}' for a in acc):>26} "
                  f"{' '.join('never' if h is None else str(h) for h in hit):>22} {min(final):>20.4f} "
                  f"{statistics.median(wall):>6.1f}", flush=True)
    write_results(args.out, machine_meta(benchmark="defaults", model=args.model, iterations=args.iterations), rows)


if __name__ == "__main__":
    main()
