"""Training from settings: what ``covariant train`` and ``covariant tetris train`` run, callable from Python too.

:func:`train` resolves the settings (:mod:`covariant.config`), builds the run (:mod:`covariant.problems`) and
runs the one loop (:func:`covariant.loop.run`), with checkpoints when asked; :func:`resume` continues a run from
its checkpoint, bit-identical to an unbroken run.

    from covariant.training import train
    result = train(model="two-state", objective="finite", horizon=20, iterations=10, episodes=20, seed=0)
    result.theta, result.history[-1]["J"]
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from covariant.checkpoint import Checkpoint, checkpoint_dir, load_checkpoint, save_checkpoint
from covariant.config import infer_problem, resolve
from covariant.loop import Callback, LoopState, TrainState, run
from covariant.problems import RunParts, build_run

__all__ = ["TrainingResult", "resume", "settings_from", "train"]


@dataclass(frozen=True)
class TrainingResult:
    """The final θ, one record per iteration, the resolved settings, evaluations, and the exact J at the end."""

    theta: NDArray[np.float64]
    history: tuple[dict[str, Any], ...]
    settings: dict[str, Any]
    evaluations: tuple[dict[str, Any], ...] = ()
    final_exact_J: float | None = None
    stopped_early: bool = False
    parts: RunParts | None = field(default=None, repr=False, compare=False)

    @property
    def solved_at(self) -> int | None:
        """The iteration whose evaluation reached ``target-return``, if one did."""
        return next((int(record["iteration"]) for record in self.history if record.get("target_reached")), None)


def settings_from(options: dict[str, Any], file_settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """Resolved settings from option values (``max_kl`` or ``max-kl``); the problem is Tetris when ``problem`` says
    so, an environment when ``env`` is given, else the finite model ``model``."""
    given = {k.replace("_", "-"): v for k, v in options.items()}
    merged = {**{k.replace("_", "-"): v for k, v in (file_settings or {}).items()}, **given}
    problem = infer_problem(merged)
    if problem == "model" and merged.get("model") is None:
        raise ValueError("model: give MODEL on the command line or `model` in the config file")
    if problem == "model" and merged.get("objective") is None and isinstance(merged["model"], str):  # posed with γ
        from covariant.models import load_model
        gamma = load_model(merged["model"]).discount
        if gamma is not None:
            given = {**given, "objective": "discounted", "discount": merged.get("discount", gamma)}
    file_only = {k: v for k, v in (file_settings or {}).items() if k.replace("_", "-") != "problem"}
    return resolve(problem, file_only, {k: v for k, v in given.items() if k != "problem"})


def _checkpointing(settings: dict[str, Any], parts: RunParts, run_id: str | None) -> list[Callback]:
    every = settings["checkpoint-every"]
    if not every or not settings.get("out"):
        return []
    folder = checkpoint_dir(settings["out"])

    def save(state: LoopState) -> None:
        if (state.iteration + 1) % every == 0 or state.finished:
            save_checkpoint(folder, state.train_state(), settings, parts.fingerprint, run_id)

    return [save]


def _tensorboard(settings: dict[str, Any], start: TrainState | None) -> list[Any]:
    """The live TensorBoard log of a run with an output folder (:mod:`covariant.tensorboard`); resuming, it is
    rebuilt from the checkpoint's history."""
    from covariant.tensorboard import TENSORBOARD_DIR, TensorBoardLog, wants_tensorboard
    if not wants_tensorboard(settings):
        return []
    return [TensorBoardLog(Path(settings["out"]) / TENSORBOARD_DIR, start.history if start is not None else ())]


def train(settings: dict[str, Any] | None = None, *, callbacks: Iterable[Callback] = (),
          start: TrainState | None = None, parts: RunParts | None = None, run_id: str | None = None,
          **options: Any) -> TrainingResult:
    """Train from resolved ``settings`` or from option values (module docstring); ``callbacks`` run after each
    iteration (after the evaluation and before the checkpoint); ``start`` continues from a state; ``parts``, if
    already built from these settings (:func:`covariant.problems.build_run`), are used as they are; ``run_id``
    marks the checkpoints as those of one run folder (:mod:`covariant.outputs`)."""
    if settings is None:
        settings = settings_from(options)
    elif options:
        raise ValueError("train: give resolved settings or option values, not both")
    parts = build_run(settings) if parts is None else parts
    logs: list[Any] = []
    try:
        if start is not None and (start.theta.size != parts.policy.n_params or start.iteration > parts.iterations):
            raise ValueError(f"checkpoint: does not fit its settings ({parts.policy.n_params} parameters, "
                             f"{parts.iterations} iterations)")
        logs = _tensorboard(settings, start)
        hooks = [*parts.callbacks, *logs, *callbacks, *_checkpointing(settings, parts, run_id)]
        result = run(parts.source, parts.policy, parts.theta0, parts.update, parts.iterations, seed=parts.seed,
                     callbacks=hooks, start=start, exact_value=parts.exact_value)
    finally:
        parts.close()
        for log in logs:
            log.close()
    evaluations = [dict(e) for e in parts.evaluations]
    if start is not None:  # evaluations before the resume live in the history only
        evaluations = [{"iteration": h["iteration"], "mean_return": h["eval_return"], "stderr": h.get("eval_stderr")}
                       for h in start.history if "eval_return" in h] + evaluations
    return TrainingResult(theta=result.theta, history=result.history, settings=settings,
                          evaluations=tuple(evaluations), final_exact_J=result.final_exact_J,
                          stopped_early=result.stopped_early, parts=parts)


def resume(directory: str | Path, callbacks: Iterable[Callback] = (),
           checkpoint: Checkpoint | None = None) -> tuple[TrainingResult, Checkpoint]:
    """Continue the run whose output (or checkpoint) folder is ``directory`` with its own settings; outputs go to
    the folder the checkpoint sits in. ``checkpoint``, if already loaded from ``directory``, is used as it is."""
    checkpoint = load_checkpoint(directory) if checkpoint is None else checkpoint
    settings = dict(checkpoint.settings)
    if checkpoint.path.parent.name == "checkpoint":
        settings["out"] = str(checkpoint.path.parent.parent)
    parts = build_run(settings)
    if parts.fingerprint != checkpoint.problem_sha256:
        parts.close()
        raise ValueError(f"resume: the problem '{parts.label}' is not the one checkpoint '{checkpoint.path}' was "
                         "written for")
    return train(settings, callbacks=callbacks, start=checkpoint.state, parts=parts,
                 run_id=checkpoint.run_id), checkpoint
