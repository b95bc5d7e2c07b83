"""``covariant train`` and ``covariant tetris train``: one runner for every problem (settings, progress, outputs)."""

from __future__ import annotations

import argparse
import re
from collections import Counter
from pathlib import Path
from typing import Any

from covariant.cli.options import (
    add_training_options,
    apply_caps,
    flag_values,
    format_estimate,
    json_line,
    progress,
    shown,
)
from covariant.config import load_config_file

__all__ = ["add_model_train_parser", "add_train_parser", "run_train"]

_DESCRIPTION = ("Sampled policy search — vanilla or natural gradient, eNAC or NAC, any step rule — writing the "
                "history, final θ, resolved settings and a learning curve to --out. Every option can come from a TOML "
                "file (--config; keys are the option names); flags override it; a run's config.toml is accepted back.")


def add_train_parser(sub: Any, name: str, problems: tuple[str, ...], help_text: str) -> argparse.ArgumentParser:
    """The ``train`` parser for ``problems`` (``model`` and ``env``, or ``tetris``)."""
    t = sub.add_parser(name, help=help_text, description=_DESCRIPTION)
    if "model" in problems:
        t.add_argument("model", metavar="MODEL", nargs="?", default=None,
                       help="a .json/.toml model file or a built-in name (or `model` in the config file); "
                       "or give --env ID")
    t.add_argument("--config", default=None, metavar="FILE",
                   help="TOML file of settings (default: none, only the flags and the defaults)")
    t.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run whose output (or checkpoint) folder is DIR; its settings are reused "
                   "(default: a new run)")
    t.add_argument("--overwrite", action="store_true",
                   help="replace the contents of a non-empty --out folder (kept until the new outputs are in place)")
    t.add_argument("--json", action="store_true", help="print the last record as JSON instead of a summary")
    add_training_options(t, problems)
    t.set_defaults(train_problems=problems, handler=run_train)
    return t


def add_model_train_parser(sub: Any, name: str, summary: str) -> argparse.ArgumentParser:
    """``covariant train`` (a finite model or a Gymnasium environment)."""
    return add_train_parser(sub, name, ("model", "env"), summary)


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    from covariant.training import settings_from
    flags = flag_values(args)
    if getattr(args, "model", None) is not None:
        flags["model"] = args.model
    file_settings = load_config_file(args.config) if args.config is not None else None
    if args.train_problems == ("tetris",):
        flags["problem"] = "tetris"
        if file_settings is not None and file_settings.get("problem", "tetris") != "tetris":
            raise ValueError(f"config: '{args.config}' is not a Tetris run (problem = {file_settings['problem']!r})")
    settings = settings_from(flags, file_settings)
    apply_caps(settings)
    if settings.get("out") is None:
        raise ValueError("out: give --out DIR on the command line or `out` in the config file")
    return settings


def refusals_line(history: list[dict[str, Any]]) -> str | None:
    """One line on the steps a run refused — how many, and the most frequent reason — or None when it refused none.
    An unconverged solve refuses its step (solvers: no truncated solve is applied), so then the line says which
    options give the solver room: a run whose ``--max-iter`` is below what CG needs otherwise learns nothing
    silently."""
    # grouped without the figures in parentheses at the end (a residual, a KL), which differ from step to step
    reasons = Counter(re.sub(r"\s*\([^()]*\)$", "", str(h.get("reason") or "no reason recorded"))
                      for h in history if not h.get("accepted"))
    if not reasons:
        return None
    reason, count = reasons.most_common(1)[0]
    refused = sum(reasons.values())
    hint = ("; give the solver room (--max-iter, --tol) or damping (--damping)"
            if reason.startswith("solver ") and "converge" in reason else "")
    often = f" (most often, {count} of them)" if count < refused else ""
    return f"{refused} of {len(history)} steps refused{often}: {reason}{hint}"


def _weights_document(result: Any) -> dict[str, Any]:
    from covariant.tetris.board import parse_board_size
    from covariant.tetris.features import feature_names
    s, history = result.settings, result.history
    return {"features": s["features"], "train_board": s["board"],
            "feature_names": list(feature_names(s["features"], parse_board_size(s["board"])[0])),
            "weights": result.theta.tolist(), "method": s["method"], "iterations": len(history),
            "games_per_iteration": s["episodes"], "total_games": sum(h.get("episodes", 0) for h in history),
            "total_pieces": sum(h.get("pieces", 0) for h in history),
            "wall_time_s": round(float((history[-1] if history else {}).get("wall_time_total") or 0.0), 3),
            "seed": s["seed"], "config": s}


def run_train(args: argparse.Namespace, console: Any) -> int:
    """Train, with a progress bar, write the outputs and print a summary (or the last record with ``--json``)."""
    from covariant.outputs import open_for_resume, prepare_run_folder, restore_on_failure
    from covariant.problems import build_run
    if args.resume is not None:
        given = sorted(flag_values(args))
        if given or args.config is not None:  # a MODEL given is among the flags (``model``)
            first = given[0] if given else "config"
            raise ValueError(f"resume: the settings come from the checkpoint; drop --{first}")
        if args.overwrite:
            raise ValueError("overwrite: a resumed run writes into its own folder; drop --overwrite")
        from covariant.checkpoint import load_checkpoint

        checkpoint = load_checkpoint(args.resume)
        done, parts = checkpoint.state.iteration, None
        folder = open_for_resume(checkpoint.run_id, checkpoint.path, done)
        settings = {**checkpoint.settings, "out": str(folder.path)}
    else:
        settings, done = _settings(args), 0
        parts = build_run(settings)  # every setting checked, the model loaded, before anything is written
        try:
            from covariant.tensorboard import wants_tensorboard
            wants_tensorboard(settings)  # --tensorboard without the package: refused before the folder is made
            folder = prepare_run_folder(settings["out"], overwrite=args.overwrite)  # before spending the compute
        except ValueError:
            parts.close()
            raise
    try:
        return _train_into(args, console, folder, settings, parts, done, checkpoint if args.resume else None)
    except BaseException as exc:
        if not isinstance(exc, KeyboardInterrupt):  # an interrupted run keeps its checkpoint, to be resumed
            restore_on_failure(folder)
        raise


def _train_into(args: argparse.Namespace, console: Any, folder: Any, settings: dict[str, Any],
                parts: Any, done: int, checkpoint: Any = None) -> int:
    from covariant.io import atomic_write_json
    from covariant.outputs import commit_outputs
    from covariant.problems import problem_label
    from covariant.reporting import write_outputs
    from covariant.training import resume, train
    label = problem_label(settings)
    with progress(args.json) as bar:
        task = bar.add_task(f"{shown(label)} {settings['method']}", total=settings["iterations"], completed=done,
                            status="")

        def show(state: Any) -> None:
            J = state.record.get("J")
            bar.update(task, advance=1, status="" if J is None else f"J ≈ {J:.4g}")

        if args.resume is not None:
            result, _ = resume(folder.path, callbacks=[show], checkpoint=checkpoint)
        else:
            result = train(settings, callbacks=[show], parts=parts, run_id=folder.run_id)
    settings = result.settings

    def write(stage: Path) -> dict[str, Path]:
        paths = write_outputs(stage, result.history, result.theta, settings, result.final_exact_J,
                              result.evaluations, title=f"{label}: {settings['method']} gradient, step "
                              f"{settings['step']}", run_id=folder.run_id)
        if settings["problem"] == "env" and settings.get("policy", "linear") != "linear" and result.parts is not None:
            from covariant.policies.neural import save_policy  # the network's named weights (npz + JSON, no pickle)
            paths.update(save_policy(stage, result.parts.policy, result.theta))
        if settings["problem"] == "tetris":
            paths["weights"] = atomic_write_json(stage / "weights.json",
                                                 {**_weights_document(result), "run_id": folder.run_id})
        return paths

    paths = commit_outputs(folder, write, iterations=len(result.history))
    last = result.history[-1] if result.history else {}
    if args.json:
        console.file.write(json_line({"final": last, "theta": result.theta.tolist(),
                                       "final_exact_J": result.final_exact_J, "solved_at": result.solved_at,
                                       "files": {k: str(v) for k, v in paths.items()}}))
        return 0
    accepted = sum(bool(h.get("accepted")) for h in result.history)
    if settings.get("batch-steps") is None:
        batch = f"{settings['episodes']} episodes"
    elif settings.get("batch-end") == "continue":
        batch = f"batches of {settings['batch-steps']} steps (episodes run on)"
    elif settings.get("batch-end") == "cut":
        batch = f"batches of {settings['batch-steps']} steps (the last episode cut)"
    else:
        batch = f"batches of ≥ {settings['batch-steps']} steps"
    console.print(f"[bold]{shown(label)}[/bold]: {settings['method']} gradient, step {settings['step']}, "
                  f"{len(result.history)} iterations × {batch} "
                  f"({last.get('total_steps', 0)} steps), {accepted} steps accepted")
    if (refusals := refusals_line(result.history)) is not None:
        from rich.markup import escape
        console.print(f"[yellow]{escape(refusals)}[/yellow]", highlight=False)
    if last.get("J") is not None:
        se, exact = last.get("J_stderr"), result.final_exact_J
        console.print(f"last estimate J = {format_estimate(last['J'], se)}"
                      + (f"; exact J at the final θ = {exact:.6g}" if exact is not None else ""))
    if result.evaluations:
        ev = result.evaluations[-1]
        console.print(f"last evaluation: mean return {ev['mean_return']:.6g}"
                      + (f"; target reached at iteration {result.solved_at}" if result.solved_at is not None else ""))
    console.print("wrote " + ", ".join(shown(str(p)) for p in paths.values()))
    return 0
