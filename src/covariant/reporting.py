"""Training outputs: the per-iteration history, the final parameters, the resolved config and a learning curve.

Every file is written atomically (:mod:`covariant.io`), so an interrupted run never leaves a half-written file
over an earlier one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from matplotlib.figure import Figure

from covariant.algorithms.train import TrainResult
from covariant.io import atomic_write, atomic_write_json, atomic_write_text, ensure_output_dir

__all__ = ["plot_learning_curve", "write_training_outputs"]


def plot_learning_curve(result: TrainResult, title: str = "") -> Figure:
    """J against iteration and against samples (estimated J with ±2 standard errors, and the exact J if known)."""
    history = result.history
    it = np.array([h["iteration"] for h in history])
    samples = np.array([h["total_steps"] - h["steps"] for h in history])  # samples spent before this θ
    J = np.array([h["J"] for h in history])
    se = np.array([h["J_stderr"] if h["J_stderr"] is not None else np.nan for h in history])
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for ax, x, label in ((axes[0], it, "iteration"), (axes[1], samples, "environment steps sampled")):
        ax.plot(x, J, color="tab:blue", label="estimated J")
        ax.fill_between(x, J - 2 * se, J + 2 * se, color="tab:blue", alpha=0.2, label="±2 s.e.")
        if history and "exact_J" in history[0]:
            ax.plot(x, [np.nan if h["exact_J"] is None else h["exact_J"] for h in history], color="k", linestyle="--", label="exact J")
        ax.set_xlabel(label)
        ax.set_ylabel("J")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title or f"{result.config.method} gradient, {result.config.step_rule} step")
    return fig


def write_training_outputs(result: TrainResult, out_dir: str | Path, config: dict[str, Any]) -> dict[str, Path]:
    """Write ``history.jsonl``, ``theta.json``, ``config.toml`` and ``learning.png`` into ``out_dir``."""
    out = ensure_output_dir(out_dir)
    paths = {"history": out / "history.jsonl", "theta": out / "theta.json", "config": out / "config.toml",
             "plot": out / "learning.png"}
    lines = "".join(json.dumps(h, allow_nan=False) + "\n" for h in result.history)
    atomic_write_text(paths["history"], lines)
    final = result.history[-1] if result.history else {}
    atomic_write_json(paths["theta"], {"theta": result.theta.tolist(),
                                       "final_J_estimate": final.get("J"),
                                       "final_exact_J": result.final_exact_J,
                                       "iterations": len(result.history)})
    atomic_write_text(paths["config"], tomli_w.dumps({k: v for k, v in config.items() if v is not None}))
    fig = plot_learning_curve(result)
    atomic_write(paths["plot"], lambda handle: fig.savefig(handle, format="png", dpi=110, bbox_inches="tight"))
    return paths
