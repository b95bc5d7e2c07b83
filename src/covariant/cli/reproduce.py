"""``covariant reproduce two-state`` and ``covariant reproduce lqr``: the paper's experiments, each with its own
options and defaults (``reproduce NAME --help``)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from covariant.cli.options import apply_caps, format_number, integer, json_line, progress, right_table
from covariant.config import load_config_file, parse_step, to_toml
from covariant.io import atomic_write_text
from covariant.outputs import commit_outputs, prepare_run_folder, restore_on_failure

__all__ = ["add_reproduce_parser", "run_reproduce"]


def _step_list(text: Any) -> tuple[str, float]:
    rule, size = parse_step(text)
    if rule not in ("constant", "metric-length") or size is None:
        raise ValueError(f"step: expected constant:SIZE or metric-length:SIZE, got '{text}'")
    return rule, size


_STEP_SYMBOL = {"constant": "α", "metric-length": "ε"}


def _step_label(rule: str, size: float) -> str:
    """``α 0.05`` for the constant rule, ``ε 0.05`` for the metric length."""
    return f"{_STEP_SYMBOL.get(rule, rule)} {size:g}"


def add_reproduce_parser(sub: Any, name: str, summary: str) -> None:
    """``reproduce`` with one sub-command per experiment."""
    from covariant.experiments.lqr import LQRExperimentConfig
    from covariant.experiments.two_state import TwoStateConfig
    r = sub.add_parser(name, help=summary, description="Reproduce an experiment of the paper into a folder of figures and a summary.")
    rsub = r.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=type(r))
    two, lqr = TwoStateConfig(), LQRExperimentConfig()
    t = rsub.add_parser("two-state", help="Kakade's two-state MDP, vanilla vs natural, exact (§2.2, §6)",
                        description="Exact vanilla and natural ascent on Kakade's two-state MDP for λ ∈ "
                        f"{{{', '.join(f'{s:g}' for s in two.scales)}}}, with a constant and a metric-length step.")
    q = rsub.add_parser("lqr", help="Kakade's LQR under rescaled parameters, exact and sampled",
                        description="Kakade's 1-D LQR: vanilla vs natural under the rescalings (s₁, s₂), exact "
                        "(constant and metric-length steps) and sampled (metric-length step).")
    for p, c, of, note in ((t, two, "per run", ""),
                           (q, lqr, "of each exact run", "; the sampled runs use the metric length")):
        p.add_argument("--iterations", type=integer, help=f"steps {of} (default {c.iterations})")
        p.add_argument("--step", action="append", default=None, metavar="RULE:SIZE",
                       help=f"the size of a rule, repeatable (default constant:{c.constant_step:g} and "
                       f"metric-length:{c.metric_length:g}{note})")
    q.add_argument("--sampled-iterations", type=integer,
                   help=f"steps of each sampled run (default {lqr.sampled_iterations}; 0 skips them)")
    q.add_argument("--episodes", type=integer, help=f"episodes per sampled step (default {lqr.episodes})")
    q.add_argument("--seed", type=integer, help=f"seed of the sampled runs (default {lqr.seed})")
    from covariant.experiments.memory import MEMORY_NODES, MemoryConfig
    mem = MemoryConfig()
    m = rsub.add_parser("memory", help="POMDP benchmarks: memoryless vs window vs finite-state controller, vanilla "
                        "vs natural", description="On the POMDP benchmarks: memoryless, 2-window and finite-state "
                        "controller policies, vanilla vs natural gradient (backtracking step), exact and sampled; "
                        "iterations and samples to 95 % of the value with memory, and a figure (a few minutes).")
    m.add_argument("--benchmarks", help=f"comma-separated (default {','.join(MEMORY_NODES)})")
    for name, what in (("iterations", "steps of each exact run"), ("starts", "random starts per policy and method"),
                       ("sampled-iterations", "steps of each sampled controller run (0 skips them)"),
                       ("episodes", "episodes per sampled step"), ("seed", "seed of the starts and the paths")):
        m.add_argument(f"--{name}", type=integer, help=f"{what} (default {getattr(mem, name.replace('-', '_'))})")
    for p in (t, q, m):
        p.add_argument("--config", metavar="FILE", help="TOML settings keyed by option name (a run's config.toml) "
                       "(default: none)")
        p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing; it must be "
                       "empty, or give --overwrite)")
        p.add_argument("--overwrite", action="store_true", help="replace the contents of a non-empty --out folder "
                       "(kept until the new outputs are in place)")
        p.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    r.set_defaults(handler=run_reproduce)


def _config_file(args: argparse.Namespace, keys: tuple[str, ...]) -> dict[str, Any]:
    """The settings of ``--config`` (none without it), each one of the experiment's ``keys``: an unknown one is an
    error naming it."""
    given = load_config_file(args.config) if args.config else {}
    if unknown := sorted(set(given) - set(keys)):
        raise ValueError(f"config: unknown setting '{unknown[0]}' for reproduce {args.experiment} (known: "
                         f"{', '.join(keys)})")
    return given


def _config(args: argparse.Namespace, cls: type) -> tuple[Any, str]:
    """The experiment's settings (its defaults < ``--config`` < the flags given) and their ``config.toml``."""
    keys = ("iterations", "step") + (("sampled-iterations", "episodes", "seed") if args.experiment == "lqr" else ())
    given = _config_file(args, keys)
    steps = given.pop("step", [])
    steps = [_step_list(x) for x in (steps if isinstance(steps, list) else [steps]) + (args.step or [])]
    given.update({k: v for k in keys if k != "step" and (v := getattr(args, k.replace("-", "_"))) is not None})
    defaults = cls()
    capped = {k: given.get(k, getattr(defaults, k.replace("-", "_"))) for k in keys if k != "step"}
    apply_caps(capped)
    given.update({k: v for k, v in capped.items() if v != getattr(defaults, k.replace("-", "_")) or k in given})
    config = cls(**{k.replace("-", "_"): v for k, v in given.items()},
                 **{"constant_step" if rule == "constant" else "metric_length": size for rule, size in steps})
    saved = {k: getattr(config, k.replace("-", "_")) for k in keys if k != "step"}
    saved["step"] = [f"constant:{config.constant_step!r}", f"metric-length:{config.metric_length!r}"]
    return config, to_toml(saved)


def _run_into(args: argparse.Namespace, run: Callable[[], Any], write: Callable[[Any, Path], dict[str, Path]],
              config_toml: str) -> tuple[Any, dict[str, Path]]:
    """Claim ``--out`` (before the work), run, and commit the outputs and ``config.toml`` as one set."""
    folder = prepare_run_folder(args.out, overwrite=args.overwrite)
    try:
        result = run()
        paths = commit_outputs(folder, lambda stage: {**write(result, stage),
                                                      "config": atomic_write_text(stage / "config.toml", config_toml)})
    except BaseException:
        restore_on_failure(folder)
        raise
    return result, paths


def _run_two_state(args: argparse.Namespace, console: Any) -> int:
    from covariant.experiments.two_state import TwoStateConfig, run_two_state, write_two_state
    config, config_toml = _config(args, TwoStateConfig)
    n_runs = len(config.scales) * len(config.methods) * len(config.step_rules)
    with progress(args.json) as bar:
        task = bar.add_task("two-state runs", total=n_runs, status="")
        result, paths = _run_into(args, lambda: run_two_state(config, on_run=lambda done: bar.update(task,
                                                                                                  completed=done)),
                                  write_two_state, config_toml)
    summary = result.summary()
    if args.json:
        console.file.write(json_line(summary))
        return 0
    table = right_table(f"two-state MDP, average reward, {config.iterations} iterations",
                        ("method", "λ", "step", "→1.9", "→1.99", "J@1000", "final J", "gap", "rejected"),
                        key_columns=3)
    for row in summary["runs"]:
        hit = ["never" if row[k] is None else str(row[k]) for k in ("iterations_to_1.9", "iterations_to_1.99")]
        table.add_row(row["method"], f"{row['scale']:g}", _step_label(row["step_rule"], row["step_size"]), *hit,
                      f"{row['J_at_1000']:.4f}", f"{row['final_J']:.4f}", format_number(row["covariance_gap"], 2),
                      str(row["rejected_steps"]))
    console.print(table)
    console.print("step: α constant, ε metric length.  →L: first iteration with J ≥ L.  gap: largest log-odds "
                  "difference from the λ = "
                  f"{config.scales[0]:g} run of the same method and rule, at matched iterations.")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _run_lqr(args: argparse.Namespace, console: Any) -> int:
    from covariant.experiments.lqr import LQRExperimentConfig, n_runs, run_lqr_experiment, write_lqr_experiment
    config, config_toml = _config(args, LQRExperimentConfig)
    with progress(args.json) as bar:
        task = bar.add_task("LQR runs", total=n_runs(config), status="")
        result, paths = _run_into(args, lambda: run_lqr_experiment(config, on_run=lambda done: bar.update(
            task, completed=done)), write_lqr_experiment, config_toml)
    summary = result.summary()
    if args.json:
        console.file.write(json_line(summary))
        return 0
    level = f"{100 * config.level:g} %"
    table = right_table(f"Kakade's LQR (T = {config.horizon}, optimal cost {result.optimal_cost:g}): iterations "
                        f"to within {level} of the optimum",
                        ("method", "mode", "step", "s₁, s₂", f"→{level}", "→22", "final cost", "gap"), key_columns=4)

    def it(row: dict[str, Any], name: str) -> str:
        d = row["diverged_at"]
        return str(row[name]) if row[name] is not None else "never" if d is None else f"div@{d}"

    for row in summary["runs"]:
        table.add_row(row["method"], row["mode"], _step_label(row["step_rule"], row["step_size"]),
                      f"{row['scaling'][0]:g}, {row['scaling'][1]:g}", it(row, f"iterations_to_{config.level:g}"),
                      it(row, "iterations_to_22"), "—" if row["final_cost"] is None else f"{row['final_cost']:.4f}",
                      format_number(row["controller_gap"], 2))
    console.print(table)
    console.print("step: α constant, ε metric length.  div@k: diverged at iteration k.  gap: largest difference "
                  "of (θ₁s₁, θ₂s₂) from the (1, 1) run of the same kind, up to the iteration where that run reaches "
                  "the target.")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _run_memory(args: argparse.Namespace, console: Any) -> int:
    from covariant.experiments.memory import MemoryConfig, n_runs, run_memory, write_memory
    keys = ("benchmarks", "iterations", "starts", "sampled-iterations", "episodes", "seed")
    given = _config_file(args, keys)
    given.update({k: v for k in keys if (v := getattr(args, k.replace("-", "_"))) is not None})
    if isinstance(given.get("benchmarks"), str):
        given["benchmarks"] = [b.strip() for b in given["benchmarks"].split(",")]
    if "benchmarks" in given and not isinstance(given["benchmarks"], list):
        raise ValueError("benchmarks: expected a comma-separated list of names")
    config = MemoryConfig(**{k.replace("-", "_"): tuple(v) if k == "benchmarks" else v for k, v in given.items()})
    config_toml = to_toml({k: list(v) if k == "benchmarks" else v for k in keys
                           if (v := getattr(config, k.replace("-", "_"))) is not None})
    with progress(args.json) as bar:
        task = bar.add_task("memory runs", total=n_runs(config), status="")
        result, paths = _run_into(args, lambda: run_memory(config, on_run=lambda done: bar.update(
            task, completed=done)), write_memory, config_toml)
    summary = result.summary()
    if args.json:
        console.file.write(json_line(summary))
        return 0
    from rich.markup import escape
    table = right_table(escape(f"POMDP benchmarks (γ = 0.95): iterations (runs there) [samples] to "
                               f"{100 * config.level:g} % of the value with memory J_mem; best J over the starts"),
                        ("benchmark", "J_mem", "policy", "mode", "vanilla →95 %", "natural →95 %", "vanilla best J",
                         "natural best J"))
    for row in summary["ratios"]:
        cells = []
        runs = [r for r in summary["runs"] if (r["benchmark"], r["policy"], r["mode"]) ==
                (row["benchmark"], row["policy"], row["mode"])]
        for method in ("vanilla", "natural"):
            hits = [r for r in runs if r["method"] == method]
            k = [r["iterations_to_level"] for r in hits if r["iterations_to_level"] is not None]
            n = [r["samples_to_level"] for r in hits if r["samples_to_level"] is not None]
            cells.append("never" if not k else f"{min(k)}–{max(k)} ({len(k)}/{len(hits)})"
                         + (f" [{min(n)}–{max(n)}]" if n else ""))
        best = [f"{max(r['J_best'] for r in runs if r['method'] == m):.4g}" for m in ("vanilla", "natural")]
        table.add_row(row["benchmark"], f"{result.memory_values[row['benchmark']]:.4g}", row["policy"], row["mode"],
                      *map(escape, cells), *best)
    console.print(table)
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def run_reproduce(args: argparse.Namespace, console: Any) -> int:
    """Run the parsed ``reproduce NAME`` command."""
    if args.experiment is None:
        raise ValueError("reproduce: name an experiment (two-state, lqr or memory)")
    return {"two-state": _run_two_state, "lqr": _run_lqr, "memory": _run_memory}[args.experiment](args, console)
