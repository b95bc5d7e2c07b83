"""How long ours' steps are against TRPO's on a MuJoCo task: the share of the damped metric a natural direction's
length has, and the sampled KL of the steps taken, with the step measured in G (the default) or in G + δI
(``--damped-length``, TRPO's step size).

For each measure it runs ``bench_deeprl.py``'s covariant-mlp MuJoCo recipe (the options given after ``--``, e.g.
``--network-dtype float32 --batch-steps 2048 --batch-end cut``) for ``--iterations`` updates from the same seed, and
records per update:

- ``share`` = dᵀGd / dᵀ(G + δI)d of the solved direction d = (G + δI)⁻¹g, δ the solve's damping: 1 when the damping
  does not shorten the direction, small when most of d lies where G is small against δ. A step of metric length ε
  in G has a KL of about ε²/2; measured in G + δI it has about share·ε²/2.
- the accepted step's sampled KL (``kl``, the per-step KL of the whole action distribution, ours' units) and its
  backtracks.

It prints and records their medians over stretches of ``--stretch`` updates. ``benchmarks/peers/sb3_trpo_kl.py``
records the same share and KL for sb3-contrib TRPO's own steps (RESULTS.md's ``trpo-steps``).

Usage:
    python benchmarks/bench_step_length.py --task Walker2d-v5 --iterations 80 -- --network-dtype float32 \
        --batch-steps 2048 --batch-end cut
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_deeprl  # noqa: E402
from _common import machine_meta, write_results  # noqa: E402

MEASURES = ("G", "G + δI")


def measured_run(seed: int, iterations: int, options: dict[str, Any]) -> list[dict[str, float]]:
    """``iterations`` updates of ``train(**options)`` from ``seed``, with each update's share, KL and backtracks."""
    import dataclasses

    from covariant.problems import build_run
    from covariant.training import settings_from, train

    settings = settings_from({**options, "iterations": iterations, "seed": seed})
    parts = build_run(settings)
    update = parts.update
    rows: list[dict[str, float]] = []

    def measured(evidence: Any) -> Any:
        out = update(evidence)
        step, solved = out[0], out[1]
        d = solved.x  # the natural direction the step was taken along
        plain = evidence.metric.quadratic(d)
        damped = plain + float(getattr(solved, "damping", 0.0)) * float(d @ d)
        rows.append({"share": plain / damped if damped > 0 else float("nan"),
                     "kl": float(out[2]) if step.accepted else float("nan"), "backtracks": float(step.backtracks),
                     "accepted": float(step.accepted)})
        return out

    train(settings, parts=dataclasses.replace(parts, update=measured))
    return rows


def stretches(rows: list[dict[str, float]], size: int) -> list[dict[str, Any]]:
    """Medians of each stretch of ``size`` updates (the KL over accepted steps only)."""
    out = []
    for lo in range(0, len(rows), size):
        part = rows[lo:lo + size]
        kls = [r["kl"] for r in part if r["accepted"]]
        out.append({"updates": f"{lo}–{lo + len(part) - 1}",
                    "share_median": statistics.median(r["share"] for r in part),
                    "kl_median": statistics.median(kls) if kls else None,
                    "backtracks_mean": statistics.fmean(r["backtracks"] for r in part),
                    "accepted": int(sum(r["accepted"] for r in part))})
    return out


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    passed = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="Walker2d-v5", choices=[t for t, s in bench_deeprl.TASKS.items()
                                                                 if s.trpo_region])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=80)
    ap.add_argument("--stretch", type=int, default=20)
    ap.add_argument("--out", default=str(HERE / "results" / "step_length.json"))
    args = ap.parse_args(own)
    rows = []
    for damped in (False, True):
        deeprl_args = bench_deeprl.parser().parse_args(passed + (["--damped-length"] if damped else []))
        options = bench_deeprl.ours_settings("covariant-mlp", args.task, deeprl_args)
        per_update = measured_run(args.seed, args.iterations, options)
        measure = MEASURES[damped]
        for stretch in stretches(per_update, args.stretch):
            rows.append({"task": args.task, "measure": measure, **stretch})
            kl = "none accepted" if stretch["kl_median"] is None else f"{stretch['kl_median']:.4f}"
            print(f"{args.task}, step measured in {measure}, updates {stretch['updates']}: share "
                  f"{stretch['share_median']:.3f}, KL {kl}, backtracks {stretch['backtracks_mean']:.2f}", flush=True)
    write_results(args.out, machine_meta(task=args.task, seed=args.seed, iterations=args.iterations,
                                         stretch=args.stretch, options=passed), rows)


if __name__ == "__main__":
    main()
