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
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from covariant.argtypes import finite_float as _float
from covariant.argtypes import integer as _int
from covariant import __version__
from covariant.algorithms.train import GATHERS, TRAIN_METHODS, TrainConfig, train
from covariant.critics import ENAC_START_FEATURES
from covariant.estimators import (
    BASELINES,
    GRADIENT_ESTIMATORS,
    METRIC_ESTIMATORS,
    TERMINATIONS,
    EstimatorSettings,
    default_horizon,
    estimate,
)
from covariant.exact import analyze
from covariant.models import BUILTIN_MODELS, FiniteModel, load_model
from covariant.objectives import OBJECTIVE_KINDS, Objective
from covariant.policies.softmax import TabularSoftmaxPolicy
from covariant.samplers import BACKENDS, SAMPLER_BACKENDS, FiniteModelSampler
from covariant.solvers import SOLVER_METHODS, solve
from covariant.steps import STEP_RULES
from covariant.tetris.cli import add_tetris_parser, run_tetris
from covariant.gym.cli import add_env_train_options, resolve_env_settings, run_env_train, wants_env
from covariant.lqr.cli import add_lqr_reproduce_options, run_reproduce_lqr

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

    e = sub.add_parser("estimate", help="sampled J, gradient (with standard errors), metric and natural gradient",
                       description="Estimate J, ∇J (with standard errors), the path metric and the natural gradient "
                       "from sampled paths of a finite model under a tabular softmax policy.")
    _add_model_options(e)
    e.add_argument("--episodes", type=_int, required=True, help="number of sampled paths N")
    e.add_argument("--seed", type=_int, required=True, help="seed of the random generator")
    _add_estimator_options(e)
    e.add_argument("--damping", type=_float, default=0.0, help="solve (G + εI)x = g instead of G⁺g")
    e.add_argument("--solver", choices=SOLVER_METHODS, default="auto", help="linear solver (default auto)")
    e.add_argument("--backend", choices=SAMPLER_BACKENDS, default="numpy", help="sampler backend (default numpy)")
    e.add_argument("--exact", action="store_true", help="also report the exact values for comparison")
    e.add_argument("--json", action="store_true", help="print one JSON object instead of tables")

    t = sub.add_parser("train", help="sampled vanilla, natural or natural actor-critic policy search",
                       description="Sampled policy search (vanilla or natural gradient, eNAC or NAC) with the "
                       "history, final θ, "
                       "resolved config and a learning curve written to --out. Every option can also come from "
                       "a TOML file given with --config (keys are the option names); flags override it.")
    t.add_argument("model", metavar="MODEL", nargs="?", default=None,
                   help="a .json/.toml model file or a built-in name (or `model` in the config file)")
    t.add_argument("--config", default=None, help="TOML file of settings")
    t.add_argument("--out", default=None, help="output folder (or `out` in the config file)")
    t.add_argument("--method", choices=TRAIN_METHODS, default=None,
                   help="natural (default), vanilla, enac (episodic natural actor-critic) or nac (LSTD-Q(λ) "
                   "natural actor-critic)")
    t.add_argument("--critic-lambda", type=_float, default=None, help="nac: the critic's trace λ in [0, 1] "
                   "(default 0)")
    t.add_argument("--enac-start-features", choices=ENAC_START_FEATURES, default=None,
                   help="enac: critic of the start, constant (default) or start-state")
    t.add_argument("--gather", choices=GATHERS, default=None,
                   help="what the sampler returns: paths (default) or statistics (per-path sums only; enac with "
                   "--metric algorithm1 and a constant or metric-length step)")
    t.add_argument("--objective", choices=OBJECTIVE_KINDS, default=None, help="objective (default average)")
    t.add_argument("--horizon", type=_int, default=None, help="sampled path length (T for finite)")
    t.add_argument("--discount", type=_float, default=None, help="γ for the discounted objective")
    t.add_argument("--scale", type=_float, default=None, help="softmax scale λ (default 1)")
    t.add_argument("--theta", default=None, help="start parameters v1,v2,... (default zeros)")
    t.add_argument("--iterations", type=_int, default=None, help="number of steps (default 100)")
    t.add_argument("--episodes", type=_int, default=None, help="paths per iteration (default 100)")
    t.add_argument("--step", default=None, metavar="RULE[:SIZE] | SIZE",
                   help="step rule backtracking (default), constant or metric-length, with its size α or ε "
                   "(e.g. backtracking:0.05, or just 0.1)")
    t.add_argument("--max-kl", type=_float, default=None, help="backtracking: bound on the sampled KL (default ε²)")
    t.add_argument("--max-backtracks", type=_int, default=None, help="backtracking: trials (default 10)")
    t.add_argument("--shrink", type=_float, default=None, help="backtracking: shrink factor (default 0.5)")
    _add_estimator_options(t, defaults=False)
    t.add_argument("--solver", choices=SOLVER_METHODS, default=None, help="linear solver (default auto)")
    t.add_argument("--damping", type=_float, default=None, help="metric damping ε (default 0)")
    t.add_argument("--tol", type=_float, default=None, help="CG relative tolerance (default 1e-10)")
    t.add_argument("--max-iter", type=_int, default=None, help="CG iteration limit")
    t.add_argument("--seed", type=_int, default=None, help="seed of the random generator (default 0)")
    t.add_argument("--backend", choices=BACKENDS + SAMPLER_BACKENDS, default=None,
                   help="where paths are sampled: local (default) or ray; numpy/numba mean local with that kernel")
    t.add_argument("--kernel", choices=SAMPLER_BACKENDS, default=None, help="path kernel (default numpy)")
    t.add_argument("--workers", type=_int, default=None, help="ray: tasks per batch (default: the cluster's CPUs)")
    t.add_argument("--ray-address", default=None,
                   help="ray: join this cluster (e.g. auto, or ray://HEAD:10001) instead of starting a local one")
    t.add_argument("--checkpoint-every", type=_int, default=None, metavar="K",
                   help="write a checkpoint into OUT/checkpoint every K iterations (and after the last)")
    t.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run whose output (or checkpoint) folder is DIR; its settings are reused")
    t.add_argument("--no-exact", action="store_true", default=None,
                   help="do not record the exact J of each iterate")
    t.add_argument("--json", action="store_true", help="print the last record as JSON instead of a table")
    add_env_train_options(t)

    r = sub.add_parser("reproduce", help="reproduce one of the paper's experiments",
                       description="Reproduce an experiment of the paper into a folder of figures and a summary.")
    r.add_argument("experiment", choices=("two-state", "lqr"), help="which experiment")
    r.add_argument("--out", required=True, help="output folder (created if missing)")
    r.add_argument("--iterations", type=_int, default=None, help="steps per run (default 3000)")
    r.add_argument("--step", type=_positive_float("step"), default=None,
                   help="constant step α shared by every run (default 0.05)")
    r.add_argument("--metric-length", type=_positive_float("metric-length"), default=None,
                   help="metric length ε of the fixed-metric-length runs (default 0.05)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    add_lqr_reproduce_options(r)
    add_tetris_parser(sub)
    return parser


def _add_model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL",
                   help=f"a .json/.toml model file or a built-in name ({', '.join(sorted(BUILTIN_MODELS))})")
    p.add_argument("--objective", choices=OBJECTIVE_KINDS, default="average", help="objective (default: average)")
    p.add_argument("--horizon", type=_int, default=None,
                   help="horizon T (finite); for sampling, the path length of the other objectives")
    p.add_argument("--discount", type=_float, default=None, help="discount γ in [0, 1) for --objective discounted")
    p.add_argument("--scale", type=_float, default=1.0, help="softmax scale λ (default 1)")
    p.add_argument("--theta", default=None,
                   help="parameters v1,v2,... (one per observation×action, index o·A + a; default zeros)")


def _add_estimator_options(p: argparse.ArgumentParser, defaults: bool = True) -> None:
    d = EstimatorSettings()
    p.add_argument("--estimator", choices=GRADIENT_ESTIMATORS, default=d.estimator if defaults else None,
                   help=f"gradient estimator (default {d.estimator})")
    p.add_argument("--baseline", choices=BASELINES, default=d.baseline if defaults else None,
                   help=f"baseline (default {d.baseline})")
    p.add_argument("--metric", choices=METRIC_ESTIMATORS, default=d.metric if defaults else None,
                   help=f"metric estimator (default {d.metric})")
    p.add_argument("--beta", type=_float, default=d.beta if defaults else None,
                   help=f"average reward: trace factor β (default {d.beta})")
    p.add_argument("--termination", choices=TERMINATIONS, default=d.termination if defaults else None,
                   help="discounted: truncate at the horizon and weight by γᵗ, or end with probability 1 − γ")


def _parse_theta(text: str | None, policy: TabularSoftmaxPolicy, model: FiniteModel) -> np.ndarray:
    if text is None:
        return np.zeros(policy.n_params)
    theta = parse_vector(text, "theta")
    if theta.size != policy.n_params:
        raise ValueError(f"theta: expected {policy.n_params} values (observations {model.n_observations} × "
                         f"actions {model.n_actions}), got {theta.size}")
    return theta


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
    theta = _parse_theta(args.theta, policy, model)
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


def _cmd_estimate(args: argparse.Namespace, console: Console) -> int:
    model = load_model(args.model)
    objective = _objective_from_args(args)
    if objective.kind != "finite" and args.horizon is not None and args.horizon < 1:
        raise ValueError(f"horizon: must be an integer >= 1, got {args.horizon}")
    policy = TabularSoftmaxPolicy(model.n_observations, model.n_actions, scale=args.scale)
    theta = _parse_theta(args.theta, policy, model)
    settings = EstimatorSettings(args.estimator, args.baseline, args.metric, args.beta, args.termination)
    if args.episodes < 2:
        raise ValueError(f"episodes: must be an integer >= 2 (standard errors need two paths), got {args.episodes}")
    if args.seed < 0:
        raise ValueError(f"seed: must be an integer >= 0, got {args.seed}")
    horizon = objective.horizon if objective.kind == "finite" else (
        args.horizon if args.horizon is not None else default_horizon(objective, settings.termination))
    geometric = objective.kind == "discounted" and settings.termination == "geometric"
    sampler = FiniteModelSampler(model, backend=args.backend)
    batch = sampler.sample(policy, theta, args.episodes, horizon, np.random.default_rng(args.seed),
                           continue_prob=objective.discount if geometric else None)
    est = estimate(policy, theta, batch, objective, settings)
    solved = solve(est.metric, est.gradient.gradient, method=args.solver, damping=args.damping)
    data: dict[str, Any] = {
        "model": model.name, "objective": objective.kind, "horizon": horizon, "discount": objective.discount,
        "scale": policy.scale, "theta": theta.tolist(), "episodes": batch.n_paths, "steps": batch.n_steps,
        "seed": args.seed, "estimator": settings.estimator, "baseline": settings.baseline,
        "metric_estimator": settings.metric, "J": est.gradient.value, "J_stderr": est.gradient.value_stderr,
        "gradient": est.gradient.gradient.tolist(), "gradient_stderr": est.gradient.stderr.tolist(),
        "metric": est.metric.to_dense().tolist(), "natural_gradient": solved.x.tolist(),
        "solver": {"method": solved.method, "residual": solved.residual, "iterations": solved.iterations,
                   "converged": solved.converged, "message": solved.message},
    }
    exact = analyze(model, policy, theta, objective, damping=args.damping) if args.exact else None
    if exact is not None:
        data["exact"] = {"J": exact.J, "gradient": exact.gradient.tolist(),
                         "natural_gradient": exact.natural_gradient.tolist()}
    if args.json:
        console.file.write(json.dumps(data) + "\n")
        return 0
    console.print(f"[bold]{model.name}[/bold]: {objective.describe()}, {batch.n_paths} paths, {batch.n_steps} "
                  f"steps, {settings.estimator} / {settings.baseline} baseline / {settings.metric} metric")
    console.print(f"J = {_fmt(est.gradient.value)} ± {_fmt(est.gradient.value_stderr)}"
                  + (f"   (exact {_fmt(exact.J)})" if exact is not None else ""))
    table = Table(title="per parameter")
    cols = ["θ index", "∇J", "± s.e.", "natural gradient"] + (["exact ∇J", "exact natural"] if exact else [])
    for col in cols:
        table.add_column(col, justify="right")
    for i in range(policy.n_params):
        row = [str(i), _fmt(est.gradient.gradient[i]), _fmt(est.gradient.stderr[i]), _fmt(solved.x[i])]
        if exact is not None:
            row += [_fmt(exact.gradient[i]), _fmt(exact.natural_gradient[i])]
        table.add_row(*row)
    console.print(table)
    console.print(f"solver {solved.method}: residual {solved.residual:.2e}"
                  + ("" if solved.converged else f" — NOT CONVERGED: {solved.message}"))
    return 0


def _parse_step(text: str) -> dict[str, Any]:
    """``RULE``, ``RULE:SIZE`` or ``SIZE`` → config entries."""
    rule, _, size = text.partition(":")
    out: dict[str, Any] = {}
    try:
        out["step_size"] = float(text)
        return out
    except ValueError:
        pass
    if rule not in STEP_RULES:
        raise ValueError(f"step: unknown rule '{rule}' (choose from {', '.join(STEP_RULES)}, optionally with "
                         ":SIZE, or give just a size)")
    out["step_rule"] = rule
    if size:
        try:
            out["step_size"] = float(size)
        except ValueError:
            raise ValueError(f"step: size '{size}' is not a number") from None
    return out


_TRAIN_ONLY_KEYS = ("model", "out", "theta", "checkpoint_every")


def _load_config_file(path: str) -> dict[str, Any]:
    from covariant.models import tomllib

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"config: cannot read '{path}' ({exc.strerror or exc})") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"config: '{path}' is not valid TOML ({exc})") from None


def _resolve_train_settings(args: argparse.Namespace) -> dict[str, Any]:
    settings: dict[str, Any] = {}
    if args.config is not None:
        for key, value in _load_config_file(args.config).items():
            settings[key.replace("-", "_")] = value
    flags = {"model": args.model, "out": args.out, "theta": args.theta, "method": args.method,
             "objective": args.objective, "horizon": args.horizon, "discount": args.discount, "scale": args.scale,
             "iterations": args.iterations, "episodes": args.episodes, "max_kl": args.max_kl,
             "max_backtracks": args.max_backtracks, "shrink": args.shrink, "estimator": args.estimator,
             "baseline": args.baseline, "metric": args.metric, "beta": args.beta, "termination": args.termination,
             "solver": args.solver, "damping": args.damping, "tol": args.tol, "max_iter": args.max_iter,
             "seed": args.seed, "backend": args.backend, "critic_lambda": args.critic_lambda,
             "enac_start_features": args.enac_start_features, "gather": args.gather}
    flags.update({"kernel": args.kernel, "workers": args.workers, "ray_address": args.ray_address,
                  "checkpoint_every": args.checkpoint_every})
    if args.step is not None:
        flags.update(_parse_step(args.step))
    if args.no_exact:
        flags["track_exact"] = False
    settings.update({k: v for k, v in flags.items() if v is not None})
    for key in ("model", "out"):
        if key not in settings:
            raise ValueError(f"{key}: give {'MODEL' if key == 'model' else '--out DIR'} on the command line or "
                             f"`{key}` in the config file")
    return settings


def _resume_settings(args: argparse.Namespace) -> tuple[dict[str, Any], Any]:
    """The settings and state of the run to continue (``--resume DIR`` takes no other settings)."""
    from covariant.checkpoint import load_checkpoint

    given = sorted(k for k, v in vars(args).items() if k not in ("command", "resume", "json") and v not in (None,))
    if given:
        raise ValueError(f"resume: the settings come from the checkpoint; drop --{given[0].replace('_', '-')}")
    checkpoint = load_checkpoint(args.resume)
    settings = dict(checkpoint.settings)
    for key in ("model", "out"):
        if not isinstance(settings.get(key), str):
            raise ValueError(f"checkpoint '{checkpoint.path}': settings have no '{key}'")
    if checkpoint.path.parent.name == "checkpoint":  # outputs beside the checkpoint, wherever the folder now is
        settings["out"] = str(checkpoint.path.parent.parent)
    return settings, checkpoint


def _cmd_train(args: argparse.Namespace, console: Console) -> int:
    if getattr(args, "resume", None) is None:  # a Gymnasium environment goes to covariant.gym's loop
        file_settings = _load_config_file(args.config) if args.config is not None else None
        if wants_env(args, file_settings):
            step = _parse_step(args.step) if args.step is not None else None
            return run_env_train(resolve_env_settings(args, file_settings, step), console, args.json)
    checkpoint = None
    if args.resume is not None:
        settings, checkpoint = _resume_settings(args)
    else:
        settings = _resolve_train_settings(args)
    theta_text = settings.get("theta")
    if isinstance(theta_text, list):
        theta_text = ",".join(str(v) for v in theta_text)
    config = TrainConfig.from_dict({k: v for k, v in settings.items() if k not in _TRAIN_ONLY_KEYS})
    model = load_model(str(settings["model"]))
    policy = TabularSoftmaxPolicy(model.n_observations, model.n_actions, scale=config.scale)
    theta0 = _parse_theta(theta_text, policy, model)
    from covariant.checkpoint import checkpoint_dir, model_fingerprint, save_checkpoint
    from covariant.io import ensure_output_dir
    from covariant.reporting import write_training_outputs

    every = settings.get("checkpoint_every", 0)
    if isinstance(every, bool) or not isinstance(every, int) or every < 0 or ("checkpoint_every" in settings
                                                                               and every < 1):
        raise ValueError(f"checkpoint_every: must be an integer >= 1, got {every!r}")
    fingerprint = model_fingerprint(model)
    if checkpoint is not None:
        if checkpoint.model_sha256 != fingerprint:
            raise ValueError(f"resume: the model '{settings['model']}' is not the one checkpoint "
                             f"'{checkpoint.path}' was written for")
        if checkpoint.state.theta.size != policy.n_params or checkpoint.state.iteration > config.iterations:
            raise ValueError(f"checkpoint '{checkpoint.path}': does not fit its settings ({policy.n_params} "
                             f"parameters, {config.iterations} iterations)")
    ensure_output_dir(settings["out"])  # fail before spending the compute
    resolved = {"model": str(settings["model"]), "out": str(settings["out"]), "theta": theta0.tolist(),
                **config.to_dict(), **({"checkpoint_every": every} if every else {})}

    def save(state: Any) -> None:
        save_checkpoint(checkpoint_dir(settings["out"]), state, resolved, fingerprint)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[status]}"), console=Console(stderr=True), transient=True,
                  disable=args.json or not sys.stderr.isatty()) as progress:  # no stray blank line in pipes
        task = progress.add_task(f"{config.method} {config.step_rule}", total=config.iterations, status="",
                                 completed=checkpoint.state.iteration if checkpoint is not None else 0)

        def update(record: dict[str, Any]) -> None:
            progress.update(task, advance=1, status=f"J ≈ {record['J']:.4g}")

        result = train(model, policy, theta0, config, on_iteration=update,
                       start=checkpoint.state if checkpoint is not None else None,
                       on_checkpoint=save if every else None, checkpoint_every=every)
    paths = write_training_outputs(result, settings["out"], resolved)
    last = result.history[-1] if result.history else {}
    if args.json:
        console.file.write(json.dumps({"final": last, "theta": result.theta.tolist(),
                                       "final_exact_J": result.final_exact_J,
                                       "files": {k: str(v) for k, v in paths.items()}}) + "\n")
        return 0
    accepted = sum(h["accepted"] for h in result.history)
    console.print(f"[bold]{model.name}[/bold]: {config.method} gradient, {config.step_rule} step "
                  f"{config.step_size:g}, {config.iterations} iterations × {config.episodes} episodes "
                  f"({last.get('total_steps', 0)} steps), {accepted} steps accepted")
    if last:
        se = last["J_stderr"]
        console.print(f"last estimate J = {_fmt(last['J'])} ± {'n/a' if se is None else _fmt(se)}"
                      + (f"; exact J at the final θ = {_fmt(result.final_exact_J)}"
                         if result.final_exact_J is not None else ""))
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _cmd_reproduce(args: argparse.Namespace, console: Console) -> int:
    if args.experiment == "lqr":
        return run_reproduce_lqr(args, console)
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
        commands = {"analyze": _cmd_analyze, "estimate": _cmd_estimate, "train": _cmd_train,
                     "reproduce": _cmd_reproduce, "tetris": run_tetris}
        return commands[args.command](args, console)
    except (_UsageError, ValueError) as exc:
        message = " ".join(str(exc).split())
        print(f"covariant: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as exc:  # e.g. --episodes × --horizon far beyond this machine
        print(f"covariant: error: out of memory ({' '.join(str(exc).split())}); use fewer episodes or a shorter "
              "horizon", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
