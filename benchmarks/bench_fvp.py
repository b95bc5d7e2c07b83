"""Benchmark: Fisher-vector products of a 64-64 tanh policy network against the double-backprop KL-Hessian product.

Goal (issue 12): our product ≤ 0.5× the time of the KL-Hessian product of TRPO implementations, on the same network
and batch, with the same torch threads.

For each case (a categorical head on CartPole's 4 features with 2 actions, a Gaussian head on Pendulum's 3 features
with 1 action dimension; batches of --steps rows, float64 and float32) this times, per product v ↦ Gv at a fixed θ:

* ``gauss-newton`` — :class:`covariant.policies.neural.GaussNewtonMetric` on the MLP (Jᵀ F_h J v, layer by layer);
* ``gauss-newton (torch.func)`` — the same product for an equal ``torch.nn.Sequential``, through torch.func.jvp/vjp
  (what any user module gets);
* ``path metric`` — :class:`covariant.policies.neural.PathMetric` (Algorithm 1's c·Zᵀ(Zv)/N), paths of --length steps;
* ``double backprop`` — :func:`covariant.policies.neural.kl_hessian_operator`: the KL gradient kept with its graph
  once, then one backward pass per product (sb3-contrib TRPO's ``hessian_vector_product``).

The products are tensors in and out (numpy conversion left out for both sides). Each repetition times --products
products of each method in alternation (ours, then the reference, on the same v), and reports the median per product;
the ratio ours / reference is taken per repetition and its range over --repeats repetitions is printed. The one-off
setup of each (our forward pass with its stored activations; the reference's first gradient with its graph) is timed
too. Writes benchmarks/results/fvp.json.

    python benchmarks/bench_fvp.py [--threads 1] [--steps 2048 8192] [--repeats 7] [--products 20]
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

from covariant.policies.neural import (TorchPolicy, kl_hessian_operator,  # noqa: E402
                                       make_mlp_policy)


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads for every method (default 1)")
    p.add_argument("--steps", type=int, nargs="+", default=[2048, 8192], help="batch rows")
    p.add_argument("--length", type=int, default=200, help="path length for the path metric")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--products", type=int, default=20, help="products per method per repetition")
    p.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    p.add_argument("--out", default="benchmarks/results/fvp.json")
    return p.parse_args(argv)


def _per_product(fn, v: torch.Tensor, count: int) -> float:
    times = []
    for _ in range(count):
        t0 = time.perf_counter()
        fn(v)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _sequential_like(policy: TorchPolicy) -> TorchPolicy:
    """The same network as a plain torch.nn.Sequential (parameter order and values equal)."""
    layers: list[torch.nn.Module] = []
    for i, layer in enumerate(policy.module.layers):
        layers.append(torch.nn.Linear(layer.in_features, layer.out_features))
        if i + 1 < len(policy.module.layers):
            layers.append(torch.nn.Tanh())
    return TorchPolicy(torch.nn.Sequential(*layers), policy.head, policy.n_features, policy.dtype)


def bench_case(head: str, steps: int, dtype: str, args: argparse.Namespace, rng: np.random.Generator) -> dict:
    k, n_act = (4, 2) if head == "categorical" else (3, 1)
    policy, theta = make_mlp_policy(k, head == "categorical", n_act, (64, 64), "tanh", seed=0, dtype=dtype)
    seq = _sequential_like(policy)
    theta = theta + 0.05 * rng.standard_normal(theta.size)
    T = args.length
    N = max(1, steps // T)
    x = rng.standard_normal((N, T, k))
    a = policy.actions_from_uniforms(theta, x, rng.random((N, T, policy.uniforms_per_step)))
    rows, w = x.reshape(-1, k), np.full(N * T, 1.0 / N)
    tdt = policy._torch_dtype

    t0 = time.perf_counter()
    G = policy.fisher_metric(theta, rows, w)
    setup_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    hvp_np = kl_hessian_operator(policy, theta, rows, w)
    setup_ref = time.perf_counter() - t0
    G_seq = seq.fisher_metric(theta, rows, w)
    P = policy.path_metric(theta, x, a, np.full((N, T), 1.0))

    # tensors in and out for every method (the reference's numpy round trip is left out too)
    ref_state: dict = {}

    def reference(v: torch.Tensor) -> torch.Tensor:
        return ref_state["op"](v)

    var = policy._theta(theta).clone().requires_grad_(True)
    rows_t, w_t = policy._rows(rows)[0], policy._tensor(w)
    with torch.no_grad():
        h0 = policy.head_params(var.detach(), rows_t)
    kl = (w_t * policy.head.kl(h0, policy.head_params(var, rows_t))).sum()
    (g,) = torch.autograd.grad(kl, var, create_graph=True)
    ref_state["op"] = lambda v: torch.autograd.grad(g @ v, var, retain_graph=True)[0]
    ours = {"gauss-newton": G._product, "gauss-newton (torch.func)": G_seq._product, "path metric": P._product}
    v = torch.as_tensor(rng.standard_normal(policy.n_params)).to(tdt)
    err = float((G._product(v) - reference(v)).abs().max() / reference(v).abs().max())
    assert abs(float(hvp_np(v.double().numpy())[0]) - float(reference(v)[0])) <= 1e-6 * float(reference(v).abs().max())
    for fn in (*ours.values(), reference):  # warm up
        fn(v)
    samples: dict[str, list[float]] = {name: [] for name in (*ours, "double backprop")}
    ratios: dict[str, list[float]] = {name: [] for name in ours}
    for _ in range(args.repeats):
        v = torch.as_tensor(rng.standard_normal(policy.n_params)).to(tdt)
        ref_time = None
        for name, fn in ours.items():  # alternate: ours, then the reference, on the same v
            t_ours = _per_product(fn, v, args.products)
            t_ref = _per_product(reference, v, args.products)
            samples[name].append(t_ours)
            samples["double backprop"].append(t_ref)
            ratios[name].append(t_ours / t_ref)
            ref_time = t_ref
        assert ref_time is not None
    row = {"head": head, "steps": N * T, "paths": N, "dtype": dtype, "n_params": policy.n_params,
           "threads": torch.get_num_threads(), "relative_difference_gn_vs_double_backprop": err,
           "setup_ours_s": setup_ours, "setup_double_backprop_s": setup_ref,
           "median_ms": {name: 1e3 * statistics.median(s) for name, s in samples.items()},
           "ratio_median": {name: statistics.median(r) for name, r in ratios.items()},
           "ratio_range": {name: [min(r), max(r)] for name, r in ratios.items()}}
    return row


def main(argv: list[str]) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    rows = []
    for head in ("categorical", "gaussian"):
        for dtype in args.dtypes:
            for steps in args.steps:
                row = bench_case(head, steps, dtype, args, rng)
                rows.append(row)
                ms, rr = row["median_ms"], row["ratio_range"]
                print(f"{head:11s} {dtype} {row['steps']:6d} rows, n={row['n_params']}: double backprop "
                      f"{ms['double backprop']:.2f} ms; " + "; ".join(
                          f"{name} {ms[name]:.2f} ms (ratio {row['ratio_median'][name]:.2f}, "
                          f"{rr[name][0]:.2f}-{rr[name][1]:.2f})" for name in row["ratio_median"]))
    write_results(args.out, machine_meta(torch=torch.__version__, threads=args.threads, repeats=args.repeats,
                                         products=args.products), rows)


if __name__ == "__main__":
    main(sys.argv[1:])
