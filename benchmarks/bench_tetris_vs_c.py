"""Benchmark: Dellacherie's greedy player, lines per CPU-second, covariant against the C reference MDPtetris.

Both sides play full games (no piece limit) on 10×20 and on 10×14 with Dellacherie's six features and his hand
weights (landing height −1, eroded piece cells 1, row transitions −1, column transitions −1, holes −4, wells −1),
greedily, never taking a losing placement while another exists, one thread each:

* MDPtetris: its ``mdptetris_play_games FEATURE_FILE GAMES 10 HEIGHT STATS_FILE``, built by hand outside this
  repository (docs/tetris.md, "Against the C reference"), with a feature file this script writes (reward 0, game
  over evaluated −∞, features 1–6 with the weights above) and run from its ``data`` folder (``pieces4.dat``). Its
  CPU time is the child process's user + system time (``os.wait4``), start-up included.
* covariant: ``covariant.tetris.simulator.play_games(..., parallel=False)`` in a child process with
  ``NUMBA_NUM_THREADS=1``; its CPU time is the child's ``time.process_time()`` around the games, after one short
  warm-up game (the compiled kernels come from numba's cache).

The two do not play identical games: each has its own random pieces, its own tie-breaking, and MDPtetris' wells
count every empty cell below a well cell down to the next filled one (holes included), where ours count runs of
well cells above the column's height (docs/tetris.md, feature 6); its landing height is ours minus 1, which
changes no choice. Lines per game therefore differ; lines per CPU-second is the rate at which each clears rows,
and on long games both clear close to 0.4 lines per piece (4 cells a piece, 10 a row). The repeats alternate
which side goes first; the ratio ours/C is taken per repeat, and its range reported. MDPtetris' player clears
millions of rows per 10×20 game (tens of CPU-seconds), hence one game per repeat there by default.

Usage:
    python benchmarks/bench_tetris_vs_c.py --mdptetris /tmp/mdptetris/src/mdptetris_play_games \\
        [--data DIR] [--repeats 3] [--games-20 1] [--games-14 30] [--out FILE]
Without --mdptetris (or with a path that is not an executable file) it prints why and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import machine_meta, write_results

HERE = Path(__file__).resolve().parent
DELLACHERIE = (-1.0, 1.0, -1.0, -1.0, -4.0, -1.0)
FEATURE_FILE = "0\n-1\n6\n" + "".join(f"{i + 1} {w:g}\n" for i, w in enumerate(DELLACHERIE))


def run_c(binary: Path, data: Path, games: int, height: int, tmp: Path) -> dict[str, float]:
    """One MDPtetris run of ``games`` full games on 10 × height: lines, games, wall and the child's CPU seconds."""
    features = tmp / "dellacherie.dat"
    features.write_text(FEATURE_FILE)
    out_path, err_path = tmp / "c.out", tmp / "c.err"
    started = time.perf_counter()
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen([str(binary), str(features), str(games), "10", str(height), str(tmp / "stats.txt")],
                                cwd=data, stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)  # reaped here, so that its resource usage is its own
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        raise SystemExit(f"mdptetris: exit status {proc.returncode}: {err_path.read_text().strip()[:200]}")
    scores = [int(tok) for line in out_path.read_text().splitlines()
              if line.split() and all(t.isdigit() for t in line.split()) for tok in line.split()]
    if len(scores) != games:
        raise SystemExit(f"mdptetris: expected {games} scores in its output, got {len(scores)}")
    return {"lines": sum(scores), "games": games, "wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime}


def run_ours(games: int, height: int, seed: int) -> dict[str, float]:
    """covariant's games in a child process with one numba thread (see :func:`worker`)."""
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    started = time.perf_counter()
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", str(games), str(height),
                          str(seed)], capture_output=True, text=True, env=env, check=True)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    rec["wall_s_with_start"] = time.perf_counter() - started
    return rec


def worker(games: int, height: int, seed: int) -> None:
    """The child's side: a warm-up game, then ``games`` full games timed by process CPU time; one JSON line."""
    import numpy as np

    from covariant.tetris.simulator import play_games

    theta = np.array(DELLACHERIE)
    play_games(theta, "dellacherie", 1, np.random.default_rng(10_000 + seed), board=(10, height), max_pieces=2000,
               parallel=False)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    res = play_games(theta, "dellacherie", games, np.random.default_rng(seed), board=(10, height), parallel=False)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    print(json.dumps({"lines": int(res.lines.sum()), "games": games, "pieces": int(res.pieces.sum()),
                      "afterstates": int(res.afterstates.sum()), "wall_s": wall, "cpu_s": cpu}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mdptetris", help="path of a built mdptetris_play_games")
    parser.add_argument("--data", help="MDPtetris' data folder with pieces4.dat (default: ../data beside the "
                                       "binary's folder)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--games-20", type=int, default=1, help="full games per repeat on 10x20")
    parser.add_argument("--games-14", type=int, default=30, help="full games per repeat on 10x14")
    parser.add_argument("--out", default=str(HERE / "results" / "tetris_vs_c.json"))
    parser.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(*args.worker)
        return
    binary = Path(args.mdptetris) if args.mdptetris else None
    if binary is None or not binary.is_file() or not os.access(binary, os.X_OK):
        print("skipped: give --mdptetris PATH of a built mdptetris_play_games (docs/tetris.md, "
              "\"Against the C reference\", says how to build it)")
        return
    data = Path(args.data) if args.data else binary.resolve().parent.parent / "data"
    if not (data / "pieces4.dat").is_file():
        raise SystemExit(f"data: no pieces4.dat in {data} (give --data, MDPtetris' data folder)")
    rows = []
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for height, games in ((20, args.games_20), (14, args.games_14)):
                sides = ("mdptetris", "covariant") if rep % 2 == 0 else ("covariant", "mdptetris")
                rec = {}
                for side in sides:
                    r = run_c(binary, data, games, height, Path(tmp)) if side == "mdptetris" else \
                        run_ours(games, height, seed=rep)
                    r["lines_per_cpu_second"] = r["lines"] / r["cpu_s"]
                    r["mean_lines_per_game"] = r["lines"] / games
                    rec[side] = r
                row = {"board": f"10x{height}", "repeat": rep, "first": sides[0], **rec,
                       "ratio_lines_per_cpu_second": rec["covariant"]["lines_per_cpu_second"]
                       / rec["mdptetris"]["lines_per_cpu_second"]}
                rows.append(row)
                print(json.dumps({"board": row["board"], "repeat": rep,
                                  "covariant_lines_per_cpu_s": round(rec["covariant"]["lines_per_cpu_second"]),
                                  "mdptetris_lines_per_cpu_s": round(rec["mdptetris"]["lines_per_cpu_second"]),
                                  "ratio": round(row["ratio_lines_per_cpu_second"], 3)}), flush=True)
    meta = machine_meta(benchmark="tetris_vs_c", repeats=args.repeats, games_20=args.games_20,
                        games_14=args.games_14, mdptetris=str(binary), load_average_1min_before=load_before,
                        load_average_1min_after=os.getloadavg()[0])
    for board in ("10x20", "10x14"):
        ratios = [r["ratio_lines_per_cpu_second"] for r in rows if r["board"] == board]
        meta[f"ratio_{board}_min"], meta[f"ratio_{board}_max"] = min(ratios), max(ratios)
    write_results(args.out, meta, rows)


if __name__ == "__main__":
    main()
