"""Benchmark: exact natural gradient of the average objective against model size (issue 2).

For random MDPs with S states and A = 4 actions (dense Dirichlet transitions) and a tabular softmax policy, time
`covariant.analyze` (stationary distribution, differential values, ∇J, Theorem 1's block-diagonal metric and the
block-wise minimum-norm solve), and side by side the same computation finished with the naive dense route — the
(S·A)×(S·A) metric built densely and solved with numpy's pseudo-inverse — where that is affordable.

Runs on one core (BLAS threads pinned to 1 before numpy loads). Usage:

    python benchmarks/bench_exact.py [--sizes 100,250,500,1000,2000] [--dense-max 500] [--repeats 3]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _common import machine_meta, write_results  # noqa: E402

from covariant import Objective, TabularSoftmaxPolicy, analyze, random_model  # noqa: E402


def best_time(fn, repeats: int) -> float:
    """The fastest of ``repeats`` wall-clock timings of ``fn()`` (the least disturbed by other load)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="100,250,500,1000,2000")
    parser.add_argument("--actions", type=int, default=4)
    parser.add_argument("--dense-max", type=int, default=500, help="largest S for the dense-pinv comparison")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="benchmarks/results/exact.json")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    objective = Objective.average()
    rows = []
    print(f"{'S':>6} {'n params':>9} {'covariant [s]':>14} {'dense pinv [s]':>15} {'ratio':>8} {'max |diff|':>11}")
    for S in sizes:
        rng = np.random.default_rng(S)
        model = random_model(S, args.actions, rng)
        policy = TabularSoftmaxPolicy(S, args.actions)
        theta = rng.standard_normal(policy.n_params)
        fast = best_time(lambda: analyze(model, policy, theta, objective).natural_gradient, args.repeats)
        row = {"S": S, "A": args.actions, "n": policy.n_params, "covariant_s": fast}
        if S <= args.dense_max:
            def dense_route():
                result = analyze(model, policy, theta, objective)
                G = result.metric.to_dense()
                return np.linalg.pinv(G, rcond=1e-12, hermitian=True) @ result.gradient, result.natural_gradient
            dense = best_time(dense_route, 1 if S > 250 else args.repeats)
            x_dense, x_block = dense_route()
            row.update(dense_pinv_s=dense, ratio=dense / fast, max_abs_diff=float(np.abs(x_dense - x_block).max()))
        rows.append(row)
        d = row.get("dense_pinv_s")
        dense_txt = f"{d:.3f}" if d is not None else "-"
        ratio_txt = f"{row['ratio']:.0f}x" if d is not None else "-"
        diff_txt = f"{row['max_abs_diff']:.1e}" if d is not None else "-"
        print(f"{S:>6} {policy.n_params:>9} {fast:>14.3f} {dense_txt:>15} {ratio_txt:>8} {diff_txt:>11}")
    write_results(args.out, machine_meta(threads=1), rows)


if __name__ == "__main__":
    main()
