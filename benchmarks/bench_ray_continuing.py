"""Benchmark: batches whose episodes run on into the next (``batch-end continue``) sampled on Ray workers against
the local sampler (issue 12's Ray item, for TRPO-style rollouts).

The pipeline's own policy for ``--env`` and each ``--policy`` at its initial θ (``covariant.training.train(...,
iterations=0)``: ``linear`` a linear Gaussian policy, ``mlp:64,64`` the 64-64 tanh network) steps ``--copies`` copies
for ``--steps-per-copy`` steps per batch (``VectorEnvSampler.sample_continuing``), each copy's episode running on from
the batch before. Backends: ``local`` (the sampler in this process), ``ray-1`` and ``ray-2`` (``RaySampler`` with 1
or 2 workers on a local ``ray.init(num_cpus=2)``, each worker keeping its share of the copies' environments between
batches). Every backend runs its own episodes from the same keyed streams, batch k on ``StreamKey.for_iteration(seed,
k)``; ``identical`` says whether every batch of a backend was local's to the bit, as it must be: no copy's draw
depends on how many copies' rows are computed together (a network's rows are each its own product,
``MLP.array_forward``; until 2026-12-25 a Gaussian network's one-row products rounded unlike its two-row ones, and
its batches on one copy per worker parted from the local ones). After one
untimed batch (environments made, workers started), each round times one batch of every backend, the order rotated
from round to round so that the load of a shared machine hits every column alike. Reported per backend: the median
and best seconds per batch, the env-steps per second of the median, and the range over rounds of local's time over
the backend's in that round.

Usage:
    python benchmarks/bench_ray_continuing.py [--env Swimmer-v5] [--policy linear mlp:64,64] [--copies 2 8]
        [--steps-per-copy 1024] [--rounds 7] [--out benchmarks/results/ray_continuing.json]

Every combination of ``--policy`` and ``--copies`` is measured in turn, in one Ray session.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import ray
from _common import machine_meta, write_results

from covariant.samplers import StreamKey
from covariant.samplers.distributed import RaySampler
from covariant.samplers.gym import ContinuedBatch

FIELDS = ("observations", "actions", "rewards", "lengths", "terminated", "final_observations")


def differences(a: ContinuedBatch, b: ContinuedBatch) -> list[str]:
    """The fields in which two continued batches differ (to the bit)."""
    return [f for f in FIELDS if getattr(a.batch, f).tobytes() != getattr(b.batch, f).tobytes()] + [
        f for f in ("episode_returns", "episode_lengths", "episode_steps", "episode_copies")
        if getattr(a, f).tobytes() != getattr(b, f).tobytes()]


def measure(args: argparse.Namespace, policy_spec: str, copies: int) -> list[dict[str, Any]]:
    """The rows of one policy and number of copies (module docstring)."""
    from covariant.training import train

    parts = train(env=args.env, policy=policy_spec, seed=args.seed, num_envs=copies, iterations=0).parts
    local, policy, theta = parts.source.sampler, parts.policy, parts.theta0
    # the same environment, features and horizon, with environments of their own
    backends = {"local": local, "ray-1": RaySampler(local.share(copies), workers=1),
                "ray-2": RaySampler(local.share(copies), workers=2)}
    names = list(backends)
    try:
        first = {n: s.sample_continuing(policy, theta, args.steps_per_copy, StreamKey.for_iteration(args.seed, 0))
                 for n, s in backends.items()}
        parted = {n: sorted(differences(first["local"], b)) for n, b in first.items()}
        times: dict[str, list[float]] = {n: [] for n in names}
        for r in range(args.rounds):
            key = StreamKey.for_iteration(args.seed, r + 1)
            order = names[r % len(names):] + names[:r % len(names)]
            got = {}
            for n in order:
                t0 = time.perf_counter()
                got[n] = backends[n].sample_continuing(policy, theta, args.steps_per_copy, key)
                times[n].append(time.perf_counter() - t0)
            for n, b in got.items():
                parted[n] = sorted(set(parted[n]) | set(differences(got["local"], b)))
    finally:
        for s in backends.values():
            s.close()
    steps = copies * args.steps_per_copy
    rows = []
    for n in names:
        ratios = [a / b for a, b in zip(times["local"], times[n])]
        median = statistics.median(times[n])
        rows.append({"backend": n, "workers": 0 if n == "local" else int(n.split("-")[1]), "env": args.env,
                     "policy": policy_spec, "copies": copies, "identical": not parted[n], "differs_in": parted[n],
                     "steps_per_batch": steps, "median_s": median, "best_s": min(times[n]),
                     "steps_per_s": steps / median, "local_over_this_median": statistics.median(ratios),
                     "local_over_this_min": min(ratios), "local_over_this_max": max(ratios), "times": times[n]})
        print(f"{policy_spec:10s} {copies:2d} copies {n:6s} median {median * 1e3:7.1f} ms  best "
              f"{min(times[n]) * 1e3:7.1f} ms  {steps / median:8.0f} env-steps/s  local/this "
              f"{statistics.median(ratios):.2f}× ({min(ratios):.2f}–{max(ratios):.2f})  identical to local: "
              f"{not parted[n]}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Swimmer-v5")
    ap.add_argument("--policy", nargs="+", default=["linear", "mlp:64,64"],
                    help="the pipeline's policy specs: linear or mlp:H1,H2,...")
    ap.add_argument("--copies", type=int, nargs="+", default=[2, 8])
    ap.add_argument("--steps-per-copy", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    load_before = [round(x, 2) for x in os.getloadavg()]
    try:
        rows = [row for spec in args.policy for copies in args.copies for row in measure(args, spec, copies)]
    finally:
        ray.shutdown()
    if args.out:
        write_results(args.out, machine_meta(env=args.env, steps_per_copy=args.steps_per_copy, rounds=args.rounds,
                                             load_before=load_before,
                                             load_after=[round(x, 2) for x in os.getloadavg()]), rows)


if __name__ == "__main__":
    main()
