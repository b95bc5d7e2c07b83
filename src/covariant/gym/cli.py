"""``covariant train --env ID``: the command-line side of the Gymnasium loop (options, settings, rendering).

The options join ``covariant train``'s own; with ``--env`` (or ``env`` in the ``--config`` file) the run goes to
:func:`covariant.gym.train.train_env` instead of the finite-model loop. Outputs are those of the finite-model
command (``history.jsonl``, ``theta.json``, ``config.toml``, ``learning.png``) plus ``evaluations.json``.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from covariant.gym.features import FEATURE_KINDS

__all__ = ["add_env_train_options", "resolve_env_settings", "run_env_train", "wants_env"]

#: ``covariant train`` options shared with the finite-model loop, as (argparse dest, setting name).
_SHARED = ("method", "objective", "horizon", "discount", "scale", "iterations", "episodes", "max_kl",
           "max_backtracks", "shrink", "estimator", "baseline", "metric", "beta", "termination", "solver", "damping",
           "tol", "max_iter", "seed")
_ENV_FLAGS = ("env", "features", "num_envs", "init_log_std", "mean_scale", "log_std_scale", "eval_episodes",
              "eval_every", "target_return")
#: finite-model options that have no meaning for an environment.
_NOT_FOR_ENVS = ("model", "backend", "kernel", "workers", "ray_address", "checkpoint_every", "resume",
                 "critic_lambda", "enac_start_features", "gather", "no_exact")


def add_env_train_options(parser: argparse.ArgumentParser) -> None:
    """Add the Gymnasium options to the ``train`` parser."""
    g = parser.add_argument_group("Gymnasium environments (with --env)")
    g.add_argument("--env", default=None, metavar="ID",
                   help="train on this Gymnasium environment (e.g. CartPole-v1, covariant/LQR-v0) instead of a model")
    g.add_argument("--features", default=None,
                   help=f"observation features: {', '.join(FEATURE_KINDS[:1])}, polynomial:DEGREE or "
                   "fourier:COUNT[:BANDWIDTH] (default identity)")
    g.add_argument("--bias", action="store_true", default=None, help="append a constant feature 1")
    g.add_argument("--num-envs", type=int, default=None, help="copies run side by side (default 8)")
    g.add_argument("--init-log-std", type=float, default=None, help="Box actions: log σ at the start (default 0)")
    g.add_argument("--fixed-std", action="store_true", default=None, help="Box actions: keep σ fixed")
    g.add_argument("--mean-scale", type=float, default=None, help="Box actions: scale s₁ of the gain (default 1)")
    g.add_argument("--log-std-scale", type=float, default=None, help="Box actions: scale s₂ of log σ (default 1)")
    g.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation (default 0: none)")
    g.add_argument("--eval-every", type=int, default=None, help="iterations between evaluations (0: at the end)")
    g.add_argument("--eval-greedy", action="store_true", default=None, help="evaluate the policy's mode")
    g.add_argument("--target-return", type=float, default=None,
                   help="stop once an evaluation's mean return reaches this (e.g. 475 for CartPole-v1)")


def wants_env(args: argparse.Namespace, config_file: dict[str, Any] | None) -> bool:
    """Whether this ``train`` call is for an environment."""
    return getattr(args, "env", None) is not None or bool(config_file and "env" in config_file)


def resolve_env_settings(args: argparse.Namespace, config_file: dict[str, Any] | None,
                         step: dict[str, Any] | None) -> dict[str, Any]:
    """Config-file settings overridden by the flags given; ``out`` and ``env`` required."""
    settings: dict[str, Any] = {k.replace("-", "_"): v for k, v in (config_file or {}).items()}
    for name in _NOT_FOR_ENVS:
        value = getattr(args, name, None)
        if name in settings or value not in (None, False):
            raise ValueError(f"{name.replace('_', '-')}: not available with --env (finite models only)")
    flags = {name: getattr(args, name, None) for name in _SHARED + _ENV_FLAGS}
    flags["out"] = args.out
    flags["theta"] = args.theta
    if args.bias:
        flags["bias"] = True
    if args.fixed_std:
        flags["learn_std"] = False
    if args.eval_greedy:
        flags["eval_greedy"] = True
    if step:
        flags.update(step)
    settings.update({k: v for k, v in flags.items() if v is not None})
    if "out" not in settings:
        raise ValueError("out: give --out DIR on the command line or `out` in the config file")
    return settings


def run_env_train(settings: dict[str, Any], console: Console, as_json: bool) -> int:
    """Build the config, train with a progress bar, write the outputs and print a summary."""
    from covariant.gym.train import EnvTrainConfig, train_env
    from covariant.io import atomic_write_json, ensure_output_dir
    from covariant.reporting import write_training_outputs

    out = str(settings.pop("out"))
    theta_text = settings.pop("theta", None)
    config = EnvTrainConfig.from_dict(settings)
    theta0 = None
    if theta_text is not None:
        from covariant.cli import parse_vector

        theta0 = theta_text if isinstance(theta_text, list) else parse_vector(str(theta_text), "theta")
        theta0 = np.asarray(theta0, dtype=np.float64)
    ensure_output_dir(out)
    learning = config.learning
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[status]}"), console=Console(stderr=True), transient=True,
                  disable=as_json) as progress:
        task = progress.add_task(f"{config.env} {learning.method}", total=learning.iterations, status="")

        def update(record: dict[str, Any]) -> None:
            status = "" if record.get("J") is None else f"return ≈ {record['J']:.4g}"
            if record.get("eval_return") is not None:
                status += f", eval {record['eval_return']:.4g}"
            progress.update(task, advance=1, status=status)

        result = train_env(config, on_iteration=update, theta0=theta0)
    resolved = {"out": out, **config.to_dict(), "theta": np.asarray(theta0).tolist() if theta0 is not None else None}
    paths = write_training_outputs(result.as_train_result(), out, resolved)
    paths["evaluations"] = ensure_output_dir(out) / "evaluations.json"
    atomic_write_json(paths["evaluations"], {"evaluations": list(result.evaluations), "solved_at": result.solved_at,
                                             "target_return": config.target_return})
    last = result.history[-1] if result.history else {}
    if as_json:
        console.file.write(json.dumps({"final": last, "theta": result.theta.tolist(), "solved_at": result.solved_at,
                                       "evaluations": list(result.evaluations),
                                       "files": {k: str(v) for k, v in paths.items()}}) + "\n")
        return 0
    console.print(f"[bold]{config.env}[/bold]: {learning.method} gradient, {learning.step_rule} step "
                  f"{learning.step_size:g}, {len(result.history)} iterations × {learning.episodes} episodes "
                  f"({last.get('total_steps', 0)} steps), {type(result.policy).__name__} over "
                  f"{result.features!r}")
    if last.get("J") is not None:
        console.print(f"last estimate: mean return {last['J']:.6g} ± {last.get('J_stderr') or 0:.3g}")
    if result.evaluations:
        ev = result.evaluations[-1]
        console.print(f"last evaluation: mean return {ev['mean_return']:.6g} over {ev['episodes']} episodes"
                      + (f"; target {config.target_return:g} reached at iteration {result.solved_at}"
                         if result.solved_at is not None else ""))
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
