"""The ``covariant`` command line.

Library code never prints; this module renders results (rich tables, progress bars, JSON) and turns bad input
into one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from covariant import __version__
from covariant.exact import analyze
from covariant.models import BUILTIN_MODELS, load_model
from covariant.objectives import OBJECTIVE_KINDS, Objective
from covariant.policies.softmax import TabularSoftmaxPolicy

__all__ = ["main"]

EXIT_USAGE = 2
_VALUE_OPTIONS_MAY_BE_NEGATIVE = ("--theta",)
_MATRIX_PRINT_LIMIT = 16


class _UsageError(Exception):
    """Bad command-line input, reported as one line with exit status 2."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (no usage dump) and exit status 2."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(message)


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """Turn ``--theta -0.5,1`` into ``--theta=-0.5,1`` so argparse does not read the value as an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in _VALUE_OPTIONS_MAY_BE_NEGATIVE and i + 1 < len(argv):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def parse_vector(text: str, field: str) -> np.ndarray:
    """Parse ``v1,v2,...`` into a float vector, or raise a ValueError naming ``field``."""
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise ValueError(f"{field}: expected comma-separated numbers like 0.5,-1,2, got '{text}'")
    values = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise ValueError(f"{field}: '{p}' is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{field}: '{p}' is not a finite number")
        values.append(v)
    return np.array(values)


def _positive_float(field: str):  # type: ignore[no-untyped-def]
    def convert(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
        return value
    convert.__name__ = field
    return convert


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None


def _build_parser() -> _Parser:
    parser = _Parser(prog="covariant", description="Covariant (natural) policy search: exact analysis and the "
                     "paper's experiments (Bagnell & Schneider, IJCAI 2003).")
    parser.add_argument("--version", action="version", version=f"covariant {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("analyze", help="exact J, gradient, path metric and natural gradient of a finite model",
                       description="Exact analysis of a finite MDP/POMDP under a tabular softmax policy: J, ∇J, "
                       "the path-distribution metric (Algorithm 1 / Theorem 1 / Theorem 2) and the natural "
                       "gradient G⁺∇J.")
    p.add_argument("model", metavar="MODEL",
                   help=f"a .json/.toml model file or a built-in name ({', '.join(sorted(BUILTIN_MODELS))})")
    p.add_argument("--objective", choices=OBJECTIVE_KINDS, default="average", help="objective (default: average)")
    p.add_argument("--horizon", type=_int, default=None, help="horizon T for --objective finite")
    p.add_argument("--discount", type=_float, default=None, help="discount γ in [0, 1) for --objective discounted")
    p.add_argument("--scale", type=_float, default=1.0, help="softmax scale λ (default 1)")
    p.add_argument("--theta", default=None,
                   help="parameters v1,v2,... (one per observation×action, index o·A + a; default zeros)")
    p.add_argument("--damping", type=_float, default=0.0, help="solve (G + εI)x = ∇J instead of G⁺∇J")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")

    r = sub.add_parser("reproduce", help="reproduce one of the paper's experiments",
                       description="Reproduce an experiment of the paper into a folder of figures and a summary.")
    r.add_argument("experiment", choices=("two-state",), help="which experiment")
    r.add_argument("--out", required=True, help="output folder (created if missing)")
    r.add_argument("--iterations", type=_int, default=None, help="steps per run (default 3000)")
    r.add_argument("--step", type=_positive_float("step"), default=None,
                   help="constant step α shared by every run (default 0.05)")
    r.add_argument("--metric-length", type=_positive_float("metric-length"), default=None,
                   help="metric length ε of the fixed-metric-length runs (default 0.05)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    return parser


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _objective_from_args(args: argparse.Namespace) -> Objective:
    if args.objective == "finite" and args.horizon is None:
        raise ValueError("horizon: --objective finite needs --horizon T (an integer >= 1)")
    if args.objective == "discounted" and args.discount is None:
        raise ValueError("discount: --objective discounted needs --discount G in [0, 1)")
    return Objective(args.objective, horizon=args.horizon, discount=args.discount)


def _cmd_analyze(args: argparse.Namespace, console: Console) -> int:
    model = load_model(args.model)
    objective = _objective_from_args(args)
    policy = TabularSoftmaxPolicy(model.n_observations, model.n_actions, scale=args.scale)
    if args.theta is None:
        theta = np.zeros(policy.n_params)
    else:
        theta = parse_vector(args.theta, "theta")
        if theta.size != policy.n_params:
            raise ValueError(f"theta: expected {policy.n_params} values (observations {model.n_observations} × "
                             f"actions {model.n_actions}), got {theta.size}")
    if args.damping < 0:
        raise ValueError(f"damping: must be >= 0, got {args.damping}")
    result = analyze(model, policy, theta, objective, damping=args.damping)
    if args.json:
        data: dict[str, Any] = {"model": model.name, "scale": policy.scale, "theta": theta.tolist(),
                                **result.to_dict()}
        console.file.write(json.dumps(data) + "\n")
        return 0
    console.print(f"[bold]{model.name}[/bold]: {objective.describe()} objective, tabular softmax λ = "
                  f"{policy.scale:g}" + (f", damping {result.damping:g}" if result.damping else ""))
    console.print(f"J = {_fmt(result.J)}   ‖∇J‖ = {_fmt(float(np.linalg.norm(result.gradient)))}   "
                  f"∇Jᵀ G⁺ ∇J = {_fmt(float(result.gradient @ result.natural_gradient))}")
    table = Table(title="per parameter")
    for col in ("θ index", "obs", "action", "θ", "π(a|o)", "∇J", "natural gradient", "metric weight w(o)"):
        table.add_column(col, justify="right")
    probs = policy.probs(theta)
    A = model.n_actions
    for i in range(policy.n_params):
        o, a = divmod(i, A)
        table.add_row(str(i), str(o), str(a), _fmt(theta[i]), _fmt(probs[o, a]), _fmt(result.gradient[i]),
                      _fmt(result.natural_gradient[i]), _fmt(result.obs_weights[o]))
    console.print(table)
    if policy.n_params <= _MATRIX_PRINT_LIMIT:
        metric = Table(title="metric G (Σ_o w(o) F(o))", show_header=False)
        for row in result.metric.to_dense():
            metric.add_row(*(_fmt(v) for v in row))
        console.print(metric)
    else:
        console.print(f"metric G: {policy.n_params}×{policy.n_params} ({result.metric!r}); use --json for it")
    return 0


def _cmd_reproduce(args: argparse.Namespace, console: Console) -> int:
    from covariant.experiments.two_state import TwoStateConfig, run_two_state, write_two_state

    overrides: dict[str, Any] = {}
    if args.iterations is not None:
        if args.iterations < 1:
            raise ValueError(f"iterations: must be an integer >= 1, got {args.iterations}")
        overrides["iterations"] = args.iterations
    if args.step is not None:
        overrides["constant_step"] = args.step
    if args.metric_length is not None:
        overrides["metric_length"] = args.metric_length
    config = TwoStateConfig(**overrides)
    n_runs = len(config.scales) * len(config.methods) * len(config.step_rules)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True, disable=args.json) as progress:
        task = progress.add_task("two-state runs", total=n_runs)
        result = run_two_state(config, on_run=lambda done: progress.update(task, completed=done))
    paths = write_two_state(result, args.out)
    summary = result.summary()
    if args.json:
        console.file.write(json.dumps(summary) + "\n")
        return 0
    table = Table(title=f"two-state MDP, average reward, {config.iterations} iterations")
    for col in ("method", "λ", "rule", "size", "→1.9", "→1.99", "J@1000", "final J", "gap"):
        table.add_column(col, justify="right")
    for row in summary["runs"]:
        def it(v: int | None) -> str:
            return "never" if v is None else str(v)
        rule = {"constant": "const α", "metric-length": "metric ε"}.get(row["step_rule"], row["step_rule"])
        table.add_row(row["method"], f"{row['scale']:g}", rule, f"{row['step_size']:g}",
                      it(row["iterations_to_1.9"]), it(row["iterations_to_1.99"]), f"{row['J_at_1000']:.4f}",
                      f"{row['final_J']:.4f}", f"{row['covariance_gap']:.1e}")
    console.print(table)
    console.print("→L: first iteration with J ≥ L.  gap: largest log-odds difference from the λ = "
                  f"{config.scales[0]:g} run of the same method and rule, at matched iterations.")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``covariant`` command; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    console = Console()
    parser = _build_parser()
    try:
        args = parser.parse_args(_join_negative_values(argv))
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        if args.command == "analyze":
            return _cmd_analyze(args, console)
        return _cmd_reproduce(args, console)
    except (_UsageError, ValueError) as exc:
        message = " ".join(str(exc).split())
        print(f"covariant: error: {message}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
