"""Benchmark: solvers for the natural direction G x = ∇J (covariant.solvers).

Goal: the natural direction for a score-matrix metric with n = 100 000 parameters and N = 1 000 paths in under 2 s.

Times `covariant.solvers.solve` on a ScoreMatrixMetric G = SᵀS/N (S random normal, N × n) with "woodbury"
(damping 1e-3 and damping 0) and "cg" (damping 1e-3, tol 1e-8), and for comparison a dense n = 2000 metric with
numpy's `np.linalg.pinv(..., hermitian=True)` and the project's "pinv" and "cholesky". Fast cases report the best of
3 wall-clock times; a case whose first run takes over --slow seconds is run once. Writes benchmarks/results/solvers.json.

BLAS threads are left at the machine's default unless --threads K is given (then pinned before numpy loads).

    python benchmarks/bench_solvers.py [--threads K] [--n 100000] [--samples 1000] [--dense-n 2000]
"""

from __future__ import annotations

import argparse
import os
import sys

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="pin BLAS threads to K (default: leave as is)")
    parser.add_argument("--n", type=int, default=100_000, help="parameters of the score-matrix metric")
    parser.add_argument("--samples", type=int, default=1_000, help="paths N of the score-matrix metric")
    parser.add_argument("--dense-n", type=int, default=2_000, help="size of the dense comparison metric")
    parser.add_argument("--damping", type=float, default=1e-3)
    parser.add_argument("--cg-tol", type=float, default=1e-8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--slow", type=float, default=5.0, help="a first run longer than this is not repeated")
    parser.add_argument("--out", default="benchmarks/results/solvers.json")
    return parser.parse_args(argv)


ARGS = parse_args(sys.argv[1:])
if ARGS.threads is not None:
    if ARGS.threads < 1:
        raise SystemExit("--threads: must be >= 1")
    for _var in _THREAD_VARS:
        os.environ[_var] = str(ARGS.threads)

import ctypes  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402

from _common import machine_meta, write_results  # noqa: E402

from covariant.metric import DenseMetric, ScoreMatrixMetric  # noqa: E402
from covariant.solvers import solve  # noqa: E402


def blas_threads() -> int | None:
    """Best-effort: the thread count the loaded OpenBLAS reports, or None if it cannot be asked."""
    try:
        with open("/proc/self/maps") as fh:
            paths = [line.split()[-1] for line in fh if line.strip()]
    except OSError:
        return None
    libs = {p for p in paths if "openblas" in os.path.basename(p).lower() and ".so" in p}
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_",
                       "openblas_get_num_threads"):
            fn = getattr(lib, symbol, None)
            if fn is not None:
                fn.restype = ctypes.c_int
                return int(fn())
    return None


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    except OSError:
        return platform.processor() or "unknown"
    for line in out.splitlines():
        if line.startswith("Model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def timed(fn: Callable[[], Any], repeats: int, slow: float) -> tuple[float, int, Any]:
    """(best wall time, number of runs, last result); a first run slower than ``slow`` seconds is not repeated."""
    t0 = time.perf_counter()
    result = fn()
    times = [time.perf_counter() - t0]
    while len(times) < repeats and times[0] <= slow:
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), len(times), result


def main() -> None:
    args = ARGS
    rows: list[dict[str, Any]] = []

    def record(case: str, n: int, N: int | None, damping: float, fn: Callable[[], Any]) -> None:
        seconds, runs, result = timed(fn, args.repeats, args.slow)
        row: dict[str, Any] = {"case": case, "n": n, "N": N, "damping": damping, "seconds": seconds, "runs": runs}
        if hasattr(result, "residual"):
            row.update(method=result.method, residual=result.residual, iterations=result.iterations,
                       converged=result.converged, message=result.message)
        else:
            row.update(method="numpy", residual=result, iterations=None, converged=True, message="")
        rows.append(row)

    rng = np.random.default_rng(0)
    n, N = args.n, args.samples
    t0 = time.perf_counter()
    metric = ScoreMatrixMetric(rng.standard_normal((N, n)))
    g = rng.standard_normal(n)
    setup_s = time.perf_counter() - t0
    d = args.damping
    record("score woodbury", n, N, d, lambda: solve(metric, g, method="woodbury", damping=d))
    record("score woodbury", n, N, 0.0, lambda: solve(metric, g, method="woodbury", damping=0.0))
    record("score cg", n, N, d, lambda: solve(metric, g, method="cg", damping=d, tol=args.cg_tol))
    record("score auto", n, N, d, lambda: solve(metric, g, method="auto", damping=d))
    metric = None  # free the score matrix before the dense cases

    m = args.dense_n
    A = rng.standard_normal((m, m))
    dense = DenseMetric(A @ A.T / m)
    gd = rng.standard_normal(m)
    G = dense.matrix

    def numpy_pinv() -> float:
        x = np.linalg.pinv(G, rcond=1e-12, hermitian=True) @ gd
        return float(np.linalg.norm(G @ x - gd) / np.linalg.norm(gd))

    record("dense np.linalg.pinv", m, None, 0.0, numpy_pinv)
    record("dense pinv", m, None, 0.0, lambda: solve(dense, gd, method="pinv"))
    record("dense pinv", m, None, d, lambda: solve(dense, gd, method="pinv", damping=d))
    record("dense cholesky", m, None, d, lambda: solve(dense, gd, method="cholesky", damping=d))

    meta = machine_meta(**{
        "time": datetime.now(timezone.utc).strftime("%H:%M UTC"),
        "nproc": os.cpu_count(),
        "threads_requested": args.threads,
        "threads_env": {v: os.environ.get(v) for v in _THREAD_VARS},
        "blas_threads_reported": blas_threads(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "score_setup_s": setup_s,
        "goal": "natural direction at n=1e5, N=1e3 under 2 s",
    })
    threads = meta["blas_threads_reported"] or args.threads or "default"
    print(f"# {meta['date']}  cpu: {meta['cpu']}  nproc: {meta['nproc']}  BLAS threads: {threads}  "
          f"numpy {np.__version__}  scipy {scipy.__version__}")
    header = (f"{'case':<22} {'n':>7} {'N':>6} {'damping':>8} {'method':>9} {'time [s]':>9} {'runs':>4} "
              f"{'iters':>6} {'residual':>9} {'ok':>3}")
    print(header)
    print("-" * len(header))
    for r in rows:
        iters = "-" if r["iterations"] is None else str(r["iterations"])
        N_txt = "-" if r["N"] is None else str(r["N"])
        print(f"{r['case']:<22} {r['n']:>7} {N_txt:>6} {r['damping']:>8.0e} {r['method']:>9} {r['seconds']:>9.3f} "
              f"{r['runs']:>4} {iters:>6} {r['residual']:>9.1e} {'y' if r['converged'] else 'n':>3}")
    goal = [r for r in rows if r["case"].startswith("score") and r["converged"]]
    if goal:
        best = min(goal, key=lambda r: r["seconds"])
        verdict = "met" if best["seconds"] < 2.0 else "NOT met"
        print(f"goal (< 2 s at n={n}, N={N}): {verdict} — fastest {best['case']} (damping {best['damping']:g}) "
              f"{best['seconds']:.3f} s")
    write_results(args.out, meta, rows)


if __name__ == "__main__":
    main()
