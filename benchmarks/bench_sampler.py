"""Benchmark: sampling with scores accumulated, side by side with MushroomRL's GPOMDP (issue 3).

A random 50-state, 4-action MDP (Dirichlet(1) transition rows), tabular softmax policy, horizon 100. For each N
(episodes per batch) it times, best of ``--repeats`` after one warm-up:

* covariant, sampling only: ``FiniteModelSampler(model, horizon, kernel=...).sample(policy, θ, N, rng)`` with the
  numpy kernel (N paths stepped together) and with the numba kernel (compiled per-path loop; identical paths);
* covariant, sampling + GPOMDP (``*_gpomdp_sps``): the same plus the GPOMDP gradient of the finite-horizon
  objective with the per-time mean baseline and its standard errors — the gradient work of one GPOMDP iteration,
  equal to what this column measured before the one-pipeline refactor (``estimators.gpomdp(..., baseline="mean")``,
  no metric). It is ``estimators.reduce_steps(policy, θ, batch, Reduction(FiniteHorizon(T),
  EstimatorSettings(baseline="mean")), whole_batch=True)`` (reward-to-go, per-time baseline, score sums; it also
  sums each path's metric weights, O(N·T) additions) followed by the mean and the standard errors of the per-path
  contributions — what ``estimators.estimate`` does for the gradient;
* covariant, sampling + ``estimators.estimate`` (``*_estimate_sps``): the whole estimate the training loop makes
  from the batch, i.e. the above plus the per-step path metric (Σ_t F(o_t) over the batch) — new since the
  refactor (``estimate`` now always returns the metric too), so it has no counterpart in older results;
* MushroomRL 1.10, the peer: ``core.learn(n_episodes=N, n_episodes_per_fit=N)`` with its GPOMDP on its own
  ``FiniteMDP`` (sampling through its Core plus one fit), and ``core.evaluate`` alone — run by
  ``benchmarks/peers/mushroom_gpomdp.py`` in the peer's own environment (``benchmarks/peers/setup_mushroom.sh``).

Usage:
    bash benchmarks/peers/setup_mushroom.sh        # once: builds benchmarks/.venv-mushroom
    python benchmarks/bench_sampler.py [--episodes 100,1000] [--repeats 3] [--no-peer] [--out FILE]

Each batch is drawn from one ``numpy.random.Generator`` (seed 2 per N) that keeps advancing, so every timed call
samples fresh paths. Rows (JSON ``--out``): ``episodes``, ``steps`` and the env-steps per second of each column.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _common import machine_meta, write_results

from covariant import TabularSoftmaxPolicy, random_model
from covariant.estimators import (
    EstimatorSettings,
    GradientEstimate,
    Reduction,
    estimate,
    reduce_steps,
    standard_errors,
)
from covariant.objectives import FiniteHorizon
from covariant.samplers import FiniteModelSampler

HERE = Path(__file__).resolve().parent
PEER_PYTHON = HERE / ".venv-mushroom" / "bin" / "python"
PEER_SCRIPT = HERE / "peers" / "mushroom_gpomdp.py"


def best_rate(fn, steps: int, repeats: int) -> float:
    """Steps per second of the fastest of ``repeats`` timed calls, after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return steps / best


def gpomdp_gradient(policy, theta, batch, reduction: Reduction) -> GradientEstimate:
    """The GPOMDP gradient with its standard errors, as ``estimate`` computes it, without the metric."""
    sums, _ = reduce_steps(policy, theta, batch, reduction, whole_batch=True)
    per_path = sums.signal_scores
    values = sums.values
    return GradientEstimate(gradient=per_path.mean(axis=0), stderr=standard_errors(per_path), per_path=per_path,
                            value=float(values.mean()), value_stderr=float(standard_errors(values[:, None])[0]),
                            estimator="gpomdp", baseline="mean")


def run_peer(states: int, actions: int, horizon: int, episodes: int, repeats: int) -> dict | None:
    if not PEER_PYTHON.exists():
        return None
    cmd = [str(PEER_PYTHON), str(PEER_SCRIPT), "--states", str(states), "--actions", str(actions),
           "--horizon", str(horizon), "--episodes", str(episodes), "--seed", "0", "--repeats", str(repeats), "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"peer failed: {proc.stderr.strip().splitlines()[-1] if proc.stderr else proc.returncode}",
              file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--states", type=int, default=50)
    parser.add_argument("--actions", type=int, default=4)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--episodes", default="100,1000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--peer-repeats", type=int, default=None,
                        help="repeats for the peer (default --repeats; its GPOMDP fit is O(N²), so 1 helps at N=1000)")
    parser.add_argument("--no-peer", action="store_true")
    parser.add_argument("--out", default=str(HERE / "results" / "sampler.json"))
    args = parser.parse_args()

    model = random_model(args.states, args.actions, np.random.default_rng(0))
    policy = TabularSoftmaxPolicy(args.states, args.actions)
    theta = np.random.default_rng(1).standard_normal(policy.n_params)
    sampler = FiniteModelSampler(model, args.horizon, kernel="numpy")
    fast = FiniteModelSampler(model, args.horizon, kernel="numba")
    reduction = Reduction(FiniteHorizon(args.horizon), EstimatorSettings(estimator="gpomdp", baseline="mean"))
    assert reduction.per_time_baseline  # the old gpomdp(..., baseline="mean"): per-time mean of the reward-to-go
    rows = []
    header = (f"{'N':>6} {'numpy sample':>13} {'numba sample':>13} {'numpy+GPOMDP':>13} {'numba+GPOMDP':>13} "
              f"{'numpy+estim.':>13} {'numba+estim.':>13} "
              f"{'mushroom learn':>15} {'mushroom eval':>14} {'GPOMDP ratio':>13} {'sample ratio':>13}")
    print(f"env-steps per second, {args.states} states, {args.actions} actions, horizon {args.horizon}")
    print(header)
    for N in (int(x) for x in args.episodes.split(",")):
        rng = np.random.default_rng(2)
        steps = N * args.horizon

        def sample_only(kernel=sampler, N=N, rng=rng):
            return kernel.sample(policy, theta, N, rng)

        def sample_and_gpomdp(kernel=sampler, N=N, rng=rng):
            return gpomdp_gradient(policy, theta, kernel.sample(policy, theta, N, rng), reduction)

        def sample_and_estimate(kernel=sampler, N=N, rng=rng):
            return estimate(policy, theta, kernel.sample(policy, theta, N, rng), reduction)

        ours_sample = best_rate(sample_only, steps, args.repeats)
        numba_sample = best_rate(lambda: sample_only(fast), steps, args.repeats)
        ours_full = best_rate(sample_and_gpomdp, steps, args.repeats)
        numba_full = best_rate(lambda: sample_and_gpomdp(fast), steps, args.repeats)
        ours_est = best_rate(sample_and_estimate, steps, args.repeats)
        numba_est = best_rate(lambda: sample_and_estimate(fast), steps, args.repeats)
        peer = None if args.no_peer else run_peer(args.states, args.actions, args.horizon, N,
                                                 args.peer_repeats or args.repeats)
        row = {"episodes": N, "steps": steps, "numpy_sample_sps": ours_sample, "numba_sample_sps": numba_sample,
               "numpy_gpomdp_sps": ours_full, "numba_gpomdp_sps": numba_full, "numpy_estimate_sps": ours_est,
               "numba_estimate_sps": numba_est}
        if peer is not None:
            row.update(peer_learn_sps=peer["steps_per_second"], peer_eval_sps=peer.get("sampling_steps_per_second"),
                       ratio_gpomdp=max(ours_full, numba_full) / peer["steps_per_second"],
                       ratio_sample=(max(ours_sample, numba_sample) / peer["sampling_steps_per_second"]
                                     if peer.get("sampling_steps_per_second") else None),
                       peer_version=peer.get("version"))
        rows.append(row)

        def fmt(v, spec=",.0f"):
            return "-" if v is None else format(v, spec)
        print(f"{N:>6} {fmt(ours_sample):>13} {fmt(numba_sample):>13} {fmt(ours_full):>13} {fmt(numba_full):>13} "
              f"{fmt(ours_est):>13} {fmt(numba_est):>13} "
              f"{fmt(row.get('peer_learn_sps')):>15} {fmt(row.get('peer_eval_sps')):>14} "
              f"{fmt(row.get('ratio_gpomdp'), '.0f') + 'x':>13} {fmt(row.get('ratio_sample'), '.0f') + 'x':>13}")
    write_results(args.out, machine_meta(), rows)


if __name__ == "__main__":
    main()
