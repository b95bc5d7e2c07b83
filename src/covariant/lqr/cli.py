"""``covariant reproduce lqr``: the command-line side of Kakade's LQR experiment (options and rendering)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

__all__ = ["add_lqr_reproduce_options", "run_reproduce_lqr"]


def add_lqr_reproduce_options(parser: argparse.ArgumentParser) -> None:
    """Options of ``reproduce lqr`` beyond the shared ``--iterations``, ``--step`` and ``--metric-length``."""
    g = parser.add_argument_group("lqr")
    g.add_argument("--sampled-iterations", type=int, default=None,
                   help="lqr: steps of each sampled run (default 600; 0 skips the sampled runs)")
    g.add_argument("--episodes", type=int, default=None, help="lqr: episodes per sampled step (default 50)")
    g.add_argument("--seed", type=int, default=None, help="lqr: seed of the sampled runs (default 0)")


def run_reproduce_lqr(args: argparse.Namespace, console: Console) -> int:
    """Run the experiment with a progress bar, write ``lqr.png`` and ``summary.json``, print the table."""
    from covariant.experiments.lqr import LQRExperimentConfig, n_runs, run_lqr_experiment, write_lqr_experiment

    overrides: dict[str, Any] = {}
    for arg, key in (("iterations", "iterations"), ("step", "constant_step"), ("metric_length", "metric_length"),
                     ("sampled_iterations", "sampled_iterations"), ("episodes", "episodes"), ("seed", "seed")):
        value = getattr(args, arg, None)
        if value is not None:
            overrides[key] = value
    config = LQRExperimentConfig(**overrides)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True, disable=args.json) as progress:
        task = progress.add_task("LQR runs", total=n_runs(config))
        result = run_lqr_experiment(config, on_run=lambda done: progress.update(task, completed=done))
    paths = write_lqr_experiment(result, args.out)
    summary = result.summary()
    if args.json:
        console.file.write(json.dumps(summary) + "\n")
        return 0
    level = f"{100 * config.level:g} %"
    table = Table(title=f"Kakade's LQR (T = {config.horizon}, optimal cost {result.optimal_cost:g}): iterations "
                  f"to within {level} of the optimum")
    for col in ("method", "mode", "rule", "size", "(s₁, s₂)", f"→{level}", "→22", "final cost", "gap"):
        table.add_column(col, justify="right")
    key = f"iterations_to_{config.level:g}"

    def it(row: dict[str, Any], name: str) -> str:
        if row[name] is not None:
            return str(row[name])
        return f"diverged@{row['diverged_at']}" if row["diverged_at"] is not None else "never"

    for row in summary["runs"]:
        cost = "—" if row["final_cost"] is None else f"{row['final_cost']:.4f}"
        gap = "—" if row["controller_gap"] is None else f"{row['controller_gap']:.1e}"
        table.add_row(row["method"], row["mode"], row["step_rule"], f"{row['step_size']:g}",
                      f"({row['scaling'][0]:g}, {row['scaling'][1]:g})", it(row, key), it(row, "iterations_to_22"),
                      cost, gap)
    console.print(table)
    console.print("gap: largest difference of (θ₁s₁, θ₂s₂) from the (1, 1) run of the same kind, up to the "
                  "iteration where that run reaches the target.")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
