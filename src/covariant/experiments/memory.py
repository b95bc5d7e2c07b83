"""Memory on the classic POMDPs (paper §1.1): memoryless vs finite-window vs finite-state controller, vanilla vs
natural (``covariant reproduce memory``).

On each benchmark of :mod:`covariant.pomdps` (discounted, γ = 0.95, from b₀) three policy classes — ``tabular``
(memoryless), ``window:2`` (the last two observations) and ``fsc:M`` (M memory nodes, the benchmark's
:data:`MEMORY_NODES`) — are trained with the vanilla gradient and with the natural gradient G⁺∇J, under the same
step rule (backtracking on the exact path KL, step size ε), from the same random starts θ₀ ~ N(0, σ²) (keyed by
the seed):

* **exact** runs ascend with the exact J, ∇J and metric of the product model (:class:`FiniteOracle`);
* **sampled** runs (the controller only) train from sampled paths through the one pipeline
  (:func:`covariant.training.train`), the exact J of each iterate recorded.

The controller runs from each start twice, from two keyed families drawn from the same normals: the plain
θ₀ ~ N(0, σ²) of the other policies (label ``fsc:M``) and :func:`~covariant.policies.memory.controller_start`'s
*persistent-memory* start (label ``fsc:M+persistent``: nearly uniform actions, memory that stays put with
probability ≈ 0.9), which leaves the region where memory carries no information and no action reads it (there the
gradient couples the two only at second order; heaven/hell, benchmarks/RESULTS.md).

The natural direction is solved with a small damping δ, (G + δI)⁻¹∇J: with δ = 0 a block of G with a tiny weight
or a saturated softmax can put nearly all of the metric-length step in a direction that G measures as short and
the exact path KL as long, so that every backtrack is refused and the run stalls where ∇J ≠ 0 (tiger). Sampled
runs damp by δ = 10⁻², above the sampling error of the metric at 100 episodes (‖Ĝ − G‖₂ ≈ 3·10⁻³ from the
benchmarks' starts, about the median eigenvalue of G): below it Ĝ⁻¹ amplifies the gradient's noise in the
(node, observation) blocks the samples hardly visit (benchmarks/bench_memory_diagnostics.py).

"95 % of the memory optimum" is the first iteration with J ≥ 0.95 J_mem, J_mem > 0 the benchmark's value with memory
(that of its controller in :data:`covariant.pomdps.CONTROLLERS`, or the 4×3 value of its docstring), which every
benchmark's best memoryless value is below; samples are the episodes drawn until then.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from covariant.io import atomic_write, atomic_write_json, ensure_output_dir
from covariant.models import load_model
from covariant.objectives import Objective
from covariant.policies.memory import FiniteStateController, controller_start, finite_policy
from covariant.pomdps import STATED_VALUES
from covariant.samplers.streams import StreamKey

__all__ = ["MEMORY_NODES", "MemoryConfig", "MemoryResult", "memory_value", "run_memory", "write_memory"]

MEMORY_NODES = {"tiger": 4, "t-maze": 2, "load-unload": 2, "heaven-hell": 3, "4x3": 3}
"""Controller size per benchmark: the nodes of its stated controller (4×3: of its best controller found)."""


def memory_value(name: str) -> float:
    """J_mem: the value with memory stated for the benchmark (:data:`covariant.pomdps.STATED_VALUES`)."""
    if name not in STATED_VALUES or STATED_VALUES[name]["with memory"] <= 0:
        raise ValueError(f"benchmarks: '{name}' states no positive value with memory")
    return STATED_VALUES[name]["with memory"]


@dataclass(frozen=True)
class MemoryConfig:
    """``benchmarks`` run; ``iterations`` of each exact run from each of ``starts`` starts θ₀ ~ N(0, ``init_scale``²);
    ``step`` ε of the backtracking rule; ``damping`` δ of the exact natural direction and ``sampled_damping`` of
    the sampled one; the controller's start ``families`` (``plain``; ``persistent``, with ``persistence`` and
    action logits ~ N(0, ``persistent_action_scale``²)); ``sampled_iterations`` × ``episodes`` of each sampled
    controller run (0 skips them), one per start and family; ``seed`` of the starts and the sampled paths; ``level`` of the target (module docstring)."""

    benchmarks: tuple[str, ...] = tuple(MEMORY_NODES)
    iterations: int = 150
    starts: int = 3
    init_scale: float = 1.0
    step: float = 0.5
    sampled_iterations: int = 60
    episodes: int = 100
    seed: int = 0
    level: float = 0.95
    damping: float = 1e-4
    sampled_damping: float = 1e-2
    persistence: float = 3.0
    persistent_action_scale: float = 0.1
    families: tuple[str, ...] = ("plain", "persistent")
    methods: tuple[str, ...] = ("vanilla", "natural")

    def __post_init__(self) -> None:
        unknown = [b for b in self.benchmarks if b not in MEMORY_NODES]
        if unknown or not self.benchmarks:
            raise ValueError(f"benchmarks: unknown {unknown} (choose from {', '.join(MEMORY_NODES)})")
        for name in ("iterations", "starts", "episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.sampled_iterations < 0 or not 0 < self.level < 1 or not self.step > 0 or not self.init_scale >= 0:
            raise ValueError("sampled-iterations >= 0, 0 < level < 1, step > 0 and init-scale >= 0 are needed")
        if not (self.damping >= 0 and self.sampled_damping >= 0 and np.isfinite(self.persistence)
                and self.persistent_action_scale >= 0):
            raise ValueError("damping >= 0, a finite persistence and persistent-action-scale >= 0 are needed")
        if not self.families or any(f not in ("plain", "persistent") for f in self.families):
            raise ValueError(f"families: choose from plain, persistent, got {list(self.families)}")

    def policies(self, benchmark: str) -> tuple[str, ...]:
        return ("tabular", "window:2", f"fsc:{MEMORY_NODES[benchmark]}")


@dataclass(frozen=True)
class MemoryRun:
    """One run: what it was, J per iterate, the iteration (and samples) to the level, or None."""

    benchmark: str
    policy: str
    method: str
    mode: str
    start: int
    values: NDArray[np.float64]
    episodes_per_iteration: int
    target: float

    @property
    def iterations_to_level(self) -> int | None:
        hits = np.flatnonzero(self.values >= self.target)
        return int(hits[0]) if hits.size else None

    def summary(self) -> dict[str, Any]:
        k = self.iterations_to_level
        return {"benchmark": self.benchmark, "policy": self.policy, "method": self.method, "mode": self.mode,
                "start": self.start, "J_start": float(self.values[0]), "J_final": float(self.values[-1]),
                "J_best": float(self.values.max()), "target": self.target, "iterations_to_level": k,
                "samples_to_level": None if k is None or self.mode == "exact" else k * self.episodes_per_iteration}


@dataclass(frozen=True)
class MemoryResult:
    config: MemoryConfig
    memory_values: dict[str, float]
    runs: tuple[MemoryRun, ...] = field(default_factory=tuple)

    def summary(self) -> dict[str, Any]:
        """The content of ``summary.json``: every run, and per (benchmark, policy, mode) the natural/vanilla
        ratios of iterations to the level over the starts where both got there."""
        ratios = []
        keys = sorted({(r.benchmark, r.policy, r.mode) for r in self.runs})
        for b, p, mode in keys:
            pair = {(r.method, r.start): r.iterations_to_level for r in self.runs
                    if (r.benchmark, r.policy, r.mode) == (b, p, mode)}
            both = [pair[("vanilla", s)] / max(pair[("natural", s)], 1) for s in range(self.config.starts)
                    if pair.get(("vanilla", s)) is not None and pair.get(("natural", s)) is not None]
            reached = {m: sum(pair.get((m, s)) is not None for s in range(self.config.starts))
                       for m in self.config.methods}
            ratios.append({"benchmark": b, "policy": p, "mode": mode, "reached": reached,
                           "vanilla_over_natural": [float(x) for x in both]})
        return {"experiment": "memory", "objective": "discounted (γ = 0.95)", "config": asdict(self.config),
                "memory_values": self.memory_values, "runs": [r.summary() for r in self.runs], "ratios": ratios}


def _start(policy: Any, config: MemoryConfig, start: int, family: str = "plain") -> NDArray[np.float64]:
    """θ₀ of ``start``, keyed by (seed, start): N(0, σ²), or for a controller of the ``persistent`` family the
    persistent-memory start from the same normals (module docstring)."""
    rng = np.random.Generator(StreamKey(config.seed, (start,)).bit_generator())
    if isinstance(policy, FiniteStateController) and family == "persistent":
        n_obs, n_actions = policy.n_observations // policy.n_memory, policy.n_actions // policy.n_memory
        return controller_start(n_obs, n_actions, policy.n_memory, rng, action_scale=config.persistent_action_scale,
                                memory_scale=config.init_scale, persistence=config.persistence)
    return config.init_scale * rng.standard_normal(policy.n_params)


def _exact_values(model: Any, policy: Any, theta0: NDArray[np.float64], objective: Objective, method: str,
                  config: MemoryConfig) -> NDArray[np.float64]:
    """J of every iterate of ``config.iterations`` exact steps: the one loop on the exact oracle, the backtracking
    rule, the natural direction damped by ``config.damping``."""
    from covariant.exact.finite import objective_value
    from covariant.exact.oracles import FiniteOracle
    from covariant.loop import run
    from covariant.updates import Update, make_direction, make_step_rule
    update = Update(make_direction(method, damping=config.damping if method == "natural" else 0.0),
                    make_step_rule("backtracking", config.step))
    result = run(FiniteOracle(model, objective), policy, theta0, update, config.iterations)
    return np.array([h["J"] for h in result.history] + [objective_value(model, policy, result.theta, objective)])


def _sampled_values(benchmark: str, spec: str, method: str, theta0: NDArray[np.float64],
                    config: MemoryConfig) -> NDArray[np.float64]:
    from covariant.training import settings_from, train
    result = train(settings_from({"model": benchmark, "policy": spec, "method": method, "iterations": config.sampled_iterations,
                    "episodes": config.episodes, "step": f"backtracking:{config.step!r}", "seed": config.seed,
                    "damping": config.sampled_damping if method == "natural" else 0.0,
                    "theta": theta0.tolist()}))
    return np.array([h["exact_J"] for h in result.history] + [result.final_exact_J], dtype=float)


def run_memory(config: MemoryConfig = MemoryConfig(),
               on_run: Callable[[int], None] | None = None) -> MemoryResult:
    """Every run of the experiment (module docstring); ``on_run(done)`` after each."""
    runs, values = [], {}
    for b in config.benchmarks:
        base = load_model(b)
        objective, J_mem = Objective.discounted(base.discount or 0.95), memory_value(b)
        values[b] = J_mem
        for spec in config.policies(b):
            model, policy = finite_policy(spec, base)
            families = config.families if spec.startswith("fsc") else ("plain",)
            for family in families:
                label = spec if family == "plain" else f"{spec}+{family}"
                for start in range(config.starts):
                    theta0 = _start(policy, config, start, family)
                    for method in config.methods:
                        target = config.level * J_mem
                        runs.append(MemoryRun(b, label, method, "exact", start,
                                              _exact_values(model, policy, theta0, objective, method, config), 0,
                                              target))
                        if config.sampled_iterations and spec.startswith("fsc"):
                            runs.append(MemoryRun(b, label, method, "sampled", start,
                                                  _sampled_values(b, spec, method, theta0, config), config.episodes,
                                                  target))
                        if on_run is not None:
                            on_run(len(runs))
    return MemoryResult(config, values, tuple(runs))


def n_runs(config: MemoryConfig) -> int:
    """How many runs :func:`run_memory` makes (exact and sampled)."""
    per, F = len(config.methods) * config.starts, len(config.families)
    return len(config.benchmarks) * per * (2 + F + (F if config.sampled_iterations else 0))


def memory_figure(result: MemoryResult) -> Any:
    """Per benchmark, J / J_mem against iterations of the exact runs (the best start of each policy and method):
    a matplotlib Figure."""
    from matplotlib.figure import Figure
    benchmarks = result.config.benchmarks
    fig = Figure(figsize=(4.2 * len(benchmarks), 3.6))
    colours = {"tabular": "tab:gray", "window:2": "tab:blue"}
    for i, b in enumerate(benchmarks):
        ax = fig.add_subplot(1, len(benchmarks), i + 1)
        for spec in dict.fromkeys(r.policy for r in result.runs if r.benchmark == b):
            for method in result.config.methods:
                runs = [r for r in result.runs if (r.benchmark, r.policy, r.method, r.mode) == (b, spec, method,
                                                                                             "exact")]
                best = max(runs, key=lambda r: r.values.max())
                ax.plot(best.values / result.memory_values[b], color=colours.get(spec, "tab:orange" if "+" in spec else "tab:red"),
                        linestyle="-" if method == "natural" else "--", label=f"{spec} {method}")
        ax.axhline(result.config.level, color="k", linewidth=0.5)
        ax.set_title(f"{b} (J_mem = {result.memory_values[b]:.4g})")
        ax.set_xlabel("iteration")
        ax.set_ylim(-0.5, 1.05)
        if i == 0:
            ax.set_ylabel("J / J_mem (best start)")
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_memory(result: MemoryResult, out: str | Path) -> dict[str, Path]:
    """``summary.json`` and ``memory.png`` in ``out``."""
    folder = ensure_output_dir(out)
    paths = {"summary": atomic_write_json(folder / "summary.json", result.summary())}
    fig = memory_figure(result)
    paths["figure"] = atomic_write(folder / "memory.png", lambda f: fig.savefig(f, format="png", dpi=110))
    return paths
