"""One schema for every training setting: command-line options, TOML keys and saved configs (docs/architecture.md).

Each setting is an :class:`Option` whose name is both the long command-line option (``--max-kl``) and the TOML
key (``max-kl``; ``max_kl`` is accepted too). The same name means the same thing for every problem — a finite
model (``covariant train MODEL``), a Gymnasium environment (``covariant train --env ID``) and Tetris
(``covariant tetris train``) — with defaults that may differ by problem. :func:`resolve` merges a config file
and the flags given (flags win), checks every value's type and range with a one-line error naming the setting,
and fills the defaults; the resolved settings a run saves (:func:`to_toml`) are accepted back by ``--config``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["OPTIONS", "PROBLEMS", "RENAMED", "TETRIS_FEATURES", "Option", "load_config_file", "options_for",
           "parse_step", "renamed_settings", "resolve", "to_toml"]

PROBLEMS: tuple[str, ...] = ("model", "env", "tetris")
"""What a run trains on: a finite model, a Gymnasium environment, or Tetris."""


@dataclass(frozen=True)
class Option:
    """One setting. ``kind`` is ``int``, ``float``, ``str``, ``bool``, ``step`` (RULE[:SIZE]), ``vector`` (numbers,
    or a file of them) or ``table`` (TOML only). ``default`` is a value or a mapping problem → value; ``choices``
    may also be per problem. ``minimum`` bounds numbers (``exclusive`` for > rather than ≥)."""

    name: str
    kind: str
    help: str
    default: Any = None
    choices: tuple[str, ...] | dict[str, tuple[str, ...]] | None = None
    problems: tuple[str, ...] = PROBLEMS
    minimum: float | None = None
    exclusive: bool = False
    maximum: float | None = None
    cli: bool = True
    metavar: str | None = None

    @property
    def key(self) -> str:
        """The Python name (``max_kl``)."""
        return self.name.replace("-", "_")

    def default_for(self, problem: str) -> Any:
        return self.default.get(problem) if isinstance(self.default, dict) else self.default

    def choices_for(self, problem: str) -> tuple[str, ...] | None:
        return self.choices.get(problem) if isinstance(self.choices, dict) else self.choices


_o = Option

TETRIS_FEATURES: tuple[str, ...] = ("bt22", "dellacherie", "bcts")
"""The Tetris afterstate feature sets (``covariant.tetris.features.FEATURE_SETS``; a test checks they agree)."""

OPTIONS: tuple[Option, ...] = (
    _o("model", "str", "a .json/.toml model file or a built-in name", problems=("model",), cli=False),
    _o("env", "str", "a registered Gymnasium environment id (e.g. CartPole-v1, covariant/LQR-v0) (default: none, train MODEL)", problems=("env",),
       metavar="ID"), _o("problem", "str", "what is trained", choices=PROBLEMS, cli=False),
    _o("method", "str", "direction: natural (G⁺g), vanilla (g), enac (episodic natural actor-critic) or nac "
       "(LSTD-Q(λ) natural actor-critic)", "natural", choices=("vanilla", "natural", "enac", "nac")),
    _o("objective", "str", "objective", {"model": "average", "env": "finite", "tetris": "finite"},
       choices=("finite", "average", "discounted")),
    _o("horizon", "int", "sampled path length (T of the finite objective); default: the objective's (finite model), "
       "the time limit (environment)", minimum=1, problems=("model", "env")),
    _o("discount", "float", "γ of the discounted objective, in [0, 1) (no default: required by --objective discounted)", minimum=0.0, maximum=1.0),
    _o("termination", "str", "discounted objective: truncate at the horizon with γᵗ weights, or end each path with "
       "probability 1 − γ", "horizon", choices=("horizon", "geometric")),
    _o("iterations", "int", "number of steps", {"model": 100, "env": 100, "tetris": 50}, minimum=0),
    _o("episodes", "int", "paths (episodes, games) per iteration", 100, minimum=2),
    _o("batch-steps", "int", "environment: each iteration's batch is the fewest episodes, in order, with at least "
       "this many env-steps in all (and at least 2), instead of a fixed number (default: none, episodes)", minimum=2,
       problems=("env",), metavar="N"),
    _o("batch-end", "str", "batch-steps: where each batch ends: after the episode that reaches N env-steps (whole); "
       "exactly at N, as TRPO's fixed rollouts, the episode that reaches N cut there and continued by V at the "
       "observation it is cut at (cut); or exactly at N, N / num-envs steps of each copy, whose episodes run on into "
       "the next batch, as TRPO's and PPO's rollouts (continue); cut and continue need "
       "truncation bootstrap", "whole", choices=("whole", "cut", "continue"), problems=("env",)),
    _o("step", "step", "step rule backtracking, constant or metric-length with its size α or ε "
       "(e.g. backtracking:0.05, or a bare size)",
       {"model": "backtracking:0.02", "env": "backtracking:0.05", "tetris": "metric-length:0.2"},
       metavar="RULE[:SIZE]"),
    _o("max-kl", "float", "backtracking: bound on the sampled KL (default ε²)", minimum=0.0, exclusive=True),
    _o("max-backtracks", "int", "backtracking: trials", 10, minimum=0),
    _o("shrink", "float", "backtracking: shrink factor in (0, 1)", 0.5, minimum=0.0, exclusive=True, maximum=1.0),
    _o("estimator", "str", "gradient estimator", "gpomdp", choices=("reinforce", "gpomdp")),
    _o("baseline", "str", "baseline (mean: per time step for GPOMDP; constant: one number; value: a fitted V(o, t) "
       "with GAE(λ), environments)",
       {"model": "mean", "env": "mean", "tetris": "constant"}, choices=("none", "mean", "constant", "optimal", "value")),
    _o("gae-lambda", "float", "baseline value: GAE's λ in [0, 1] (1: unbiased)", 1.0, minimum=0.0, maximum=1.0),
    _o("centre-advantages", "bool", "baseline value: subtract the batch's mean advantage over its visited steps as "
       "well (one constant baseline on top of V, as TRPO's normalised advantages)", False, problems=("env",)),
    _o("truncation", "str", "baseline value: a path cut at the time limit (not terminated) ends there (end: the "
       "finite objective, V takes t/T), or continues by β·V of its final observation (bootstrap: the time limit is "
       "the sampler's cut, not the task's; V takes the observation alone)", "end", choices=("end", "bootstrap"),
       problems=("env",)),
    _o("value-function", "str", "baseline value: V's model, linear (features of the observation and time, fitted "
       "on the batch with two folds) or mlp:H1,H2,... (a network of the observation and time, fitted on each "
       "batch and used on the next; needs torch)", "linear", problems=("env",), metavar="linear|mlp:H1,H2,..."),
    _o("value-epochs", "int", "value-function mlp: passes of Adam over each batch", 10, minimum=0, problems=("env",)),
    _o("value-lr", "float", "value-function mlp: Adam's learning rate", 1e-3, minimum=0.0, exclusive=True,
       problems=("env",)),
    _o("value-minibatch", "int", "value-function mlp: steps per Adam minibatch", 128, minimum=1, problems=("env",)),
    _o("value-targets", "str", "value-function mlp: fit the λ-returns PopArt-normalised (popart) or as they are "
       "(raw, TRPO's critic)", "popart", choices=("popart", "raw"), problems=("env",)),
    _o("value-adam", "str", "value-function mlp: a fresh Adam for each fit (reset) or one Adam for the run, its "
       "moments carried from fit to fit (keep, TRPO's critic)", "reset", choices=("reset", "keep"), problems=("env",)),
    _o("value-inputs", "str", "value-function mlp: the observations as they are (raw) or standardised by the "
       "running mean and deviation of every batch fitted so far (normalised, as sb3's VecNormalize)", "raw",
       choices=("raw", "normalised"), problems=("env",)),
    _o("metric", "str", "metric estimator", "per-step", choices=("per-step", "algorithm1")),
    _o("metric-scale", "str", "path: the path metric; step: normalised per visited step (TRPO's mean KL)",
       {"model": "path", "env": "path", "tetris": "step"}, choices=("path", "step")),
    _o("beta", "float", "GPOMDP's trace factor in [0, 1] (default 0.95 for the average reward, else 1)",
       minimum=0.0, maximum=1.0),
    _o("solver", "str", "linear solver for G⁺g", "auto", choices=("auto", "pinv", "cholesky", "cg", "woodbury")),
    _o("damping", "float", "metric damping δ: solve (G + δI)x = g", 0.0, minimum=0.0),
    _o("damped-length", "bool", "measure the step's metric length (and the backtracking's) in G + δI, the damped "
       "metric the direction is solved with, as TRPO's step size does, not in G (§2.4)", False),
    _o("relative-damping", "float", "add ρ·λ_max(G) to the damping (λ_max by Lanczos, each iteration) (default: "
       "1e-4 for a network policy's per-step metric with --damping 0, else 0)", minimum=0.0, metavar="RHO"),
    _o("tol", "float", "CG relative tolerance (default: 1e-10, or 1e-4 with network-dtype float32)", minimum=0.0,
       exclusive=True),
    _o("max-iter", "int", "CG iteration limit (default min(10n, 1000))", minimum=1),
    _o("cg-truncated", "bool", "natural: a CG solve stopped at --max-iter still gives the direction (truncated CG, "
       "TRPO's at its 15 iterations), recorded as not converged; without it the step is refused", False),
    _o("critic-lambda", "float", "nac: the critic's trace λ in [0, 1]", 0.0, minimum=0.0, maximum=1.0),
    _o("enac-start-features", "str", "enac: critic of the start, constant or start-state", "constant",
       choices=("constant", "start-state")), _o("scale", "float", "softmax scale λ", 1.0, problems=("model", "env")),
    _o("theta", "vector", "start parameters: v1,v2,…, or a theta.json / weights file (Tetris: or a committed "
       "weights name) (default: zeros)", metavar="THETA"), _o("seed", "int", "seed of the run's random streams", 0, minimum=0),
    _o("backend", "str", "where paths are sampled: local or ray", "local", choices=("local", "ray")),
    _o("kernel", "str", "finite model: the path kernel (identical paths)", "numpy", choices=("numpy", "numba"),
       problems=("model",)), _o("workers", "int", "ray: tasks per batch (default: the cluster's CPUs)", minimum=1),
    _o("ray-address", "str", "ray: join this cluster (auto, or ray://HEAD:10001) (default: start a local one)"),
    _o("gather", "str", "what the sampler returns: paths, per-path statistics (sums only; Tetris always), or auto: "
       "statistics wherever the settings allow, else paths (the same numbers either way)",
       {"model": "auto", "env": "auto", "tetris": "statistics"},
       choices={"model": ("auto", "paths", "statistics"), "env": ("auto", "paths", "statistics"),
                "tetris": ("statistics",)}),
    _o("checkpoint-every", "int", "write a checkpoint into OUT/checkpoint every K iterations (and after the last; "
       "0: never)", 0, minimum=0, metavar="K"),
    _o("tensorboard", "bool", "write TensorBoard event files into OUT/tensorboard while the run goes on (default: "
       "when the tensorboard package is installed)"),
    _o("no-exact", "bool", "do not record the exact J of each iterate", False, problems=("model", "env")),
    _o("out", "str", "output folder (no default: required, here or in the config file)", metavar="DIR"),
    # Gymnasium environments
    _o("env-kwargs", "table", "keyword arguments of the environment (TOML table)", problems=("env",), cli=False),
    _o("features", "str", "environment: observation features identity[:std], polynomial:DEGREE or "
       "fourier:COUNT[:BANDWIDTH[:std]] (BANDWIDTH one number or one per observation entry, comma-separated; "
       "std: in units of each entry's standard deviation over 2000 random-action steps, identity:std also centred "
       "by its mean); Tetris: the afterstate "
       "feature set",
       {"env": "identity", "tetris": "bcts"}, choices={"tetris": TETRIS_FEATURES}, problems=("env", "tetris")),
    _o("policy", "str", "policy class NAME[:ARGS]: finite model tabular (memoryless), window:K (the last K "
       "observations) or fsc:M (an M-node finite-state controller); environment linear (over the features) or "
       "mlp:H1,H2,... (a PyTorch network with these hidden widths; needs torch)", {"model": "tabular", "env": "linear"},
       problems=("model", "env"), metavar="NAME[:ARGS]"),
    _o("activation", "str", "mlp policy and value function: the hidden layers' activation", "tanh",
       choices=("tanh", "relu", "sigmoid", "elu"), problems=("env",)),
    _o("policy-inputs", "str", "mlp policy: its steps taken on the features as they are (raw) or on the features "
       "standardised by their running mean and deviation (normalised, as sb3's VecNormalize: from 2000 "
       "random-action steps, then every batch; the first layer starts on standardised inputs, and θ stays the "
       "raw-input network, so a move of the moments never changes π; features identity)", "raw",
       choices=("raw", "normalised"),
       problems=("env",)),
    _o("network-dtype", "str", "mlp policy and value function: the networks' floating-point type (float32: the "
       "matrix products run 2–3× faster on CPUs with slow float64; θ, the solvers and the records stay float64)",
       "float64", choices=("float64", "float32"), problems=("env",)),
    _o("torch-threads", "int", "mlp policy: torch's intra-op threads (1 suits small networks on a busy machine)", 1,
       minimum=1, problems=("env",)),
    _o("bias", "bool", "append a constant feature 1", False, problems=("env",)),
    _o("num-envs", "int", "environment copies run side by side", 8, minimum=1, problems=("env",)),
    _o("rollout", "str", "environment: auto (a compiled rollout where covariant has one for the env and policy, the "
       "same episodes) or gymnasium (always step the Gymnasium vector env)", "auto", choices=("auto", "gymnasium"),
       problems=("env",)),
    _o("init-log-std", "float", "Box actions: log σ at the start", 0.0, problems=("env",)),
    _o("fixed-std", "bool", "Box actions: keep σ fixed", False, problems=("env",)),
    _o("mean-scale", "float", "Box actions: scale s₁ of the gain", 1.0, problems=("env",)),
    _o("log-std-scale", "float", "Box actions: scale s₂ of log σ", 1.0, problems=("env",)),
    _o("eval-episodes", "int", "episodes (games) per evaluation (0: none)", {"env": 0, "tetris": 0}, minimum=0,
       problems=("env", "tetris")),
    _o("eval-every", "int", "iterations between evaluations (0: only after the last)", 0, minimum=0,
       problems=("env", "tetris")),
    _o("eval-greedy", "bool", "evaluate the policy's mode instead of sampling", {"env": False, "tetris": True},
       problems=("env", "tetris")),
    _o("target-return", "float", "stop once an evaluation's mean return reaches this (default: never stop early)", problems=("env", "tetris")),
    # Tetris
    _o("board", "str", "board WIDTHxHEIGHT", "10x20", problems=("tetris",)),
    _o("max-pieces", "int", "cut each training game after this many pieces (0: play to the end)", 0, minimum=0,
       problems=("tetris",)),
    _o("eval-board", "str", "board of the evaluation games (default: --board)", problems=("tetris",)),
    _o("eval-max-pieces", "int", "cut evaluation games after this many pieces (0: never)", 0, minimum=0,
       problems=("tetris",)), )

_BY_NAME = {o.name: o for o in OPTIONS}

RENAMED: dict[str, tuple[str, str]] = {"batch-cut": ("batch-end", "cut"), "batch-continue": ("batch-end", "continue")}
"""Settings of 0.1.0 that one option with a value replaced (2026-12-25): the two batch-end switches. A config file
or flag that names one is refused with its replacement; a checkpoint's settings are carried over
(:func:`renamed_settings`)."""


def renamed_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """``settings`` with each :data:`RENAMED` switch replaced by its option's value (a true switch sets it; a false
    one is dropped): how a checkpoint or saved agent written before the rename is read."""
    out = {k: v for k, v in settings.items() if k not in RENAMED}
    for old, (name, value) in RENAMED.items():
        if settings.get(old) is True:
            if out.get(name, value) != value:
                raise ValueError(f"{old}: set beside {name} = {out[name]!r}; the two cannot both hold")
            out[name] = value
    return out


def option_default(name: str, problem: str) -> Any:
    """The default of the option ``name`` (its option name, ``max-kl``) for ``problem``."""
    return _BY_NAME[name].default_for(problem)


def options_for(problem: str) -> tuple[Option, ...]:
    """The options that apply to ``problem``."""
    return tuple(o for o in OPTIONS if problem in o.problems)


def parse_step(text: Any) -> tuple[str | None, float | None]:
    """``RULE``, ``RULE:SIZE`` or a bare ``SIZE`` → (rule or None, size or None)."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return None, _finite_positive(float(text), "step")
    if not isinstance(text, str):
        raise ValueError(f"step: expected RULE[:SIZE] or a size, got {text!r}")
    try:
        return None, _finite_positive(float(text), "step")
    except ValueError as exc:
        if "step:" in str(exc):
            raise
    rule, _, size = text.partition(":")
    rules = ("constant", "metric-length", "backtracking")
    if rule not in rules:
        raise ValueError(f"step: unknown rule '{rule}' (choose from {', '.join(rules)}, optionally with :SIZE, or "
                         "give just a size)")
    if not size:
        return rule, None
    try:
        value = float(size)
    except ValueError:
        raise ValueError(f"step: size '{size}' is not a number") from None
    return rule, _finite_positive(value, "step")


def parse_model_spec(spec: Any, option: str, context: str = "") -> tuple[str, tuple[int, ...]]:
    """A policy's or value function's model (``policy``, ``value-function``): ``linear`` → ("linear", ());
    ``mlp:64,64`` → ("mlp", (64, 64)); anything else a ValueError naming ``option`` (``context`` follows the
    spec in the message of an unknown kind)."""
    name, _, args = str(spec).partition(":")
    if name == "linear" and not args:
        return "linear", ()
    if name == "mlp":
        try:
            hidden = tuple(int(a) for a in args.split(",")) if args else ()
        except ValueError:
            hidden = (0,)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"{option}: expected mlp:H1,H2,... with widths >= 1 (e.g. mlp:64,64), got '{spec}'")
        return "mlp", hidden
    raise ValueError(f"{option}: unknown '{spec}'{context} (choose linear or mlp:H1,H2,...)")


def parse_policy_spec(spec: str) -> tuple[str, tuple[int, ...]]:
    """``linear`` → ("linear", ()); ``mlp:64,64`` → ("mlp", (64, 64)); anything else a ValueError naming ``policy``
    (read without torch: :func:`parse_model_spec`)."""
    return parse_model_spec(spec, "policy", " for an environment")


def _finite_positive(value: float, field: str) -> float:
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{field}: the size must be a finite number > 0, got {value:g}")
    return value


def _check(option: Option, value: Any, problem: str) -> Any:
    """``value`` checked against the option's kind, range and choices; a ValueError naming the setting."""
    name, kind = option.name, option.kind
    if value is None:
        return None
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{name}: expected true or false, got {value!r}")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name}: expected an integer, got {value!r}")
    elif kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name}: must be finite, got {value}")
    elif kind == "str":
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"{name}: expected a non-empty string, got {value!r}")
    elif kind == "step":
        parse_step(value)
        return value if isinstance(value, str) else float(value)
    elif kind == "vector":
        if isinstance(value, list):
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
                raise ValueError(f"{name}: expected a list of finite numbers")
            return [float(v) for v in value]
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"{name}: expected numbers v1,v2,… or a file, got {value!r}")
    elif kind == "table":
        if not isinstance(value, dict):
            raise ValueError(f"{name}: expected a table of keyword arguments, got {type(value).__name__}")
        return value
    if kind in ("int", "float"):
        low, high = option.minimum, option.maximum
        if low is not None and (value < low or (option.exclusive and value == low)):
            raise ValueError(f"{name}: must be {'>' if option.exclusive else '>='} {low:g}, got {value!r}")
        if high is not None and value >= high and name in ("discount", "shrink"):
            raise ValueError(f"{name}: must be < {high:g}, got {value!r}")
        if high is not None and value > high:
            raise ValueError(f"{name}: must be <= {high:g}, got {value!r}")
    choices = option.choices_for(problem)
    if choices is not None and value not in choices:
        raise ValueError(f"{name}: unknown '{value}' (choose from {', '.join(choices)})")
    return value


def load_config_file(path: str | Path) -> dict[str, Any]:
    """The settings of a TOML file, keys normalised to the option names; a ValueError naming the file."""
    from covariant.io import read_input
    raw = read_input(path, "config")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"config: '{path}' is not valid TOML ({exc})") from None
    return {str(k).replace("_", "-"): v for k, v in data.items()}


def infer_problem(settings: dict[str, Any]) -> str:
    """The problem ``settings`` (option names as keys) pose: their ``problem`` when given (Tetris says so), else a
    Gymnasium environment when ``env`` is given, else a finite model."""
    if settings.get("problem") is not None:
        return str(settings["problem"])
    return "env" if settings.get("env") is not None else "model"


def resolve(problem: str, file_settings: dict[str, Any] | None, flags: dict[str, Any],
            source: str = "config") -> dict[str, Any]:
    """The settings of a run: defaults < the config file < the flags given (None means not given).

    Keys are option names; an unknown key, or one that does not apply to ``problem``, is an error naming it."""
    if problem not in PROBLEMS:
        raise ValueError(f"problem: unknown {problem!r} (choose from {', '.join(PROBLEMS)})")
    merged: dict[str, Any] = {}
    for origin, values in ((source, file_settings or {}), ("flags", flags)):
        for raw_key, value in values.items():
            key = str(raw_key).replace("_", "-")
            option = _BY_NAME.get(key)
            if option is None and key in RENAMED:
                name, value = RENAMED[key]
                raise ValueError(f"{origin}: '{raw_key}' was replaced by {name} = \"{value}\"")
            if option is None:
                known = ", ".join(sorted(o.name for o in options_for(problem)))
                raise ValueError(f"{origin}: unknown setting '{raw_key}' (known: {known})")
            if value is None:
                continue
            if problem not in option.problems:
                raise ValueError(f"{key}: does not apply to {_PROBLEM_NAMES[problem]}")
            merged[key] = value
    return {"problem": problem, **{o.name: _check(o, merged.get(o.name, o.default_for(problem)), problem)
                                   for o in options_for(problem) if o.name != "problem"}}


_PROBLEM_NAMES = {"model": "a finite model", "env": "a Gymnasium environment", "tetris": "Tetris"}


def to_toml(settings: dict[str, Any]) -> str:
    """The resolved settings as TOML (None values dropped: TOML has no null)."""
    import tomli_w
    return tomli_w.dumps({k: v for k, v in settings.items() if v is not None})
