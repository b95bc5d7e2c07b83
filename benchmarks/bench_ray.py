"""Benchmark: paths per second of the Ray sampler backend with 1 and 2 workers against the local backend (issue 7).

A random 50-state, 4-action MDP (Dirichlet(1) rows), tabular softmax policy, long paths (horizon 2000, as for the
average objective), one batch of ``--episodes`` paths per timed call, all from the same ``StreamKey`` so every
backend returns the identical batch (checked). Repeats are interleaved (local, ray-1, ray-2, local, …) so that
the load of a shared machine hits every column alike. Reported per column: the fastest of ``--repeats`` calls
(the least disturbed by other processes; the speed-ups use it) and the median.

Also measured, for the projection in docs/distributed.md:

* the fixed cost of one distributed iteration — broadcast of π(a|o), one task per worker, gather — as the time
  of a one-step, two-path batch;
* the bytes a worker returns per sampled step (``FiniteModelSampler.sample_packed``: narrow integers, no
  rewards), and the driver's cost to assemble a batch (per step: ``StepBatch.concatenate`` of ``unpack``);
* the statistics gather (``RaySampler.sample_sums(policy, θ, N, key, reduction)``): workers reduce their paths
  to the per-path sums (:class:`~covariant.batch.PathSums`) of the reduction that eNAC training with the
  Algorithm-1 metric gathers (``REDUCTION``: average objective, GPOMDP with the constant mean baseline,
  Algorithm 1, eNAC's critic sums) and return only those, against the same computation in this process
  (``local statistics`` = ``FiniteModelSampler.sample_sums``, the baseline of those rows). Since the one-pipeline
  refactor these sums carry the gradient's and the metric's terms too (Σ_t β-trace ψ_t, Σ_t ψ_t, Σ_t √w_t ψ_t,
  eNAC's Σ_t ψ_t and return, lengths); before it they were only Σ_t ψ_t, the return, o_0 and the length, so the
  statistics rows now measure more work per path than older results;
* a control, ``2 processes``: the batch's two halves sampled by two plain worker processes that return nothing
  (``concurrent.futures``, no Ray, no gather) — the parallel speed-up the machine actually offers at that moment,
  which on a shared machine can be far below 2.

Last, unless ``--train-iterations 0``: seconds per iteration of end-to-end training with the *default* gather
(``auto``, which sends per-path statistics here), local against Ray with 1 and 2 workers, for two configurations:

* ``default`` — ``covariant.training.train(model=…, horizon=…, episodes=…, kernel=…, no_exact=True)``, nothing
  else: the natural gradient with the per-step metric, GPOMDP with the mean baseline (one number for the average
  reward), the backtracking step, whose checks run on the paths the workers kept;
* ``enac`` — the same with ``method="enac", metric="algorithm1", step="metric-length:0.05"`` (the older rows).

Each training runs ``--train-iterations`` iterations; its figure is the median of the records'
``wall_time_iteration``. The three backends are run in turn, ``--train-repeats`` times (local, ray-1, ray-2,
local, …); a row gives the median and best over repeats and the range of the per-repeat ratios local / backend.
Every run's θ is checked bit-identical to the local one. The model goes in as a temporary JSON file.

The record (``--out``; ``benchmarks/results/ray.json`` for RESULTS.md's "ray-train" table) has the training rows;
the sampling measurements above, the 2-process control and the load average before and after are in its meta.

Usage:
    python benchmarks/bench_ray.py [--episodes 1000] [--horizon 2000] [--repeats 7] [--kernel numba]
        [--train-iterations 3] [--train-repeats 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import ray
from _common import machine_meta, write_results

from covariant import TabularSoftmaxPolicy, random_model
from covariant.batch import PathSums, StepBatch
from covariant.estimators import EstimatorSettings, Reduction
from covariant.objectives import AverageReward
from covariant.samplers import FiniteModelSampler, StreamKey
from covariant.samplers.distributed import RaySampler
from covariant.training import train

HERE = Path(__file__).resolve().parent

REDUCTION = Reduction(AverageReward(), EstimatorSettings(estimator="gpomdp", baseline="mean", metric="algorithm1"),
                      critic="enac")
"""What ``train(method="enac", metric="algorithm1", objective="average", gather="statistics")`` gathers per path."""


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


_LOCAL = {}


def _half(args):
    """Control worker: sample one range of the batch in a plain process and return only its step count."""
    states, actions, kernel, first, count, horizon = args
    if "sampler" not in _LOCAL:
        model = random_model(states, actions, np.random.default_rng(0))
        _LOCAL["sampler"] = FiniteModelSampler(model, horizon, kernel=kernel)
        _LOCAL["policy"] = TabularSoftmaxPolicy(states, actions)
        _LOCAL["theta"] = np.random.default_rng(1).standard_normal(states * actions)
    batch = _LOCAL["sampler"].sample(_LOCAL["policy"], _LOCAL["theta"], count, StreamKey.for_iteration(0, 0),
                                     first_path=first)
    return batch.n_steps


def same_sums(a: PathSums, b: PathSums) -> bool:
    """Whether two PathSums hold bit-identical arrays."""
    names = [n for n in PathSums.__dataclass_fields__ if n != "summary"]
    return all((getattr(a, n) is None) == (getattr(b, n) is None)
               and (getattr(a, n) is None or getattr(a, n).tobytes() == getattr(b, n).tobytes()) for n in names)


TRAIN_CONFIGS = {
    "default": {},
    "enac": {"method": "enac", "metric": "algorithm1", "step": "metric-length:0.05"},
}
"""The end-to-end configurations: the defaults of ``covariant train MODEL``, and eNAC (module docstring)."""

TRAIN_BACKENDS = (("local", None), ("ray-1", 1), ("ray-2", 2))


def train_timings(model, args) -> list[dict]:
    """Seconds per iteration of training with the default gather, per configuration and backend (module
    docstring): rows with the median and best over repeats and the per-repeat ratios local / backend."""
    from covariant.loop import resolve_gather
    from covariant.problems import build_run
    from covariant.training import settings_from

    rows = []
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "random.json"
        path.write_text(json.dumps(model.to_mapping()))
        for config, extra in TRAIN_CONFIGS.items():
            base = {"model": str(path), "horizon": args.horizon, "episodes": args.episodes,
                    "iterations": args.train_iterations, "seed": 0, "kernel": args.kernel, "no_exact": True, **extra}
            parts = build_run(settings_from(base))
            gather = resolve_gather("auto", parts.source.reduction, parts.policy, args.episodes)
            parts.close()
            train(**{**base, "iterations": 1}, backend="ray", workers=2)  # workers up, kernels compiled
            seconds: dict[str, list[float]] = {name: [] for name, _ in TRAIN_BACKENDS}
            reference = None
            for _ in range(args.train_repeats):
                for name, workers in TRAIN_BACKENDS:
                    backend = {} if workers is None else {"backend": "ray", "workers": workers}
                    result = train(**base, **backend)
                    reference = result.theta if reference is None else reference
                    assert result.theta.tobytes() == reference.tobytes(), f"{config} {name}: θ differs from local"
                    seconds[name].append(float(np.median([h["wall_time_iteration"] for h in result.history])))
            for name, _ in TRAIN_BACKENDS:
                ratios = [a / b for a, b in zip(seconds["local"], seconds[name])]
                row = {"config": config, "backend": name, "gather": gather,
                       "median_s": statistics.median(seconds[name]), "best_s": min(seconds[name]),
                       "speedup_median": statistics.median(seconds["local"]) / statistics.median(seconds[name]),
                       "ratio_min": min(ratios), "ratio_max": max(ratios), "all_s": seconds[name]}
                rows.append(row)
                print(f"train {config:>7} {name:>5} ({gather}): median {row['median_s']:.3f} s/iteration, "
                      f"best {row['best_s']:.3f}; local/this ×{row['speedup_median']:.2f} "
                      f"(per repeat ×{row['ratio_min']:.2f}–{row['ratio_max']:.2f})", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--states", type=int, default=50)
    parser.add_argument("--actions", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--kernel", choices=("numpy", "numba"), default="numba")
    parser.add_argument("--train-iterations", type=int, default=3,
                        help="iterations of each end-to-end training timing (0: skip)")
    parser.add_argument("--train-repeats", type=int, default=3,
                        help="interleaved repeats of the end-to-end timings (local, ray-1, ray-2, local, …)")
    parser.add_argument("--out", default=str(HERE / "results" / "ray.json"))
    args = parser.parse_args()

    model = random_model(args.states, args.actions, np.random.default_rng(0))
    policy = TabularSoftmaxPolicy(args.states, args.actions)
    theta = np.random.default_rng(1).standard_normal(policy.n_params)
    N, T = args.episodes, args.horizon
    key = StreamKey.for_iteration(0, 0)

    load_before = os.getloadavg()
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    init_s = time.perf_counter() - t0
    local = FiniteModelSampler(model, T, kernel=args.kernel)
    remote = {w: RaySampler(FiniteModelSampler(model, T, kernel=args.kernel), workers=w) for w in (1, 2)}
    reference = local.sample(policy, theta, N, key)
    for w, sampler in remote.items():  # warm-up (workers start, numba loads its cache) and the identity check
        batch = sampler.sample(policy, theta, N, key)
        assert all(np.array_equal(getattr(batch, f), getattr(reference, f))
                   for f in ("states", "observations", "actions", "rewards", "lengths", "terminated")), \
            f"ray-{w} differs"

    pool = ProcessPoolExecutor(2)
    halves = [(args.states, args.actions, args.kernel, a, b - a, T) for a, b in ((0, N // 2), (N // 2, N))]
    list(pool.map(_half, halves))  # warm-up

    def local_stats():
        return local.sample_sums(policy, theta, N, key, REDUCTION)

    reference_stats = local_stats()
    for w, sampler in remote.items():  # warm-up of the statistics tasks and their identity check
        stats = sampler.sample_sums(policy, theta, N, key, REDUCTION)
        assert same_sums(stats, reference_stats), f"ray-{w} statistics differ"

    times: dict[str, list[float]] = {"local": [], "ray-1": [], "ray-2": [], "2 processes": [],
                                     "local statistics": [], "ray-1 statistics": [], "ray-2 statistics": []}
    for _ in range(args.repeats):
        times["local"].append(timed(lambda: local.sample(policy, theta, N, key)))
        for w, sampler in remote.items():
            times[f"ray-{w}"].append(timed(lambda s=sampler: s.sample(policy, theta, N, key)))
        times["2 processes"].append(timed(lambda: list(pool.map(_half, halves))))
        times["local statistics"].append(timed(local_stats))
        for w, sampler in remote.items():
            times[f"ray-{w} statistics"].append(timed(lambda s=sampler: s.sample_sums(policy, theta, N, key,
                                                                                       REDUCTION)))
    pool.shutdown()
    median = {k: statistics.median(v) for k, v in times.items()}
    best = {k: min(v) for k, v in times.items()}

    # A one-step, two-path batch: the horizon is the sampler's, so these are samplers of their own (warmed up).
    tiny = {w: RaySampler(FiniteModelSampler(model, 1, kernel=args.kernel), workers=w) for w in (1, 2)}
    for s in tiny.values():
        s.sample(policy, theta, 2, key)
    overhead = {w: statistics.median(timed(lambda s=s: s.sample(policy, theta, 2, key)) for _ in range(20))
                for w, s in tiny.items()}
    part = local.sample_packed(policy, theta, N, key)  # what one worker returns for the whole batch
    sent = sum(part[k].nbytes for k in ("states", "observations", "actions", "lengths", "terminated"))
    assemble_s = statistics.median(timed(lambda: StepBatch.concatenate([local.unpack(part)])) for _ in range(5))
    local_bytes = sum(getattr(reference, f).nbytes for f in ("states", "observations", "actions", "rewards"))

    rows = []
    for name, t in best.items():
        base = "local statistics" if name.endswith("statistics") else "local"
        rows.append({"backend": name, "best_s": t, "median_s": median[name], "paths_per_s": N / t,
                     "steps_per_s": N * T / t, "speedup_vs_local": best[base] / t, "baseline": base,
                     "median_speedup_vs_local": median[base] / median[name], "all_s": times[name]})
        print(f"{name:>16}: {N / t:8.1f} paths/s  {N * T / t / 1e6:6.2f} Msteps/s  ×{best[base] / t:.2f} vs {base} "
              f"(best of {args.repeats}: {t:.3f} s; median {median[name]:.3f} s, "
              f"×{median[base] / median[name]:.2f})")
    extra = {"ray_init_s": init_s, "fixed_cost_per_iteration_s": {f"ray-{w}": v for w, v in overhead.items()},
             "bytes_returned_per_step": sent / (N * T), "local_batch_bytes_per_step": local_bytes / (N * T),
             "driver_assembly_s_per_step": assemble_s / (N * T)}
    print(f"ray.init {init_s:.2f} s; fixed cost per iteration: "
          + ", ".join(f"{w} worker(s) {v * 1e3:.1f} ms" for w, v in overhead.items())
          + f"; returned {sent / (N * T):.2f} B/step (local batch {local_bytes / (N * T):.0f} B/step); "
          f"driver assembly {assemble_s / (N * T) * 1e9:.1f} ns/step")
    training = train_timings(model, args) if args.train_iterations > 0 else []
    write_results(args.out, machine_meta(ray=ray.__version__, states=args.states, actions=args.actions,
                                         episodes=N, horizon=T, repeats=args.repeats, kernel=args.kernel,
                                         train_iterations=args.train_iterations, train_repeats=args.train_repeats,
                                         load_average_before_1_5_15=load_before,
                                         load_average_1_5_15=os.getloadavg(), sampling=rows, **extra), training)
    ray.shutdown()


if __name__ == "__main__":
    main()
