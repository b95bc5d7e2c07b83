"""Benchmark: what ``--policy-inputs normalised`` adds to each metric product of a 64-64 tanh Gaussian policy.

With normalised inputs every CG product is AᵀGAv (:class:`covariant.metric.PulledBackMetric` over
:class:`covariant.policies.neural.FirstLayerCoordinates`) in place of Gv: two O(n) maps of the first layer around the
same Gauss–Newton product. This times both through ``Metric.matvec`` (numpy in and out, as CG calls them) on the
MuJoCo tasks' network sizes, a batch of --steps rows, float64, in alternation on the same v (plain, then pulled back;
the order swapped every repetition), and reports the median per product and the ratio pulled back / plain per
repetition (median and range over --repeats). Writes benchmarks/results/pulled_back.json.

    python benchmarks/bench_pulled_back.py [--threads 1] [--steps 2000] [--repeats 7] [--products 20]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_meta, write_results  # noqa: E402

from covariant.metric import PulledBackMetric  # noqa: E402
from covariant.policies.neural import make_mlp_policy  # noqa: E402

CASES = {"Hopper-v5": (11, 3), "Walker2d-v5": (17, 6), "HalfCheetah-v5": (17, 6), "Swimmer-v5": (8, 2)}
"""Observation entries and action dimensions of the MuJoCo tasks (bench_deeprl.py's network on each)."""


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--steps", type=int, default=2000, help="batch rows (TRPO's rollout)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--products", type=int, default=20, help="products per method per repetition")
    p.add_argument("--out", default="benchmarks/results/pulled_back.json")
    return p.parse_args(argv)


def _per_product(metric: object, v: np.ndarray, count: int) -> float:
    t0 = time.perf_counter()
    for _ in range(count):
        metric.matvec(v)  # type: ignore[attr-defined]
    return (time.perf_counter() - t0) / count


def bench_case(task: str, args: argparse.Namespace, rng: np.random.Generator) -> dict:
    k, d = CASES[task]
    policy, theta = make_mlp_policy(k, False, d, (64, 64), "tanh", seed=0)
    rows = rng.standard_normal((args.steps, k)) * rng.uniform(0.05, 5.0, k) + rng.standard_normal(k)
    plain = policy.fisher_metric(theta, rows, np.full(args.steps, 1.0 / args.steps))
    pulled = PulledBackMetric(plain, policy.input_coordinates(rows.mean(axis=0), rows.std(axis=0)))
    v = rng.standard_normal(policy.n_params)
    plain.matvec(v), pulled.matvec(v)  # warm up
    times: dict[str, list[float]] = {"plain": [], "pulled back": []}
    ratios = []
    for r in range(args.repeats):
        v = rng.standard_normal(policy.n_params)
        order = ("plain", "pulled back") if r % 2 == 0 else ("pulled back", "plain")
        got = {name: _per_product(plain if name == "plain" else pulled, v, args.products) for name in order}
        for name, t in got.items():
            times[name].append(t)
        ratios.append(got["pulled back"] / got["plain"])
    return {"task": task, "obs_dim": k, "action_dim": d, "n_params": policy.n_params, "steps": args.steps,
            "threads": torch.get_num_threads(),
            "plain_ms_median": 1e3 * statistics.median(times["plain"]),
            "pulled_back_ms_median": 1e3 * statistics.median(times["pulled back"]),
            "ratio_median": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios)}


def main(argv: list[str]) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    rows = []
    for task in CASES:
        row = bench_case(task, args, rng)
        rows.append(row)
        print(f"{task:15s} n={row['n_params']}: plain {row['plain_ms_median']:.2f} ms, pulled back "
              f"{row['pulled_back_ms_median']:.2f} ms, ratio {row['ratio_median']:.3f} "
              f"({row['ratio_min']:.3f}-{row['ratio_max']:.3f})")
    write_results(args.out, machine_meta(torch=torch.__version__, threads=args.threads, repeats=args.repeats,
                                         products=args.products), rows)


if __name__ == "__main__":
    main(sys.argv[1:])
