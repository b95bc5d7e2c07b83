"""Benchmark: the natural direction of a linear Gaussian policy over many features, dense against Kronecker blocks.

The per-step metric of u ~ N(s₁Kφ, diag σ²) is (diag(s₁²/σ²) ⊗ C) ⊕ 2s₂²(Σw)I with C = Σ w φφᵀ (paper §2.4's G;
covariant.policies.gaussian). Held dense it is solved by an eigen-solve of the whole (m·k)×(m·k) matrix; held as its
blocks (covariant.metric.KroneckerBlockMetric) by one eigen-solve of the k×k matrix C. For an RBF policy over 256
random Fourier features and a bias (k = 257; the MuJoCo rows of bench_deeprl.py) with m = 2, 3, 6 action dimensions
(Swimmer, Hopper, Walker2d and HalfCheetah), this times both solves of the same damped system (TRPO's damping
0.1·m, as bench_deeprl.trpo_region gives ours' units) and of the undamped minimum-norm one, on the metric of 2000
random feature rows: the two alternate, each ``--repeats`` times, and the ratio dense/Kronecker is quoted per pair
(median and range). Also records the largest relative difference of the two solutions. BLAS threads pinned to
``--threads`` (default 1, as the deep-RL benchmark's runs).

    python benchmarks/bench_gaussian_metric.py [--threads 1] [--repeats 5] [--features 257] [--dims 2 3 6]
"""

from __future__ import annotations

import argparse
import os
import sys

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="BLAS threads (pinned before numpy loads)")
    ap.add_argument("--repeats", type=int, default=5, help="timed pairs per case")
    ap.add_argument("--features", type=int, default=257, help="k, the feature count (RBF 256 and a bias)")
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3, 6], help="m, the action dimensions")
    ap.add_argument("--rows", type=int, default=2000, help="feature rows the metric is built from")
    ap.add_argument("--out", default="benchmarks/results/gaussian_metric.json")
    args = ap.parse_args(argv)
    if args.threads < 1 or args.repeats < 1 or args.features < 1 or args.rows < 1 or min(args.dims) < 1:
        ap.error("--threads, --repeats, --features, --rows and --dims must be >= 1")
    return args


ARGS = parse_args(sys.argv[1:])
for _var in _THREAD_VARS:
    os.environ[_var] = str(ARGS.threads)

import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_meta, write_results  # noqa: E402

from covariant.metric import DenseMetric, KroneckerBlockMetric  # noqa: E402
from covariant.policies.gaussian import LinearGaussianPolicy  # noqa: E402


def case(k: int, m: int, rows: int, damping: float, repeats: int, seed: int = 0) -> dict[str, Any]:
    """One (k, m, damping) case: alternating timed solves of the same system, dense and Kronecker."""
    rng = np.random.default_rng(seed)
    policy = LinearGaussianPolicy(k, m)
    theta = rng.standard_normal(policy.n_params) * 0.05
    x = np.cos(rng.standard_normal((rows, k)))  # features of the RBF's bounded kind
    x[:, -1] = 1.0  # the bias
    blocks = policy.fisher_metric(theta, x, np.full(rows, 1.0 / rows))
    assert isinstance(blocks, KroneckerBlockMetric), "the case must be large enough for the structured metric"
    dense = DenseMetric(blocks.to_dense())
    g = rng.standard_normal(policy.n_params)
    dense_s, kron_s, ratios = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x_dense = dense.solve(g, damping=damping)
        t1 = time.perf_counter()
        x_kron = blocks.solve(g, damping=damping)
        t2 = time.perf_counter()
        dense_s.append(t1 - t0)
        kron_s.append(t2 - t1)
        ratios.append((t1 - t0) / (t2 - t1))
    diff = float(np.linalg.norm(x_kron - x_dense) / np.linalg.norm(x_dense))
    return {"features": k, "action_dim": m, "n_params": policy.n_params, "damping": damping, "repeats": repeats,
            "dense_s_median": statistics.median(dense_s), "kronecker_s_median": statistics.median(kron_s),
            "ratio_median": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios),
            "relative_difference": diff}


def main() -> None:
    args = ARGS
    rows = []
    for m in args.dims:
        for damping in (0.1 * m, 0.0):
            row = case(args.features, m, args.rows, damping, args.repeats)
            rows.append(row)
            print(f"k={row['features']} m={m} n={row['n_params']} damping={damping:g}: dense "
                  f"{row['dense_s_median'] * 1e3:.1f} ms, Kronecker {row['kronecker_s_median'] * 1e3:.2f} ms, "
                  f"ratio {row['ratio_median']:.0f} ({row['ratio_min']:.0f}–{row['ratio_max']:.0f}), "
                  f"relative difference {row['relative_difference']:.1e}", flush=True)
    write_results(args.out, machine_meta(threads=args.threads, rows_per_metric=args.rows), rows)


if __name__ == "__main__":
    main()
