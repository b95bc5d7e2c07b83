"""Benchmark: learning Tetris from θ = 0 with the natural and the vanilla policy gradient (issue 5).

Training runs on a 10×10 board (games there are ~100× shorter than on 10×20, so an iteration is cheap) and every
learned weight vector is then evaluated by greedy play (argmax_a θᵀφ) on the standard 10×20 board; the feature
vectors have the same length on both boards (the width is 10), so the weights carry over unchanged.

Every stage is ``covariant.training.train(problem="tetris", features=…, board="10x10", method=…, iterations=…,
episodes=…, step="metric-length:ε", seed=…)`` — the loop of ``covariant tetris train`` with its Tetris defaults
(GPOMDP with β = 1 and the constant mean baseline, the per-step metric normalised per decision, games reduced to
per-game sums in compiled code, no evaluation during training).

1. BT-22, natural vs vanilla at equal samples: 60 iterations × 100 games, the same fixed-metric-length step rule
   (Δθ = ε d/√(dᵀGd), ε = 0.1), the same seed (1); only the direction differs (G⁺g or g). Natural games grow
   longer sooner, so at equal games it has placed more pieces; a third run gives vanilla ``--vanilla-long``
   iterations (default 180, 3×) so that it places more pieces than natural did (its weights are not saved).
2. BCTS, natural: a first stage as above, then a second stage from its weights (``theta=`` stage 1's θ) with 4×
   the games per iteration (400), half the step length (0.05) and seed 2.

When run for real, each learned vector is written to ``src/covariant/tetris/weights/<name>.json`` — the document
``covariant tetris train`` writes (``weights.json``: features, board, names, θ, iterations, games, pieces, wall
time, the resolved settings as ``config``) plus ``evaluation_10x20`` and a ``note``, and for the two-stage BCTS
run ``stages`` (both stages' settings) with the totals of both — and the evaluation is recorded in
``benchmarks/results/tetris_learning.json``. Evaluation games (seed 1000, the same games for every weight vector) can
be cut at ``--eval-max-pieces`` (0: never); the number of cut games is reported, and with cuts the mean is a lower
bound. ``--smoke`` runs every stage for a few iterations of a few games and writes the weights next to ``--out``
(never into the committed folder); ``--weights-dir`` sends them elsewhere.

Usage:
    python benchmarks/bench_tetris_learning.py [--eval-games 20] [--eval-max-pieces 2500000] [--only bt22|bcts]
        [--vanilla-long 180] [--out FILE] [--weights-dir DIR] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import machine_meta, write_results

from covariant.cli.train import _weights_document
from covariant.io import atomic_write_json
from covariant.loop import LoopState
from covariant.tetris.simulator import play_games
from covariant.training import TrainingResult, train

HERE = Path(__file__).resolve().parent
WEIGHTS = HERE.parent / "src" / "covariant" / "tetris" / "weights"


def evaluate(theta, features: str, games: int, max_pieces: int, seed: int) -> dict:
    started = time.perf_counter()
    res = play_games(theta, features, games, np.random.default_rng(seed), board=(10, 20), greedy=True,
                     max_pieces=max_pieces)
    return {**res.summary(), "board": "10x20", "policy": "greedy", "max_pieces": max_pieces,
            "wall_time_s": time.perf_counter() - started, "lines": res.lines.tolist()}


def run_stage(name: str, log=print, **options: Any) -> TrainingResult:
    """One training run of ``covariant.training.train(problem="tetris", **options)`` with a progress line every
    10 iterations (J: mean rows cleared per training game of the Gibbs policy at θ before the step)."""
    iterations = options["iterations"]

    def show(state: LoopState) -> None:
        r = state.record
        if r["iteration"] % 10 == 9 or r["iteration"] == iterations - 1:
            log(f"  {name} it {r['iteration'] + 1}: {r['J']:.1f} ± {r['J_stderr'] or 0:.1f} lines "
                f"(Gibbs, {options['board']}), {r['wall_time_total']:.0f} s", flush=True)

    return train(problem="tetris", callbacks=[show], **options)


def totals(result: TrainingResult) -> dict[str, Any]:
    """Games, pieces and wall time of a run (as in its weights document)."""
    doc = _weights_document(result)
    return {"iterations": doc["iterations"], "games": doc["total_games"], "pieces": doc["total_pieces"],
            "train_wall_time_s": doc["wall_time_s"]}


def save(folder: Path, name: str, result: TrainingResult, evaluation: dict, note: str,
         previous: dict | None = None) -> dict:
    doc = _weights_document(result)
    doc.update(evaluation_10x20={k: v for k, v in evaluation.items() if k != "lines"}, note=note)
    if previous is not None:  # a second stage: totals include the first
        doc["stages"] = [previous["config"], doc["config"]]
        for key in ("iterations", "total_games", "total_pieces"):
            doc[key] += previous[key]
        doc["wall_time_s"] = round(doc["wall_time_s"] + previous["wall_time_s"], 3)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / f"{name}.json", doc)
    return doc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--eval-games", type=int, default=20)
    parser.add_argument("--eval-max-pieces", type=int, default=2_500_000)
    parser.add_argument("--only", choices=("bt22", "bcts"), default=None)
    parser.add_argument("--vanilla-long", type=int, default=180)
    parser.add_argument("--out", default=None, help="default benchmarks/results/tetris_learning[_ONLY].json (smoke runs: benchmarks/out/)")
    parser.add_argument("--weights-dir", default=None,
                        help="where the weights documents go (default: the committed src/covariant/tetris/weights; "
                        "with --smoke: a weights folder beside --out)")
    parser.add_argument("--smoke", action="store_true",
                        help="a quick check that everything runs: 2 iterations × 10 games per stage (vanilla-long 3), "
                        "at most 2 evaluation games of at most 10 000 pieces; never writes the committed weights")
    args = parser.parse_args()
    out = args.out or str(HERE / ("out" if args.smoke else "results") / f"tetris_learning{'_' + args.only if args.only else ''}"
                                         f"{'_smoke' if args.smoke else ''}.json")
    if args.smoke:
        stage1, stage2 = {"iterations": 2, "episodes": 10}, {"iterations": 2, "episodes": 10}
        args.vanilla_long = min(args.vanilla_long, 3)
        args.eval_games = min(args.eval_games, 2)
        args.eval_max_pieces = min(args.eval_max_pieces or 10_000, 10_000)
    else:
        stage1, stage2 = {"iterations": 60, "episodes": 100}, {"iterations": 40, "episodes": 400}
    if args.weights_dir is not None:
        weights_dir = Path(args.weights_dir)
    else:
        weights_dir = Path(out).resolve().parent / "weights" if args.smoke else WEIGHTS
    common = {"board": "10x10", "seed": 1}
    rows = []
    if args.only in (None, "bt22"):
        for method in ("natural", "vanilla"):
            res = run_stage(f"bt22 {method}", features="bt22", method=method, step="metric-length:0.1",
                            **common, **stage1)
            ev = evaluate(res.theta, "bt22", args.eval_games, args.eval_max_pieces, seed=1000)
            name = "bt22" if method == "natural" else "bt22_vanilla"
            doc = save(weights_dir, name, res, ev,
                       f"BT-22 {method} gradient from θ = 0, trained on 10x10, evaluated on 10x20")
            rows.append({"name": name, "features": "bt22", "method": method, "train_board": "10x10",
                         "iterations": doc["iterations"], "games": doc["total_games"], "pieces": doc["total_pieces"],
                         "train_wall_time_s": doc["wall_time_s"],
                         "final_train_mean_lines": res.history[-1]["J"], "eval": ev})
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "eval"}),
                  json.dumps({k: v for k, v in ev.items() if k != "lines"}))
        if args.vanilla_long > 0:
            res = run_stage("bt22 vanilla long", features="bt22", method="vanilla", step="metric-length:0.1",
                            **common, iterations=args.vanilla_long, episodes=stage1["episodes"])
            ev = evaluate(res.theta, "bt22", args.eval_games, args.eval_max_pieces, seed=1000)
            rows.append({"name": "bt22_vanilla_long", "features": "bt22", "method": "vanilla", "train_board": "10x10",
                         **totals(res), "final_train_mean_lines": res.history[-1]["J"], "eval": ev})
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "eval"}),
                  json.dumps({k: v for k, v in ev.items() if k != "lines"}))
    if args.only in (None, "bcts"):
        res1 = run_stage("bcts stage 1", features="bcts", method="natural", step="metric-length:0.1", **common,
                         **stage1)
        first = _weights_document(res1)
        res2 = run_stage("bcts stage 2", features="bcts", method="natural", step="metric-length:0.05",
                         board="10x10", seed=2, theta=res1.theta.tolist(), **stage2)
        ev = evaluate(res2.theta, "bcts", args.eval_games, args.eval_max_pieces, seed=1000)
        doc = save(weights_dir, "bcts", res2, ev, "BCTS natural gradient from θ = 0 in two stages on 10x10 (the "
                   "second continues from the first), evaluated on 10x20", previous=first)
        rows.append({"name": "bcts", "features": "bcts", "method": "natural", "train_board": "10x10",
                     "iterations": doc["iterations"], "games": doc["total_games"], "pieces": doc["total_pieces"],
                     "train_wall_time_s": doc["wall_time_s"],
                     "final_train_mean_lines": res2.history[-1]["J"], "eval": ev})
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "eval"}),
              json.dumps({k: v for k, v in ev.items() if k != "lines"}))
    write_results(out, machine_meta(benchmark="tetris_learning", eval_games=args.eval_games,
                                    eval_max_pieces=args.eval_max_pieces, smoke=args.smoke,
                                    weights_dir=str(weights_dir)), rows)


if __name__ == "__main__":
    main()
