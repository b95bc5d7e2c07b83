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


@dataclass(frozen=True)
class Column:
    header: str
    value: Callable[[dict[str, Any]], Any]
    fmt: Callable[[Any], str] = str
    align: str = "right"


@dataclass(frozen=True)
class TableSpec:
    record: str  # file name under benchmarks/results/
    columns: tuple[Column, ...]


def _speed(unit: str | None, v: Any) -> str:
    """An env-steps/s figure with spaces between thousands (12 448), a ratio as 145× (3.9× below 10)."""
    if v is None:
        return "–"
    if unit == "ratio":
        return f"{v:.1f}×" if v < 10 else f"{v:.0f}×"
    return f"{v:,.0f}".replace(",", " ")


def _speed_range(r: dict[str, Any]) -> str:
    return f"{_speed(r.get('unit'), r.get('min'))} – {_speed(r.get('unit'), r.get('max'))}"


TABLES: dict[str, TableSpec] = {
    "exact": TableSpec("exact.json", (
        Column("S", lambda r: r["S"]),
        Column("parameters n", lambda r: r["n"]),
        Column("covariant [s]", lambda r: r["covariant_s"], _num(".3f")),
        Column("dense pinv [s]", lambda r: r.get("dense_pinv_s"), _num(".3f")),
        Column("dense / covariant", lambda r: r.get("ratio"), lambda v: "–" if v is None else f"{v:.0f}×"),
        Column("max \\|difference\\|", lambda r: r.get("max_abs_diff"), _num(".1e")),
    )),
    "lqr-speed": TableSpec("lqr_speed.json", (
        Column("measurement", lambda r: r.get("speed"), align="left"),
        Column("median", lambda r: _speed(r.get("unit"), r.get("median"))),
        Column("range over repeats", _speed_range),
        Column("repeats", lambda r: len(r.get("values", []))),
    )),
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
    "deeprl": TableSpec("deeprl.json", (
        Column("task", lambda r: r["task"], align="left"),
        Column("learner", lambda r: r["learner"], align="left"),
        Column("seeds", lambda r: r["seeds"]),
        Column("env-steps", lambda r: r["budget"], lambda v: f"{v:,}".replace(",", " ")),
        Column("median final return (range)", lambda r: (r["final_median"], r["final_min"], r["final_max"]),
               lambda v: "–" if v[0] is None else f"{v[0]:.1f} ({v[1]:.1f} – {v[2]:.1f})"),
        Column("median wall [s]", lambda r: r["wall_median"], _num(".1f")),
        Column("wall / TRPO", lambda r: r.get("wall_over_trpo"), lambda v: "–" if v is None else f"{v:.2f}×"),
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
    lines = ["| " + " | ".join(c.header for c in spec.columns) + " |",
             "|" + "|".join("---:" if c.align == "right" else "---" for c in spec.columns) + "|"]
    lines += ["| " + " | ".join(c.fmt(c.value(row)) for c in spec.columns) + " |" for row in data["rows"]]
    meta = data["meta"]
    dirty = " (with uncommitted changes)" if meta.get("dirty") else ""
    lines += ["", f"Generated from `benchmarks/results/{spec.record}`: `{meta['command']}`, {meta['date']}, "
                  f"{meta['cpu']} ({meta.get('cpus_visible', '?')} CPUs visible), commit "
                  f"{meta['commit'][:10]}{dirty}."]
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
