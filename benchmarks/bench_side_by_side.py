"""Run one benchmark script of two source trees alternately and compare their speed figures repeat by repeat.

For each repeat the OLD tree's copy of the script (``<old>/benchmarks/<bench>``, ``PYTHONPATH=<old>/src``) and
THIS tree's copy (``<new>/benchmarks/<bench>``, ``PYTHONPATH=<new>/src``; ``--new`` defaults to the tree this
script is in) run one after the other, each from its tree's root with the same interpreter, the same arguments
(everything after ``--``) and its own ``--out`` JSON file in a temporary folder. The order alternates — old then
new, new then old, … — so that a drift of the machine's load hits both sides alike. Both sides get the same thread
settings: ``--threads N`` sets OMP_NUM_THREADS, MKL_NUM_THREADS, OPENBLAS_NUM_THREADS, NUMBA_NUM_THREADS and
VECLIB_MAXIMUM_THREADS to N for both; without it neither is given any (the inherited environment, recorded, is the
same for both). Before the first repeat each side is checked to import ``covariant`` from its own ``src``.

Then, for every numeric speed field that both trees report for the same row — rows are matched by their key fields
(``--keys``; by default whichever of episodes, N, label, backend, baseline, what, speed, library, method, rule,
step_size, problem, estimator, name, features, horizon, kernel, damping, case, S, A, n a row has, plus its rank
among rows with the same key), nested objects flattened to dotted names and the results' ``meta`` compared as one more row — it
prints and writes the per-repeat ratios new/old, their range and their median. A speed field is, by the
``_``-separated words of its name, a rate (``sps``, ``speedup``, ``ratio``, ``per s``, ``per second``, and
``median`` in a row with a ``speed`` key; higher is faster) or a time (a last word ``s``, ``s per``, ``seconds``,
``wall time``; lower is faster), judged by the field's own name, else by the object it sits in
(``fixed_cost_per_iteration_s.ray-1`` is a time); ``--fields REGEX`` restricts the comparison to the (dotted)
names it matches. For a rate new/old > 1 means the new tree is faster, for a time new/old < 1 does.

The JSON output (``--out``, default ``benchmarks/out/side_by_side_<bench>.json``) has ``meta`` — each tree's path,
commit (``git rev-parse HEAD``), whether its work tree is dirty (``git status --porcelain``) and where it imported
``covariant`` from, the date and CPU (``_common.machine_meta``), the benchmark's arguments, the thread variables,
the start and end times —, ``runs`` (repeat, side, seconds, command, in the order run) and ``comparison`` (per row
and field: kind, the old and new values per repeat, the ratios, their min, max and median). ``--keep DIR`` keeps
every run's JSON results and its output log.

Scripts that write into their own tree (``bench_tetris_learning.py`` writes the committed weights) are refused.

Usage:
    python benchmarks/bench_side_by_side.py --old /tmp/old --bench bench_sampler.py --repeats 3 \\
        -- --episodes 100,1000 --no-peer
    python benchmarks/bench_side_by_side.py --old /tmp/old --bench bench_lqr.py --repeats 5 --threads 1 \\
        --out benchmarks/out/side_by_side_lqr.json -- --speed-only --no-peer
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import machine_meta, write_record

HERE = Path(__file__).resolve().parent
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")
DEFAULT_KEYS = ("episodes", "N", "label", "backend", "baseline", "what", "speed", "library", "method", "rule",
                "step_size", "problem", "estimator", "name", "features", "horizon", "kernel", "damping", "case", "S",
                "A", "n")
WRITES_INTO_TREE = ("bench_tetris_learning.py",)


def _pairs(tokens: list[str]) -> set[tuple[str, str]]:
    return set(itertools.pairwise(tokens))


def is_rate(name: str) -> bool:
    """A rate by its ``_``-separated words: sps, speedup, ratio, per s, per second (higher is faster)."""
    tokens = name.lower().split("_")
    return bool({"sps", "speedup", "ratio"} & set(tokens)) or bool({("per", "s"), ("per", "second")}
                                                                     & _pairs(tokens))


def is_time(name: str) -> bool:
    """A time by its ``_``-separated words: a final s, s per, seconds, wall time (lower is faster)."""
    tokens = name.lower().split("_")
    return tokens[-1] == "s" or "seconds" in tokens or bool({("s", "per"), ("wall", "time")} & _pairs(tokens))


def tree_info(tree: Path) -> dict[str, Any]:
    """The tree's path, commit and whether its work tree has changes."""
    def git(*args: str) -> str | None:
        proc = subprocess.run(["git", "-C", str(tree), *args], capture_output=True, text=True, check=False)
        return proc.stdout.strip() if proc.returncode == 0 else None

    status = git("status", "--porcelain")
    return {"path": str(tree), "commit": git("rev-parse", "HEAD"), "branch": git("rev-parse", "--abbrev-ref", "HEAD"),
            "dirty": None if status is None else bool(status),
            "changed_paths": None if status is None else len(status.splitlines())}


def side_env(tree: Path, threads: int | None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree / "src")
    if threads is not None:
        for name in THREAD_VARIABLES:
            env[name] = str(threads)
    return env


def check_import(python: str, tree: Path, env: dict[str, str]) -> str:
    """The file ``covariant`` is imported from on this side; it must be the tree's own."""
    proc = subprocess.run([python, "-c", "import covariant; print(covariant.__file__)"], cwd=tree, env=env,
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: cannot import covariant: {proc.stderr.strip()[-500:]}")
    found = Path(proc.stdout.strip().splitlines()[-1]).resolve()
    if not found.is_relative_to((tree / "src").resolve()):
        raise SystemExit(f"{tree}: covariant is imported from {found}, not from {tree / 'src'}")
    return str(found)


def flatten(record: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested objects as dotted names; lists are dropped."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        elif not isinstance(value, list):
            out[name] = value
    return out


def speed_kind(name: str, row: dict[str, Any], pattern: re.Pattern | None) -> str | None:
    """``rate`` (higher is faster), ``time`` (lower is faster) or None (not a speed field). With ``pattern``
    (``--fields``) only the names it matches are compared; those with no speed-like name count as rates."""
    if pattern is not None and not pattern.search(name):
        return None
    parts = name.split(".")
    if parts[-1] == "median" and "speed" in row:
        return "rate"
    for part in reversed(parts):  # the leaf first, then the objects it sits in (fixed_cost_s.ray-1)
        if is_rate(part):
            return "rate"
        if is_time(part):
            return "time"
    return None if pattern is None else "rate"


def keyed_rows(result: dict[str, Any], keys: tuple[str, ...]) -> dict[tuple, dict[str, Any]]:
    """Rows by ((field, value) of each key field present…, rank among equal keys); the meta as the row
    (("row", "meta"),)."""
    out: dict[tuple, dict[str, Any]] = {(("row", "meta"),): flatten(result.get("meta", {}))}
    seen: dict[tuple, int] = {}
    for row in result.get("rows", []):
        flat = flatten(row)
        key = tuple((k, flat[k]) for k in keys if k in flat)
        rank = seen.get(key, 0)
        seen[key] = rank + 1
        out[key + ((("#", rank),) if rank else ())] = flat
    return out


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def compare(old_runs: list[dict], new_runs: list[dict], keys: tuple[str, ...],
            pattern: re.Pattern | None) -> list[dict[str, Any]]:
    """Per (row, speed field) both sides report in every repeat: the values, the ratios new/old, range, median."""
    old_rows = [keyed_rows(r, keys) for r in old_runs]
    new_rows = [keyed_rows(r, keys) for r in new_runs]
    table = []
    for key, first in new_rows[0].items():
        for field, value in first.items():
            if field in dict(key) or not is_number(value):
                continue
            kind = speed_kind(field, first, pattern)
            if kind is None:
                continue
            olds, news = [], []
            for o, n in zip(old_rows, new_rows):
                a, b = o.get(key, {}).get(field), n.get(key, {}).get(field)
                if not (is_number(a) and is_number(b)):
                    break
                olds.append(float(a))
                news.append(float(b))
            else:
                ratios = [b / a if a != 0 else math.inf for a, b in zip(olds, news)]
                finite = [r for r in ratios if math.isfinite(r)]
                table.append({"row": dict(key), "field": field, "kind": kind, "old": olds, "new": news,
                              "ratios": ratios, "min_ratio": min(finite) if finite else None,
                              "max_ratio": max(finite) if finite else None,
                              "median_ratio": statistics.median(finite) if finite else None,
                              "old_median": statistics.median(olds), "new_median": statistics.median(news)})
    return table


def row_label(row: dict[str, Any]) -> str:
    if row == {"row": "meta"}:
        return "meta"
    return ", ".join(f"{k}={v}" if k != "#" else f"#{v}" for k, v in row.items()) or "-"


def print_table(table: list[dict[str, Any]]) -> None:
    if not table:
        print("no speed field is reported by both trees in every repeat")
        return
    rows = [(row_label(t["row"]), t["field"], t["kind"], f"{t['old_median']:.4g}", f"{t['new_median']:.4g}",
             " ".join(f"{r:.3f}" for r in t["ratios"]),
             "-" if t["min_ratio"] is None else f"{t['min_ratio']:.3f}–{t['max_ratio']:.3f}",
             "-" if t["median_ratio"] is None else f"{t['median_ratio']:.3f}") for t in table]
    head = ("row", "field", "kind", "old (median)", "new (median)", "new/old per repeat", "range", "median")
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    for line in (head, *rows):
        print("  ".join(str(x).ljust(w) for x, w in zip(line, widths)).rstrip())
    print("kind rate: new/old > 1 means the new tree is faster; kind time: new/old < 1 means the new tree is faster")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Arguments after -- go to the benchmark script (both sides).")
    parser.add_argument("--old", required=True, help="the other source tree (its benchmarks/ and src/)")
    parser.add_argument("--new", default=str(HERE.parent), help="this tree (default: the one this script is in)")
    parser.add_argument("--bench", required=True, help="the script's file name in benchmarks/ (e.g. bench_sampler.py)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each side (default 3)")
    parser.add_argument("--warmup", type=int, default=0,
                        help="unrecorded runs of each side first (e.g. to build numba caches; default 0)")
    parser.add_argument("--threads", type=int, default=None,
                        help="set OMP/MKL/OPENBLAS/NUMBA/VECLIB thread variables to this for both sides "
                        "(default: leave them as inherited, the same for both)")
    parser.add_argument("--python", default=sys.executable, help="interpreter for both sides (default: this one)")
    parser.add_argument("--keys", default=",".join(DEFAULT_KEYS), help="row fields that identify a row")
    parser.add_argument("--fields", default=None, help="regex of the fields to compare (default: speed-like names)")
    parser.add_argument("--timeout", type=float, default=None, help="seconds allowed per run (default: none)")
    parser.add_argument("--keep", default=None, metavar="DIR", help="keep every run's JSON file and output here")
    parser.add_argument("--out", default=None, help="default benchmarks/out/side_by_side_<bench>.json")
    parser.add_argument("bench_args", nargs=argparse.REMAINDER, help="-- then the benchmark's own arguments")
    args = parser.parse_args()
    bench_args = args.bench_args[1:] if args.bench_args[:1] == ["--"] else args.bench_args
    if any(a == "--out" or a.startswith("--out=") for a in bench_args):
        parser.error("the benchmark's --out is set by this script; give --out before -- for the comparison")
    if args.repeats < 1 or args.warmup < 0:
        parser.error("--repeats must be >= 1 and --warmup >= 0")
    if args.bench in WRITES_INTO_TREE:
        parser.error(f"{args.bench} writes into its own source tree (the committed weights); run it on its own")
    trees = {"old": Path(args.old).resolve(), "new": Path(args.new).resolve()}
    for side, tree in trees.items():
        if not (tree / "benchmarks" / args.bench).is_file():
            parser.error(f"{side}: {tree / 'benchmarks' / args.bench} does not exist")
    stem = Path(args.bench).stem.removeprefix("bench_")
    out = Path(args.out) if args.out else HERE / "out" / f"side_by_side_{stem}.json"
    envs = {side: side_env(tree, args.threads) for side, tree in trees.items()}
    imported = {side: check_import(args.python, tree, envs[side]) for side, tree in trees.items()}
    keys = tuple(k for k in args.keys.split(",") if k)
    pattern = re.compile(args.fields) if args.fields else None

    results: dict[str, list[dict]] = {"old": [], "new": []}
    runs: list[dict[str, Any]] = []
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    with tempfile.TemporaryDirectory(prefix="side_by_side_") as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for r in range(-args.warmup, args.repeats):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for side in order:
                tag = f"warmup{r + args.warmup}" if r < 0 else str(r)
                path = folder / f"{side}_{tag}.json"
                script = trees[side] / "benchmarks" / args.bench
                cmd = [args.python, str(script), *bench_args, "--out", str(path)]
                t0 = time.perf_counter()
                try:
                    proc = subprocess.run(cmd, cwd=trees[side], env=envs[side], capture_output=True, text=True,
                                          timeout=args.timeout, check=False)
                except subprocess.TimeoutExpired:
                    raise SystemExit(f"{side} run {tag} took longer than {args.timeout} s") from None
                seconds = time.perf_counter() - t0
                (folder / f"{side}_{tag}.log").write_text(proc.stdout + proc.stderr)
                if proc.returncode != 0:
                    tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
                    raise SystemExit(f"{side} run {tag} failed (exit {proc.returncode}): {' '.join(cmd)}\n{tail}")
                if not path.is_file():
                    raise SystemExit(f"{side} run {tag} wrote no results file (does {args.bench} take --out?): "
                                     f"{' '.join(cmd)}")
                print(f"repeat {tag}: {side:>3} {seconds:7.1f} s", flush=True)
                if r >= 0:
                    results[side].append(json.loads(path.read_text()))
                    runs.append({"repeat": r, "side": side, "seconds": seconds, "command": cmd})
    table = compare(results["old"], results["new"], keys, pattern)
    print_table(table)
    meta = machine_meta(bench=args.bench, bench_args=bench_args, repeats=args.repeats, warmup=args.warmup,
                        threads=args.threads, python_executable=args.python,
                        thread_environment={k: envs["new"].get(k) for k in THREAD_VARIABLES},
                        trees={side: {**tree_info(tree), "covariant_imported_from": imported[side]}
                               for side, tree in trees.items()},
                        started=started, finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
                        load_average_1_5_15=os.getloadavg(), keys=list(keys), fields=args.fields)
    write_record(out, {"meta": meta, "runs": runs, "comparison": table})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
