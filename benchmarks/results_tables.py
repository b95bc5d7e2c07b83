"""Generate the tables of RESULTS.md from the committed benchmark records in ``benchmarks/results/``.

A generated table sits in RESULTS.md between ``<!-- table: NAME -->`` and ``<!-- /table -->``; NAME is a key of
:data:`TABLES`, which says which record it comes from and how each column is computed from a row. The block is the
markdown table followed by one line with the record's command, date, machine and commit.

    python benchmarks/results_tables.py            # rewrite every block from its record
    python benchmarks/results_tables.py --check    # exit 1, naming the blocks that no longer match (the test does this)

To refresh a figure: rerun the benchmark with ``--out benchmarks/results/FILE.json`` on a clean checkout, run this
script, and commit the record and RESULTS.md together.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS_MD = HERE / "RESULTS.md"
RESULTS_DIR = HERE / "results"
BLOCK = re.compile(r"<!-- table: (?P<name>[a-z0-9_-]+) -->\n(?P<body>.*?)<!-- /table -->", re.S)


def _num(fmt: str, missing: str = "–") -> Callable[[Any], str]:
    return lambda v: missing if v is None else format(v, fmt)


def _times(fmt: str = ".2f") -> Callable[[Any], str]:
    return lambda v: "–" if v is None else f"{v:{fmt}}×"


def _seq(fmt: str = "", missing: str = "never") -> Callable[[Any], str]:
    """A list of values, comma-separated (None as ``missing``)."""
    return lambda vs: "–" if vs is None else ", ".join(missing if v is None else format(v, fmt) for v in vs)


def _range(fmt: str = ".2f", suffix: str = "×") -> Callable[[Any], str]:
    """[low, high] as 'low–high'."""
    return lambda v: "–" if not v else f"{v[0]:{fmt}}–{v[1]:{fmt}}{suffix}"


@dataclass(frozen=True)
class Column:
    header: str
    value: Callable[[dict[str, Any]], Any]
    fmt: Callable[[Any], str] = str
    align: str = "right"


def _all_rows(data: dict[str, Any]) -> list[dict[str, Any]]:
    return list(data["rows"])


@dataclass(frozen=True)
class TableSpec:
    record: str  # file name under benchmarks/results/
    columns: tuple[Column, ...]
    rows: Callable[[dict[str, Any]], list[dict[str, Any]]] = _all_rows  # the table's rows from the whole record


def _where(**match: Any) -> Callable[[dict[str, Any]], list[dict[str, Any]]]:
    """The record's rows whose keys equal ``match`` (a key given as a tuple: any of its values)."""
    def pick(data: dict[str, Any]) -> list[dict[str, Any]]:
        return [r for r in data["rows"] if all(r.get(k) in (v if isinstance(v, tuple) else (v,))
                                               for k, v in match.items())]
    return pick


def _has(key: str) -> Callable[[dict[str, Any]], list[dict[str, Any]]]:
    return lambda data: [r for r in data["rows"] if key in r]


def _spread(values: list[float]) -> str:
    """'median (min–max)' of a list of ratios, '–' for none."""
    if not values:
        return "–"
    v, n = sorted(values), len(values)
    median = v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2
    return f"{median:.2f} ({v[0]:.2f}–{v[-1]:.2f})"


def _text(header: str, key: str) -> Column:
    return Column(header, lambda r: r.get(key), lambda v: "–" if v is None else str(v), "left")


def _tetris_eval(r: dict[str, Any]) -> str:
    ev = r["eval"]
    bound = "≥ " if ev.get("truncated_games") else ""
    se = "" if ev.get("stderr_lines") is None else f" ± {ev['stderr_lines']:,.0f}"
    return f"{bound}{ev['mean_lines']:,.0f}{se}"


def _speed(unit: str | None, v: Any) -> str:
    """An env-steps/s figure with spaces between thousands (12 448), a ratio as 145× (3.9× below 10)."""
    if v is None:
        return "–"
    if unit == "ratio":
        return f"{v:.1f}×" if v < 10 else f"{v:.0f}×"
    return f"{v:,.0f}".replace(",", " ")


def _speed_range(r: dict[str, Any]) -> str:
    return f"{_speed(r.get('unit'), r.get('min'))} – {_speed(r.get('unit'), r.get('max'))}"


_DEEPRL_COLUMNS = (
    Column("task", lambda r: r["task"], align="left"),
    Column("learner", lambda r: r["learner"], align="left"),
    Column("seeds", lambda r: r["seeds"]),
    Column("env-steps", lambda r: r["budget"], lambda v: f"{v:,}".replace(",", " ")),
    Column("median final return (range)", lambda r: (r["final_median"], r["final_min"], r["final_max"]),
           lambda v: "–" if v[0] is None else f"{v[0]:.1f} ({v[1]:.1f} – {v[2]:.1f})"),
    Column("median wall [s]", lambda r: r["wall_median"], _num(".1f")),
    Column("wall / TRPO", lambda r: r.get("wall_over_trpo"), lambda v: "–" if v is None else f"{v:.2f}×"),
)
"""The columns of bench_deeprl.py's records."""

_DEEPRL_RETURN_COLUMNS = _DEEPRL_COLUMNS[:5] + (
    Column("final return per seed (seed: return)", lambda r: sorted((x["seed"], x["final_return"]) for x in r["runs"]),
           lambda v: ", ".join(f"{seed}: {ret:.1f}" for seed, ret in v)),
)
"""bench_deeprl.py's records whose learners ran on different machines or loads: the returns only, per seed."""

_DEEPRL_EVAL_COLUMNS = _DEEPRL_COLUMNS[:5] + (
    Column("median mean-policy return (range)", lambda r: (r.get("eval_median"), r.get("eval_min"), r.get("eval_max")),
           lambda v: "–" if v[0] is None else f"{v[0]:.1f} ({v[1]:.1f} – {v[2]:.1f})"),
    Column("per seed (seed: final, mean policy, log σ at the end)",
           lambda r: sorted((x["seed"], x["final_return"], x.get("eval_return"),
                             x["log_std"][-1][1] if x.get("log_std") else None) for x in r["runs"]),
           lambda v: "; ".join(f"{seed}: {ret:.1f}, {'–' if ev is None else format(ev, '.1f')}, "
                               f"{'–' if ls is None else format(ls, '.2f')}" for seed, ret, ev, ls in v)),
)
"""bench_deeprl.py's records made with ``--evaluate``: the final return beside the final policy's mean-action return
(the same start states for every run) and its log σ, per seed."""

_NETWORK_DTYPE_COLUMNS = (
    Column("task", lambda r: r["task"], align="left"),
    Column("network-dtype", lambda r: r["dtype"], align="left"),
    Column("env-steps", lambda r: r["budget"], lambda v: f"{v:,}".replace(",", " ")),
    Column("repeats", lambda r: r["repeats"]),
    Column("median wall [s]", lambda r: r["wall_median"], _num(".1f")),
    Column("wall / float64: median (range)", lambda r: r["ratios_over_float64"],
           lambda v: "–" if v is None else _spread(v)),
    Column("final return per repeat", lambda r: r["final_returns"], _seq(".1f", "–")),
    Column("CG products per update (median)", lambda r: r["cg_iterations_median"], _num(".0f")),
)
"""The columns of bench_network_dtype.py's records."""

_STEP_LENGTH_COLUMNS = (
    Column("task", lambda r: r["task"], align="left"),
    Column("step measured in", lambda r: r["measure"], align="left"),
    Column("updates", lambda r: r["updates"]),
    Column("dᵀGd / dᵀ(G + δI)d (median)", lambda r: r["share_median"], _num(".3f")),
    Column("sampled KL of the steps (median)", lambda r: r["kl_median"], _num(".4f")),
    Column("backtracks (mean)", lambda r: r["backtracks_mean"], _num(".2f")),
    Column("accepted", lambda r: r["accepted"]),
)
"""The columns of bench_step_length.py's records."""

_TRPO_STEPS_COLUMNS = (
    Column("task", lambda r: r["task"], align="left"),
    Column("updates", lambda r: r["updates"]),
    Column("sᵀHs / sᵀ(H + δI)s (median)", lambda r: r["share"], _num(".3f")),
    Column("cosine with the converged solve (median)", lambda r: r["cosine"], _num(".4f")),
    Column("KL per dimension, sb3's (median)", lambda r: r["mean_per_dimension"], _num(".4f")),
    Column("KL per step, ours' units (median)", lambda r: r["per_step"], _num(".4f")),
)
"""The columns of peers/sb3_trpo_kl.py's records: sb3-contrib TRPO's own steps."""

_CARTPOLE_MLP_COLUMNS = (
    _text("learner", "learner"),
    Column("seed", lambda r: r["seed"]),
    Column("solved", lambda r: "yes" if r["solved"] else "no"),
    Column("env-steps", lambda r: r["train_steps"], _num(",")),
    Column("wall [s]", lambda r: r["seconds"], _num(".1f")),
    Column("of which evaluation [s]", lambda r: r.get("eval_seconds"), _num(".1f")),
    Column("last evaluation", lambda r: r.get("final_eval"), _num(".1f")),
)
"""The columns of bench_cartpole_mlp.py's records (with and without a learned value)."""

TABLES: dict[str, TableSpec] = {
    "exact": TableSpec("exact.json", (
        Column("S", lambda r: r["S"]),
        Column("parameters n", lambda r: r["n"]),
        Column("covariant [s]", lambda r: r["covariant_s"], _num(".3f")),
        Column("dense pinv [s]", lambda r: r.get("dense_pinv_s"), _num(".3f")),
        Column("dense / covariant", lambda r: r.get("ratio"), lambda v: "–" if v is None else f"{v:.0f}×"),
        Column("max \\|difference\\|", lambda r: r.get("max_abs_diff"), _num(".1e")),
    )),
    "solvers": TableSpec("solvers.json", (
        _text("case", "case"),
        Column("n", lambda r: r["n"], _num(",")),
        Column("N", lambda r: r.get("N"), _num(",")),
        Column("damping", lambda r: r["damping"], _num("g")),
        _text("method", "method"),
        Column("time [s]", lambda r: r["seconds"], _num(".3f")),
        Column("CG iterations", lambda r: r.get("iterations"), _num("d")),
        Column("relative residual", lambda r: r.get("residual"), _num(".1e")),
    )),
    "sampler": TableSpec("sampler.json", (
        Column("N", lambda r: r["episodes"], _num(",")),
        Column("numpy sample", lambda r: r["numpy_sample_sps"], _num(",.0f")),
        Column("numba sample", lambda r: r["numba_sample_sps"], _num(",.0f")),
        Column("numpy +GPOMDP", lambda r: r["numpy_gpomdp_sps"], _num(",.0f")),
        Column("numba +GPOMDP", lambda r: r["numba_gpomdp_sps"], _num(",.0f")),
        Column("numba +estim.", lambda r: r.get("numba_estimate_sps"), _num(",.0f")),
        Column("MushroomRL learn", lambda r: r.get("peer_learn_sps"), _num(",.0f")),
        Column("MushroomRL eval", lambda r: r.get("peer_eval_sps"), _num(",.0f")),
        Column("GPOMDP ratio", lambda r: r.get("ratio_gpomdp"), _times(".0f")),
        Column("sampling ratio", lambda r: r.get("ratio_sample"), _times(".0f")),
    )),
    "two-state-sampled": TableSpec("two_state_sampled.json", (
        Column("step rule", lambda r: f"{r['rule']} {r['step_size']:g}", align="left"),
        _text("method", "method"),
        Column("iterations to J ≥ 1.9, seeds 0–4", lambda r: r["iterations_to_1.9"], _seq("d"), "left"),
        Column("median", lambda r: r.get("median"), _num("g", "never")),
    )),
    "actor-critic": TableSpec("actor_critic.json", (
        _text("problem", "problem"),
        _text("method", "method"),
        Column("step rule", lambda r: f"{r['rule']} {r['step_size']:g}", align="left"),
        Column("env-steps to target, per seed", lambda r: r["steps_to_target"], _seq(",d"), "left"),
        Column("median", lambda r: r.get("median"), _num(",.0f", "never")),
    ), _has("steps_to_target")),
    "actor-critic-spread": TableSpec("actor_critic.json", (
        _text("problem", "problem"),
        Column("N", lambda r: r["episodes"], _num(",")),
        _text("direction", "estimator"),
        Column("relative MSE", lambda r: r["relative_mse"], _num(".2g")),
        Column("bias²", lambda r: r["relative_bias2"], _num(".2g")),
        Column("variance", lambda r: r["relative_variance"], _num(".2g")),
    ), _has("relative_mse")),
    "ray-sampler": TableSpec("ray.json", (
        _text("backend", "backend"),
        Column("paths/s", lambda r: r["paths_per_s"], _num(",.0f")),
        Column("M steps/s", lambda r: r["steps_per_s"] / 1e6, _num(".1f")),
        _text("against", "baseline"),
        Column("× (best of repeats)", lambda r: r["speedup_vs_local"], _times()),
        Column("× (median)", lambda r: r["median_speedup_vs_local"], _times()),
    ), lambda data: list(data["meta"]["sampling"])),
    "tetris-speed": TableSpec("tetris.json", (
        _text("what", "what"),
        Column("placements/s, 1 thread", lambda r: r.get("placements_per_second"), _num(",.0f")),
        Column("afterstates/s, 1 thread", lambda r: r.get("afterstates_per_second"), _num(",.0f")),
        Column("lines/s, 1 thread", lambda r: r.get("lines_per_second"), _num(",.0f")),
        Column("afterstates/s, all cores", lambda r: r.get("afterstates_per_second_all_cores"), _num(",.0f")),
    )),
    "tetris-ratios": TableSpec("tetris.json", (
        _text("ratio", "name"),
        Column("value", lambda r: r["value"], _times(",.0f")),
    ), lambda data: [{"name": k.removeprefix("ratio_").replace("_", " "), "value": v}
                     for k, v in data["meta"].items() if k.startswith("ratio_")]),
    "tetris-vs-c": TableSpec("tetris_vs_c.json", (
        _text("board", "board"),
        Column("repeat", lambda r: r["repeat"]),
        _text("ran first", "first"),
        Column("covariant lines/CPU-s", lambda r: r["covariant"]["lines_per_cpu_second"], _num(",.0f")),
        Column("MDPtetris lines/CPU-s", lambda r: r["mdptetris"]["lines_per_cpu_second"], _num(",.0f")),
        Column("covariant / MDPtetris", lambda r: r["ratio_lines_per_cpu_second"], _times()),
    )),
    "tetris-learning": TableSpec("tetris_learning.json", (
        _text("run", "name"),
        Column("iterations", lambda r: r.get("iterations"), lambda v: "–" if v is None else str(v), "left"),
        Column("games", lambda r: r.get("games"), _num(",")),
        Column("pieces sampled", lambda r: r.get("pieces"), _num(",")),
        Column("train wall [s]", lambda r: r.get("train_wall_time_s"), _num(".1f")),
        Column("last Gibbs mean (10×10)", lambda r: r.get("final_train_mean_lines"), _num(",.1f")),
        Column("greedy 10×20: mean ± s.e.", _tetris_eval),
        Column("median", lambda r: r["eval"]["median_lines"], _num(",.0f")),
        Column("min–max", lambda r: f"{r['eval']['min_lines']:,}–{r['eval']['max_lines']:,}", align="left"),
        Column("games cut", lambda r: r["eval"].get("truncated_games"), _num("d")),
    )),
    "lqr-learning": TableSpec("lqr.json", (
        _text("library", "library"),
        _text("method", "method"),
        Column("step size", lambda r: r["step_size"], _num("g")),
        Column("episodes to 1 %, per seed", lambda r: r["episodes_to_1pct"], _seq(",d", "not within budget"),
               "left"),
        Column("median", lambda r: r.get("median_episodes"), _num(",.0f", "–")),
    ), _has("library")),
    "cartpole": TableSpec("cartpole.json", (
        _text("library", "library"),
        _text("method", "method"),
        Column("step size", lambda r: r.get("step_size"), _num("g")),
        Column("solved", lambda r: f"{r['solved']}/{len(r['runs'])}"),
        Column("episodes per seed", lambda r: [x["train_episodes"] for x in r["runs"]], _seq(",d", "unsolved"),
               "left"),
        Column("median episodes", lambda r: r.get("median_episodes"), _num(",.0f")),
        Column("median env-steps", lambda r: r.get("median_steps"), _num(",.0f")),
        Column("median wall [s]", lambda r: r.get("median_seconds"), _num(".1f")),
        Column("without evaluations [s]", lambda r: r.get("median_train_seconds"), _num(".1f")),
    )),
    "cartpole-mlp": TableSpec("cartpole_mlp.json", _CARTPOLE_MLP_COLUMNS),
    "cartpole-mlp-value": TableSpec("cartpole_mlp_value.json", _CARTPOLE_MLP_COLUMNS),
    "two-state": TableSpec("reproduce_two_state.json", (
        _text("method", "method"),
        Column("scale", lambda r: r["scale"], _num("g")),
        Column("step rule", lambda r: f"{r['step_rule']} {r['step_size']:g}", align="left"),
        Column("iterations to J ≥ 1.9", lambda r: r.get("iterations_to_1.9"), _num("d", "never")),
        Column("to J ≥ 1.99", lambda r: r.get("iterations_to_1.99"), _num("d", "never")),
        Column("J at 1000", lambda r: r["J_at_1000"], _num(".4f")),
        Column("final J", lambda r: r["final_J"], _num(".4f")),
        Column("covariance gap", lambda r: r["covariance_gap"], _num(".1e")),
        Column("rejected steps", lambda r: r["rejected_steps"], _num("d")),
    )),
    "reproduce-lqr": TableSpec("reproduce_lqr.json", (
        _text("method", "method"),
        _text("mode", "mode"),
        Column("step rule", lambda r: f"{r['step_rule']} {r['step_size']:g}", align="left"),
        Column("scaling s", lambda r: "(" + ", ".join(f"{x:g}" for x in r["scaling"]) + ")"),
        Column("iterations to within 1 %", lambda r: r.get("iterations_to_0.01"), _num("d", "never")),
        Column("to cost ≤ 22", lambda r: r.get("iterations_to_22"), _num("d", "never")),
        Column("final cost", lambda r: r.get("final_cost"), _num(".3f")),
        Column("diverged at", lambda r: r.get("diverged_at"), _num("d")),
        Column("gap to s = (1, 1)", lambda r: r.get("controller_gap"), _num(".2g")),
    )),
    "memory": TableSpec("reproduce_memory.json", (
        _text("benchmark", "benchmark"),
        _text("policy", "policy"),
        _text("mode", "mode"),
        Column("starts reaching 95 %: vanilla / natural",
               lambda r: f"{r['reached_vanilla']}/{r['starts']} / {r['reached_natural']}/{r['starts']}"),
        Column("vanilla / natural iterations (median; range)", lambda r: r["vanilla_over_natural"], _spread),
    )),
    "startup": TableSpec("startup.json", (
        _text("tree", "tree"),
        _text("command", "command"),
        Column("median [s]", lambda r: r["median_s"], _num(".3f")),
        Column("min–max [s]", lambda r: [r["min_s"], r["max_s"]], _range(".3f", "")),
        Column("import covariant.cli [s]", lambda r: r.get("import_covariant_cli_s"), _num(".3f")),
        Column("heavy modules imported", lambda r: ", ".join(r.get("heavy_modules") or []) or "none", align="left"),
    )),
    "defaults": TableSpec("defaults.json", (
        Column("ε", lambda r: r["step_size"], _num("g")),
        Column("max-kl / ε²", lambda r: r["kl_multiple"], _num("g")),
        Column("seed", lambda r: r["seed"]),
        Column("steps accepted", lambda r: r["accepted_fraction"], _num(".0%")),
        Column("iterations to level", lambda r: r.get("iterations_to_level"), _num("d", "never")),
        Column("final exact J", lambda r: r["final_exact_J"], _num(".4f")),
    )),
    "fvp": TableSpec("fvp.json", (
        _text("head", "head"),
        _text("dtype", "dtype"),
        Column("rows", lambda r: r["steps"], _num(",")),
        Column("parameters", lambda r: r["n_params"], _num(",")),
        Column("double backprop [ms]", lambda r: r["median_ms"]["double backprop"], _num(".2f")),
        Column("products / double backprop (median; range)", lambda r: "; ".join(
            f"{k} {v:.2f}× ({r['ratio_range'][k][0]:.2f}–{r['ratio_range'][k][1]:.2f})"
            for k, v in r["ratio_median"].items()), align="left"),
        Column("max relative difference", lambda r: r.get("relative_difference_gn_vs_double_backprop"), _num(".1e")),
    )),
    "pulled-back": TableSpec("pulled_back.json", (
        _text("task", "task"),
        Column("parameters", lambda r: r["n_params"], _num(",")),
        Column("rows", lambda r: r["steps"], _num(",")),
        Column("Gv [ms] (median)", lambda r: r["plain_ms_median"], _num(".2f")),
        Column("AᵀGAv [ms] (median)", lambda r: r["pulled_back_ms_median"], _num(".2f")),
        Column("AᵀGAv / Gv (median, range)",
               lambda r: f"{r['ratio_median']:.3f} ({r['ratio_min']:.3f}–{r['ratio_max']:.3f})"),
    )),
    "lqr-speed": TableSpec("lqr.json", (
        Column("measurement", lambda r: r.get("speed"), align="left"),
        Column("median", lambda r: _speed(r.get("unit"), r.get("median"))),
        Column("range over repeats", _speed_range),
        Column("repeats", lambda r: len(r.get("values", []))),
    ), _has("speed")),
    "cartpole-loop": TableSpec("cartpole_loop.json", (
        Column("copies E", lambda r: r["num_envs"]),
        Column("episodes × iterations", lambda r: f"{r['episodes']} × {r['iterations']}"),
        Column("env-steps", lambda r: r["env_steps"]),
        Column("learning loop [steps/s]", lambda r: r["loop_steps_per_s"], _num(",.0f")),
        Column("Gymnasium vector env alone [steps/s]", lambda r: r["gym_steps_per_s"], _num(",.0f")),
        Column("loop / env: min – median – max", lambda r: r["ratio"],
               lambda v: f"{v['min']:.2f} – {v['median']:.2f} – {v['max']:.2f}"),
        Column("loop, rollout=gymnasium [steps/s]", lambda r: r["loop_gymnasium_steps_per_s"], _num(",.0f")),
        Column("same numbers", lambda r: "yes" if r["identical_histories"] else "NO"),
    )),
    "ray-train": TableSpec("ray.json", (
        Column("configuration", lambda r: r["config"], align="left"),
        Column("backend", lambda r: r["backend"], align="left"),
        Column("gather", lambda r: r["gather"], align="left"),
        Column("median [s/iteration]", lambda r: r["median_s"], _num(".3f")),
        Column("best [s/iteration]", lambda r: r["best_s"], _num(".3f")),
        Column("local / this (medians)", lambda r: r["speedup_median"], lambda v: f"×{v:.2f}"),
        Column("per repeat", lambda r: (r["ratio_min"], r["ratio_max"]), lambda v: f"×{v[0]:.2f}–{v[1]:.2f}"),
    )),
    "ray-continuing": TableSpec("ray_continuing.json", (
        Column("policy", lambda r: r["policy"], align="left"),
        Column("copies", lambda r: r["copies"]),
        Column("backend", lambda r: r["backend"], align="left"),
        Column("median [ms/batch]", lambda r: 1e3 * r["median_s"], _num(".0f")),
        Column("env-steps/s (median)", lambda r: r["steps_per_s"], _num(",.0f")),
        Column("local / this: median (per round)",
               lambda r: (r["local_over_this_median"], r["local_over_this_min"], r["local_over_this_max"]),
               lambda v: f"×{v[0]:.2f} ({v[1]:.2f}–{v[2]:.2f})"),
        Column("batches = local's, to the bit", lambda r: r["identical"], lambda v: "yes" if v else "no"),
    )),
    "env-floor": TableSpec("env_floor.json", (
        Column("task", lambda r: r["task"], align="left"),
        Column("env-steps", lambda r: r["budget"], lambda v: f"{v:,}".replace(",", " ")),
        Column("µs per step: median (range)", lambda r: sorted(r["us_per_step"]),
               lambda v: f"{v[len(v) // 2]:.1f} ({v[0]:.1f}–{v[-1]:.1f})"),
        Column("resets per repetition", lambda r: r["resets_median"], _num(",.0f")),
        Column("env alone for the budget [s]", lambda r: r["floor_s"], _num(".1f")),
        Column("sb3 TRPO's median wall [s]", lambda r: r.get("trpo_wall_median_s"), _num(".1f", "–")),
        Column("TRPO runs", lambda r: r["trpo_runs"]),
        Column("env alone / TRPO", lambda r: r.get("floor_over_trpo"), lambda v: "–" if v is None else f"{v:.2f}×"),
    )),
    "deeprl": TableSpec("deeprl.json", _DEEPRL_COLUMNS),
    "deeprl-quiet": TableSpec("deeprl_quiet.json", _DEEPRL_COLUMNS),
    "deeprl-amd": TableSpec("deeprl_amd.json", _DEEPRL_COLUMNS),
    "deeprl-amd-float32": TableSpec("deeprl_amd_float32.json", _DEEPRL_COLUMNS),
    "deeprl-mujoco-pairs": TableSpec("deeprl_mujoco_pairs.json", _DEEPRL_COLUMNS),
    "network-dtype": TableSpec("network_dtype.json", _NETWORK_DTYPE_COLUMNS),
    "network-dtype-1m": TableSpec("network_dtype_1m.json", _NETWORK_DTYPE_COLUMNS),
    "step-length": TableSpec("step_length.json", _STEP_LENGTH_COLUMNS),
    "deeprl-cut": TableSpec("deeprl_cut.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-cg": TableSpec("deeprl_cg.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-step2": TableSpec("deeprl_step2.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-beta999": TableSpec("deeprl_beta999.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-std-inputs": TableSpec("deeprl_std_inputs.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-policy-inputs": TableSpec("deeprl_policy_inputs.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-swimmer-seeds": TableSpec("deeprl_swimmer_seeds.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-swimmer-matched": TableSpec("deeprl_swimmer_matched.json", _DEEPRL_RETURN_COLUMNS),
    "deeprl-swimmer-eval": TableSpec("deeprl_swimmer_eval.json", _DEEPRL_EVAL_COLUMNS),
    "trpo-direction": TableSpec("trpo_direction.json", (
        Column("update", lambda r: r["update"]),
        Column("env-steps", lambda r: r["env_steps"], lambda v: f"{v:,}".replace(",", " ")),
        Column("advantages: rel. diff.", lambda r: r.get("advantages_rel_diff"), _num(".0e")),
        Column("critic fit, float32: weights (values) rel. diff.",
               lambda r: None if "critic_float32" not in r else (r["critic_float32"]["weights_rel_diff"],
                                                                 r["critic_float32"]["values_rel_diff"]),
               lambda v: "–" if v is None else f"{v[0]:.0e} ({v[1]:.0e})"),
        Column("gradient: rel. diff.", lambda r: r["gradient_rel_diff"], _num(".0e")),
        Column("float64, 15 its: cos (rel. diff.)", lambda r: (r["direction_cosine"], r["direction_rel_diff"]),
               lambda v: f"{v[0]:.3f} ({v[1]:.2f})"),
        Column("float32, 15 its: rel. diff.", lambda r: r["float32_rel_diff"], _num(".3f")),
        Column("nearest float64 iterate (rel. diff.)", lambda r: (r["nearest_iterations"], r["nearest_rel_diff"]),
               lambda v: f"{v[0]} ({v[1]:.2f})"),
        Column("recipe's direction: cos", lambda r: r["recipe_direction_cosine"], _num(".2f")),
        Column("TRPO's quadratic KL", lambda r: r["steps"]["trpo"]["kl"], _num(".4f")),
        Column("Δ log σ: TRPO, raw, recipe",
               lambda r: tuple(r["steps"][k]["dlog_std"] for k in ("trpo", "raw", "recipe")),
               lambda v: ", ".join(f"{x:+.4f}" for x in v)),
    )),
    "step-length-cg": TableSpec("step_length_cg.json", _STEP_LENGTH_COLUMNS),
    "trpo-steps": TableSpec("trpo_steps.json", _TRPO_STEPS_COLUMNS),
    "gaussian-metric": TableSpec("gaussian_metric.json", (
        Column("features k", lambda r: r["features"]),
        Column("action dims m", lambda r: r["action_dim"]),
        Column("parameters n", lambda r: r["n_params"]),
        Column("damping", lambda r: r["damping"], _num("g")),
        Column("dense solve [ms] (median)", lambda r: 1e3 * r["dense_s_median"], _num(".1f")),
        Column("Kronecker solve [ms] (median)", lambda r: 1e3 * r["kronecker_s_median"], _num(".2f")),
        Column("dense / Kronecker (median, range)",
               lambda r: f"{r['ratio_median']:.0f} ({r['ratio_min']:.0f}–{r['ratio_max']:.0f})"),
        Column("relative difference", lambda r: r["relative_difference"], _num(".1e")),
    )),
}


def load_record(name: str, results_dir: Path = RESULTS_DIR) -> dict[str, Any]:
    """The record of table ``name``: ``{"meta": …, "rows": […]}``."""
    path = results_dir / TABLES[name].record
    data = json.loads(path.read_text(encoding="utf-8"))
    missing = [k for k in ("command", "date", "cpu", "commit") if not data.get("meta", {}).get(k)]
    if missing:
        raise ValueError(f"{path}: meta lacks {', '.join(missing)} (write it with benchmarks/_common.write_results)")
    return data


def render(name: str, results_dir: Path = RESULTS_DIR) -> str:
    """The block of table ``name``: the markdown table and its provenance line."""
    spec, data = TABLES[name], load_record(name, results_dir)
    rows = spec.rows(data)
    lines = ["| " + " | ".join(c.header for c in spec.columns) + " |",
             "|" + "|".join("---:" if c.align == "right" else "---" for c in spec.columns) + "|"]
    lines += ["| " + " | ".join(c.fmt(c.value(row)) for c in spec.columns) + " |" for row in rows]
    meta = data["meta"]
    dirty = " (with uncommitted changes)" if meta.get("dirty") else ""
    walls = meta.get("wall_s")
    signature = f"{meta['cpu_signature']}, " if meta.get("cpu_signature") else ""
    wall = (" Wall time per run: " + ", ".join(f"{w:.1f} s" for w in walls) + "."
            if isinstance(walls, list) and walls else "")
    lines += ["", f"Generated from `benchmarks/results/{spec.record}`: `{meta['command']}`, {meta['date']}, "
                  f"{meta['cpu']} ({signature}{meta.get('cpus_visible', '?')} CPUs visible), commit "
                  f"{meta['commit'][:10]}{dirty}.{wall}"]
    return "\n".join(lines) + "\n"


def stale_blocks(text: str, results_dir: Path = RESULTS_DIR) -> list[str]:
    """The names of the blocks in ``text`` that differ from their rendering (or name no known table)."""
    return [m["name"] for m in BLOCK.finditer(text)
            if m["name"] not in TABLES or m["body"] != render(m["name"], results_dir)]


def regenerate(text: str, results_dir: Path = RESULTS_DIR) -> str:
    """``text`` with every block rendered afresh from its record."""
    return BLOCK.sub(lambda m: f"<!-- table: {m['name']} -->\n{render(m['name'], results_dir)}<!-- /table -->", text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only report stale blocks (exit status 1 if any)")
    args = parser.parse_args(argv)
    text = RESULTS_MD.read_text(encoding="utf-8")
    if args.check:
        stale = stale_blocks(text)
        if stale:
            print("stale tables in RESULTS.md: " + ", ".join(stale), file=sys.stderr)
            return 1
        return 0
    RESULTS_MD.write_text(regenerate(text), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
