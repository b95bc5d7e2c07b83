"""Benchmark: learning Tetris from θ = 0 with the natural and the vanilla policy gradient (issue 5).

Training runs on a 10×10 board (games there are ~100× shorter than on 10×20, so an iteration is cheap) and every
learned weight vector is then evaluated by greedy play (argmax_a θᵀφ) on the standard 10×20 board; the feature
vectors have the same length on both boards (the width is 10), so the weights carry over unchanged.

1. BT-22, natural vs vanilla at equal samples: the same iterations × games, the same fixed-metric-length step rule
   (Δθ = ε d/√(dᵀGd)), the same seed; only the direction differs (G⁺g or g). Natural games grow longer sooner, so
   at equal games it has placed more pieces; a third run gives vanilla ``--vanilla-long`` iterations (default
   180, 3×) so that it places more pieces than natural did (its weights are not saved).
2. BCTS, natural: a first stage as above, then a second stage from its weights with 4× the games per iteration and
   half the step length.

Each learned vector is written to ``src/covariant/tetris/weights/<name>.json`` (with iterations, games, pieces and
wall time) and the evaluation is recorded in ``benchmarks/out/tetris_learning.json``. Evaluation games can be cut at
``--eval-max-pieces`` (0: never); the number of cut games is reported, and with cuts the mean is a lower bound.

Usage:
    python benchmarks/bench_tetris_learning.py [--eval-games 20] [--eval-max-pieces 2500000] [--only bt22|bcts]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _common import machine_meta, write_results

from covariant.io import atomic_write_json
from covariant.tetris.simulator import play_games
from covariant.tetris.train import TetrisTrainConfig, train_tetris, weights_document

HERE = Path(__file__).resolve().parent
WEIGHTS = HERE.parent / "src" / "covariant" / "tetris" / "weights"


def evaluate(theta, features: str, games: int, max_pieces: int, seed: int) -> dict:
    started = time.perf_counter()
    res = play_games(theta, features, games, np.random.default_rng(seed), board=(10, 20), greedy=True,
                     max_pieces=max_pieces)
    return {**res.summary(), "board": "10x20", "policy": "greedy", "max_pieces": max_pieces,
            "wall_time_s": time.perf_counter() - started, "lines": res.lines.tolist()}


def run_stage(name: str, config: TetrisTrainConfig, theta0=None, log=print):
    def show(r):
        if r["iteration"] % 10 == 9 or r["iteration"] == config.iterations - 1:
            log(f"  {name} it {r['iteration'] + 1}: {r['mean_lines']:.1f} ± {r['stderr_lines'] or 0:.1f} lines "
                f"(Gibbs, {config.board[0]}x{config.board[1]}), {r['wall_time']:.0f} s")
    return train_tetris(config, theta0=theta0, on_iteration=show)


def save(name: str, result, evaluation: dict, note: str, previous: dict | None = None) -> dict:
    doc = weights_document(result, evaluation_10x20={k: v for k, v in evaluation.items() if k != "lines"},
                           note=note)
    if previous is not None:  # a second stage: totals include the first
        doc["stages"] = [previous["config"], doc["config"]]
        for key in ("iterations", "total_games", "total_pieces"):
            doc[key] += previous[key]
        doc["wall_time_s"] = round(doc["wall_time_s"] + previous["wall_time_s"], 3)
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    atomic_write_json(WEIGHTS / f"{name}.json", doc)
    return doc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--eval-games", type=int, default=20)
    parser.add_argument("--eval-max-pieces", type=int, default=2_500_000)
    parser.add_argument("--only", choices=("bt22", "bcts"), default=None)
    parser.add_argument("--vanilla-long", type=int, default=180)
    parser.add_argument("--out", default=None, help="default benchmarks/out/tetris_learning[_ONLY].json")
    args = parser.parse_args()
    out = args.out or str(HERE / "out" / f"tetris_learning{'_' + args.only if args.only else ''}.json")
    rows = []
    if args.only in (None, "bt22"):
        for method in ("natural", "vanilla"):
            cfg = TetrisTrainConfig(features="bt22", method=method, board=(10, 10), iterations=60, games=100,
                                    step_size=0.1, seed=1)
            res = run_stage(f"bt22 {method}", cfg)
            ev = evaluate(res.theta, "bt22", args.eval_games, args.eval_max_pieces, seed=1000)
            name = "bt22" if method == "natural" else "bt22_vanilla"
            doc = save(name, res, ev, f"BT-22 {method} gradient from θ = 0, trained on 10x10, evaluated on 10x20")
            rows.append({"name": name, "features": "bt22", "method": method, "train_board": "10x10",
                         "iterations": doc["iterations"], "games": doc["total_games"], "pieces": doc["total_pieces"],
                         "train_wall_time_s": doc["wall_time_s"],
                         "final_train_mean_lines": res.history[-1]["mean_lines"], "eval": ev})
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "eval"}),
                  json.dumps({k: v for k, v in ev.items() if k != "lines"}))
        if args.vanilla_long > 0:
            cfg = TetrisTrainConfig(features="bt22", method="vanilla", board=(10, 10), iterations=args.vanilla_long,
                                    games=100, step_size=0.1, seed=1)
            res = run_stage("bt22 vanilla long", cfg)
            ev = evaluate(res.theta, "bt22", args.eval_games, args.eval_max_pieces, seed=1000)
            last = res.history[-1]
            rows.append({"name": "bt22_vanilla_long", "features": "bt22", "method": "vanilla", "train_board": "10x10",
                         "iterations": args.vanilla_long, "games": last["total_games"], "pieces": last["total_pieces"],
                         "train_wall_time_s": res.wall_time, "final_train_mean_lines": last["mean_lines"],
                         "eval": ev})
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "eval"}),
                  json.dumps({k: v for k, v in ev.items() if k != "lines"}))
    if args.only in (None, "bcts"):
        cfg1 = TetrisTrainConfig(features="bcts", method="natural", board=(10, 10), iterations=60, games=100,
                                 step_size=0.1, seed=1)
        res1 = run_stage("bcts stage 1", cfg1)
        first = weights_document(res1)
        cfg2 = TetrisTrainConfig(features="bcts", method="natural", board=(10, 10), iterations=40, games=400,
                                 step_size=0.05, seed=2)
        res2 = run_stage("bcts stage 2", cfg2, theta0=res1.theta)
        ev = evaluate(res2.theta, "bcts", args.eval_games, args.eval_max_pieces, seed=1000)
        doc = save("bcts", res2, ev, "BCTS natural gradient from θ = 0 in two stages on 10x10 (the second "
                   "continues from the first), evaluated on 10x20", previous=first)
        rows.append({"name": "bcts", "features": "bcts", "method": "natural", "train_board": "10x10",
                     "iterations": doc["iterations"], "games": doc["total_games"], "pieces": doc["total_pieces"],
                     "train_wall_time_s": doc["wall_time_s"],
                     "final_train_mean_lines": res2.history[-1]["mean_lines"], "eval": ev})
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "eval"}),
              json.dumps({k: v for k, v in ev.items() if k != "lines"}))
    write_results(out, machine_meta(benchmark="tetris_learning", eval_games=args.eval_games,
                                         eval_max_pieces=args.eval_max_pieces), rows)


if __name__ == "__main__":
    main()
