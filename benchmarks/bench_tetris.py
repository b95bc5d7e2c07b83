"""Benchmark: the Tetris simulator's speed, side by side with tetris-gymnasium 0.3.1 (issue 5).

covariant, in this process (10×20, greedy play, every feature of every afterstate computed):

* ``covariant tetris bench``'s measurement (:func:`covariant.cli.tetris.run_bench`): placements/s and
  afterstates/s with BT-22 features on one numba thread and on all, best of ``--repeats``;
* the same with Dellacherie's features and his hand weights (−1, 1, −1, −1, −4, −1): rows cleared per second, the
  figure quoted for the C reference MDPtetris;
* the Gymnasium environment ``covariant/Tetris-v0`` stepped from Python (a greedy agent over the afterstate features
  in ``info``), the like-for-like comparison with the peer's environment.

The peer, in its own environment (``bash benchmarks/peers/setup_tetris_gymnasium.sh``), runs
``benchmarks/peers/tetris_gymnasium_bench.py``: its ``GroupedActionsObservations`` environment with the
``FeatureVectorObservation`` wrapper (one step = one placement, returning the features of all width × 4 grouped
actions) for ``--peer-seconds``. Both run in this one invocation; compare the ratios, the machine is shared.

Usage:
    bash benchmarks/peers/setup_tetris_gymnasium.sh     # once
    python benchmarks/bench_tetris.py [--pieces 2000000] [--repeats 3] [--peer-seconds 20] [--env-seconds 10]
        [--no-peer] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
from _common import machine_meta, write_results

from covariant.cli.tetris import run_bench
from covariant.tetris.env import TetrisEnv
from covariant.tetris.simulator import play_games, set_threads

HERE = Path(__file__).resolve().parent
PEER_PYTHON = HERE / ".venv-tetris-gymnasium" / "bin" / "python"
PEER_SCRIPT = HERE / "peers" / "tetris_gymnasium_bench.py"
DELLACHERIE = np.array([-1.0, 1, -1, -1, -4, -1])


def dellacherie_rate(pieces: int, repeats: int) -> dict[str, float]:
    """Rows cleared and afterstates per second, Dellacherie's greedy player, one thread, best of ``repeats``."""
    set_threads(1)
    play_games(DELLACHERIE, "dellacherie", 1, np.random.default_rng(0), max_pieces=1000)
    best: dict[str, float] = {}
    for r in range(repeats):
        started = time.perf_counter()
        res = play_games(DELLACHERIE, "dellacherie", 2, np.random.default_rng(r), max_pieces=pieces // 2)
        wall = time.perf_counter() - started
        rec = {"lines_per_second": res.lines.sum() / wall, "afterstates_per_second": res.afterstates.sum() / wall,
               "placements_per_second": res.pieces.sum() / wall}
        if not best or rec["lines_per_second"] > best["lines_per_second"]:
            best = rec
    set_threads(None)
    return best


def env_rate(seconds: float) -> dict[str, float]:
    """covariant/Tetris-v0 stepped from Python by a greedy agent on the BCTS afterstate features in ``info``."""
    env = TetrisEnv(features="bcts")
    w = np.array([-12.63, 6.60, -9.22, -19.77, -13.08, -10.49, -1.61, -24.04])  # BCTS (Thiéry & Scherrer 2009)
    _, info = env.reset(seed=0)
    steps = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        mask = info["action_mask"].astype(bool)
        score = info["afterstate_features"] @ w
        score[~mask | info["game_over"]] = -np.inf
        _, _, terminated, truncated, info = env.step(int(np.argmax(score)))
        steps += 1
        if terminated or truncated:
            _, info = env.reset()
    return {"placements_per_second": steps / (time.perf_counter() - started)}


def run_peer(seconds: float) -> dict | None:
    if not PEER_PYTHON.exists():
        print("peer venv missing: bash benchmarks/peers/setup_tetris_gymnasium.sh")
        return None
    out = subprocess.run([str(PEER_PYTHON), str(PEER_SCRIPT), "--seconds", str(seconds)], capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pieces", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--peer-seconds", type=float, default=20.0)
    parser.add_argument("--env-seconds", type=float, default=10.0)
    parser.add_argument("--no-peer", action="store_true")
    parser.add_argument("--out", default=str(HERE / "results" / "tetris.json"))
    args = parser.parse_args()

    load_before = os.getloadavg()[0]  # the machine is shared: record how busy it was
    ours = run_bench("bt22", args.pieces, args.repeats)
    dell = dellacherie_rate(args.pieces, args.repeats)
    env = env_rate(args.env_seconds)
    peer = None if args.no_peer else run_peer(args.peer_seconds)
    rows = [{"what": "covariant simulator, BT-22, greedy", **ours},
            {"what": "covariant simulator, Dellacherie greedy, 1 thread", **dell},
            {"what": "covariant/Tetris-v0 from Python, 1 thread", **env}]
    meta = machine_meta(benchmark="tetris", pieces=args.pieces, repeats=args.repeats,
                        load_average_1min_before=load_before, load_average_1min_after=os.getloadavg()[0])
    if peer is not None:
        rows.append({"what": "tetris-gymnasium grouped + FeatureVectorObservation", **peer})
        p = peer["placements_per_second"]
        meta.update({"ratio_placements_1core_vs_peer": ours["placements_per_second"] / p,
                     "ratio_placements_all_cores_vs_peer": ours["placements_per_second_all_cores"] / p,
                     "ratio_env_vs_peer_env": env["placements_per_second"] / p})
    meta["speedup_all_cores"] = ours["afterstates_per_second_all_cores"] / ours["afterstates_per_second"]
    write_results(args.out, meta, rows)
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
