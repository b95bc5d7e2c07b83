"""BT-22 Tetris learning over several training seeds: how much of a learned level is the seed.

``bench_tetris_learning.py`` trains each recorded weight vector once, from one seed, and its standard error is over
the 20 evaluation games of that one vector. A different training seed draws other games and learns another vector,
whose greedy level on 10×20 can differ by a factor of ten (greedy Tetris scores are heavy-tailed). This script
trains the BT-22 runs of that benchmark — the Gibbs policy from θ = 0 on 10×10, 60 iterations × 100 games, GPOMDP
with the constant mean baseline, the per-step metric, the fixed-metric-length step ε = 0.1, natural or vanilla
direction — from each of ``--seeds`` training seeds, and evaluates every learned vector on the same 20 greedy
games on 10×20 (seed 1000, cut at ``--eval-max-pieces``), like that benchmark.

It runs on this tree's ``covariant.training.train``; with ``PYTHONPATH=<tree before the one-pipeline refactor>/src``
it runs that tree's Tetris trainer (``covariant.tetris.train.train_tetris``) with the same settings instead, so
that the two trees' distributions over seeds can be compared (their games differ: the old trainer seeded games
from one generator, the shared loop from keyed per-game streams). Weights are not written.

Usage:
    python benchmarks/bench_tetris_seeds.py [--seeds 1-8] [--methods natural,vanilla] [--eval-games 20]
        [--eval-max-pieces 5000000] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import machine_meta, write_record  # noqa: E402

import covariant  # noqa: E402
from covariant.tetris.simulator import play_games  # noqa: E402


def parse_seeds(text: str) -> list[int]:
    """``"1-8"`` or ``"1,3,5"`` → a list of seeds."""
    if "-" in text:
        lo, hi = (int(x) for x in text.split("-", 1))
        return list(range(lo, hi + 1))
    return [int(x) for x in text.split(",")]


def train_bt22(method: str, seed: int) -> tuple[np.ndarray, dict[str, Any]]:
    """θ after 60 × 100 games on 10×10 from θ = 0, and the last iteration's training figures."""
    started = time.perf_counter()
    try:
        from covariant.training import train
    except ImportError:  # the tree before the one-pipeline refactor
        from covariant.tetris.train import TetrisTrainConfig, train_tetris

        cfg = TetrisTrainConfig(features="bt22", method=method, board=(10, 10), iterations=60, games=100,
                                step_size=0.1, seed=seed)
        res = train_tetris(cfg)
        last = res.history[-1]
        return np.asarray(res.theta), {"train_J": last["mean_lines"], "pieces": last["total_pieces"],
                                       "train_wall_time_s": time.perf_counter() - started, "trainer": "train_tetris"}
    res = train(problem="tetris", features="bt22", method=method, step="metric-length:0.1", board="10x10",
                seed=seed, iterations=60, episodes=100)
    pieces = sum(r["pieces"] for r in res.history)
    return np.asarray(res.theta), {"train_J": res.history[-1]["J"], "pieces": pieces,
                                   "train_wall_time_s": time.perf_counter() - started, "trainer": "training.train"}


def evaluate(theta: np.ndarray, games: int, max_pieces: int) -> dict[str, Any]:
    """The benchmark's evaluation: greedy play on 10×20 of the same games (seed 1000) for every vector."""
    res = play_games(theta, "bt22", games, np.random.default_rng(1000), board=(10, 20), greedy=True,
                     max_pieces=max_pieces)
    return {k: v for k, v in res.summary().items() if k in ("mean_lines", "stderr_lines", "median_lines",
                                                            "truncated_games")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="1-8", help="training seeds: a range 1-8 or a list 1,2,3")
    parser.add_argument("--methods", default="natural,vanilla")
    parser.add_argument("--eval-games", type=int, default=20)
    parser.add_argument("--eval-max-pieces", type=int, default=5_000_000)
    parser.add_argument("--out", default=None, help="JSON results (default benchmarks/out/tetris_seeds.json)")
    args = parser.parse_args()
    out = Path(args.out or HERE / "out" / "tetris_seeds.json")
    rows, summary = [], {}
    for method in args.methods.split(","):
        means = []
        for seed in parse_seeds(args.seeds):
            theta, fig = train_bt22(method, seed)
            ev = evaluate(theta, args.eval_games, args.eval_max_pieces)
            means.append(ev["mean_lines"])
            rows.append({"method": method, "seed": seed, **fig, **ev})
            print(f"  {method:8s} seed {seed}: train J {fig['train_J']:7.1f}  greedy 10x20 {ev['mean_lines']:9.1f}"
                  f" ± {ev['stderr_lines']:7.1f}  ({fig['train_wall_time_s']:.1f} s)", flush=True)
        summary[method] = {"seeds": len(means), "mean_of_means": statistics.fmean(means),
                           "median_of_means": statistics.median(means), "min": min(means), "max": max(means)}
        print(f"{method}: greedy means over {len(means)} seeds: median {statistics.median(means):.0f}, "
              f"range {min(means):.0f}–{max(means):.0f}, mean {statistics.fmean(means):.0f}", flush=True)
    meta = {**machine_meta(), **vars(args), "covariant_from": str(Path(covariant.__file__).parent)}
    write_record(out, {"meta": meta, "summary": summary, "rows": rows})
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
