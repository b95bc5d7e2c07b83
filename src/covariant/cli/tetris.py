"""The ``covariant tetris {train,play,afterstates,bench}`` commands (``train`` is the shared training command,
:mod:`covariant.cli.train`). Bad input raises ValueError (the main command turns it into one line on stderr and
exit status 2)."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

from covariant.cli.options import integer as _int, json_line, progress, progress_shown, right_table
from covariant.cli.train import add_train_parser, run_train
from covariant.config import TETRIS_FEATURES as FEATURE_SETS
from covariant.tetris import WEIGHTS_DIR

PIECE_NAMES = ("I", "O", "T", "S", "Z", "L", "J")
"""The tetrominoes by name (``covariant.tetris.pieces.PIECE_NAMES``, without importing the simulator)."""

__all__ = ["add_tetris_parser", "load_weights", "run_tetris"]


def add_tetris_parser(sub: Any, name: str, summary: str) -> None:
    """Add ``tetris`` and its sub-commands to the main parser's sub-parsers ``sub``."""
    tp = sub.add_parser(name, help=summary, description="Tetris on a compiled bitboard simulator (10×20 by default, "
                        "pieces i.i.d. uniform, placement actions, reward = rows cleared) with the BT-22, Dellacherie and "
                        "BCTS feature sets and a Gibbs policy over afterstates.")
    tsub = tp.add_subparsers(dest="tetris_command", metavar="TETRIS_COMMAND", parser_class=type(tp))
    add_train_parser(tsub, "train", ("tetris",), "vanilla or natural policy gradient (any method and step rule) "
                     "from θ = 0 or given weights")
    p = tsub.add_parser("play", help="play games with learned weights",
                        description="Play games with the weights of a weights file (greedy argmax with --greedy, "
                        "otherwise the Gibbs policy) and report mean, median, max rows cleared and the standard error.")
    p.add_argument("--weights", required=True, help="a weights JSON file, or the name of a committed one "
                   f"({', '.join(committed_weights()) or 'none yet'})")
    p.add_argument("--episodes", type=_int, required=True, help="number of games")
    p.add_argument("--greedy", action="store_true", help="argmax policy instead of the Gibbs policy")
    p.add_argument("--board", default="10x20", help="board WIDTHxHEIGHT")
    p.add_argument("--seed", type=_int, default=0, help="seed")
    p.add_argument("--max-pieces", type=_int, default=0, help="cut games after this many pieces (0: no limit)")
    p.add_argument("--threads", type=_int, default=None, help="numba threads (default: all cores)")
    a = tsub.add_parser("afterstates", help="every placement of a piece on a board, with its features",
                        description="List every placement of PIECE on the board in FILE (one text line per row, "
                        "top first, '#' filled, '.' empty) with its rows cleared and feature vector.")
    a.add_argument("--board", required=True, metavar="FILE", help="board file")
    a.add_argument("--piece", required=True, choices=PIECE_NAMES, help="the current piece")
    a.add_argument("--features", choices=FEATURE_SETS, default="bcts", help="feature set")
    b = tsub.add_parser("bench", help="placements and afterstates per second, one core and all cores",
                        description="Greedy play on 10×20 with BT-22 features (all features computed for every "
                        "afterstate); placements/s and afterstates/s on one thread and on all.")
    b.add_argument("--features", choices=FEATURE_SETS, default="bt22", help="feature set")
    b.add_argument("--pieces", type=_int, default=2_000_000, help="pieces placed per measurement")
    b.add_argument("--repeats", type=_int, default=3, help="best of this many runs")
    for parser in (p, a, b):
        parser.add_argument("--json", action="store_true", help="print one JSON object")
    tp.set_defaults(handler=run_tetris)


def committed_weights() -> list[str]:
    """The names of the committed weights files (usable as ``--weights NAME``)."""
    return sorted(x.stem for x in WEIGHTS_DIR.glob("*.json"))


def load_weights(path_or_name: str) -> dict[str, Any]:
    """A weights document: ``{"features", "weights", ...}`` from a file or a committed name."""
    from covariant.io import read_json
    from covariant.tetris.features import FEATURE_SETS
    path = Path(path_or_name)
    if not path.exists() and (WEIGHTS_DIR / f"{path_or_name}.json").exists():
        path = WEIGHTS_DIR / f"{path_or_name}.json"
    if not path.exists():
        raise ValueError(f"weights: no file '{path_or_name}' and no committed weights of that name (committed: "
                         f"{', '.join(committed_weights()) or 'none'})")
    doc = read_json(path, "weights", path_or_name)
    if not isinstance(doc, dict) or "features" not in doc or "weights" not in doc:
        raise ValueError(f"weights: '{path}' needs the keys 'features' and 'weights'")
    if doc["features"] not in FEATURE_SETS:
        raise ValueError(f"weights: '{path}' has unknown features '{doc['features']}' (choose from "
                         f"{', '.join(FEATURE_SETS)})")
    w = doc["weights"]
    if not isinstance(w, list) or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in w):
        raise ValueError(f"weights: '{path}' 'weights' must be a list of finite numbers")
    return doc


def _cmd_play(args: argparse.Namespace, console: Any) -> int:
    import numpy as np

    from covariant.tetris.board import parse_board_size
    from covariant.tetris.features import n_features
    from covariant.samplers.streams import PLAY, StreamKey, check_count, path_words
    from covariant.tetris.simulator import GameBatch, play_games, set_threads
    doc = load_weights(args.weights)
    width, height = parse_board_size(args.board)
    need = n_features(doc["features"], width)
    if len(doc["weights"]) != need:
        raise ValueError(f"weights: {doc['features']} on a {width}-wide board needs {need} weights, the file has "
                         f"{len(doc['weights'])}")
    if args.episodes < 1:
        raise ValueError(f"episodes: must be an integer >= 1, got {args.episodes}")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"threads: must be an integer >= 1, got {args.threads}")
    threads = set_threads(args.threads)
    started = time.perf_counter()
    # game i depends on seeds[i] alone: word i of the command's keyed stream, as a training batch's games
    seeds = path_words(StreamKey(check_count(args.seed, "seed", 0), (PLAY,)), 0, args.episodes)
    # On a terminal the games are played a few at a time (one per thread) to show progress; the numbers are the
    # same as in one call, since each game reads only its own seed.
    chunk = threads if progress_shown(args.json) else args.episodes
    parts = []
    with progress(args.json) as bar:
        task = bar.add_task("games", total=args.episodes, status="")
        for first in range(0, args.episodes, chunk):
            parts.append(play_games(np.array(doc["weights"]), doc["features"], board=(width, height),
                                    greedy=args.greedy, max_pieces=args.max_pieces, seeds=seeds[first:first + chunk]))
            lines = sum(int(p.lines.sum()) for p in parts)
            bar.update(task, advance=len(parts[-1].lines), status=f"{lines:,} lines so far")
    res = GameBatch(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("lines", "pieces", "afterstates",
                                                                              "truncated")))
    wall = time.perf_counter() - started
    summary = {**res.summary(), "policy": "greedy" if args.greedy else "gibbs", "features": doc["features"],
               "board": f"{width}x{height}", "seed": args.seed, "threads": threads, "wall_time_s": wall,
               "lines": res.lines.tolist()}
    if args.json:
        console.file.write(json_line(summary))
        return 0
    table = right_table(f"{args.episodes} games, {summary['policy']} policy, {doc['features']}, {width}x{height}",
                        ("mean lines", "± s.e.", "median", "max", "pieces", "time [s]"))
    se = summary["stderr_lines"]
    table.add_row(f"{summary['mean_lines']:.1f}", "n/a" if se is None else f"{se:.1f}",
                  f"{summary['median_lines']:.0f}", str(summary["max_lines"]), str(summary["pieces"]), f"{wall:.2f}")
    console.print(table)
    if summary["truncated_games"]:
        console.print(f"{summary['truncated_games']} games were cut at {args.max_pieces} pieces (the mean is a lower "
                      "bound)")
    return 0


def _cmd_afterstates(args: argparse.Namespace, console: Any) -> int:
    from covariant.tetris.board import Board
    board = Board.from_file(args.board)
    after = board.afterstates(args.piece, args.features)
    if args.json:
        console.file.write(json_line(after.to_dict()))
        return 0
    table = right_table(f"{len(after)} placements of {args.piece} ({args.features} features)",
                        ("orientation", "column", "rows cleared", "game over", *after.feature_names), key_columns=2)
    for j in range(len(after)):
        table.add_row(str(after.orientation[j]), str(after.column[j]), str(after.rows_cleared[j]),
                      "yes" if after.game_over[j] else "no", *(f"{v:g}" for v in after.features[j]))
    console.print(table)
    return 0


def bench_weights(features: str, width: int = 10) -> Any:
    """The weights the benchmark plays with: the committed learned ones for the set, else Dellacherie-style."""
    import numpy as np

    from covariant.tetris.features import n_features
    path = WEIGHTS_DIR / f"{features}.json"
    if path.exists():
        doc = load_weights(str(path))
        if len(doc["weights"]) == n_features(features, width):
            return np.array(doc["weights"], dtype=np.float64)
    if features == "bt22":
        w = np.zeros(2 * width + 2)
        w[:width], w[width:2 * width - 1], w[2 * width - 1], w[2 * width] = -1.0, -1.0, -1.0, -10.0
        return w
    return np.array([-1.0, 1, -1, -1, -4, -1] + ([0.0, 0.0] if features == "bcts" else []))


def run_bench(features: str = "bt22", pieces: int = 2_000_000, repeats: int = 3,
              threads: tuple[int | None, ...] = (1, None), on_measurement: Any = None) -> dict[str, Any]:
    """Placements/s and afterstates/s of greedy play on 10×20 (best of ``repeats``), one thread and all;
    ``on_measurement(done)`` is called after each of the ``repeats × len(threads)`` measurements."""
    import numba
    import numpy as np

    from covariant.tetris.simulator import play_games, set_threads
    if pieces < 1000 or repeats < 1:
        raise ValueError("pieces: must be >= 1000 and repeats >= 1")
    w = bench_weights(features)
    play_games(w, features, 2, np.random.default_rng(0), max_pieces=1000)  # compile / load the cache
    out: dict[str, Any] = {"features": features, "board": "10x20", "policy": "greedy"}
    before = numba.get_num_threads()
    # The same games for every thread count (32 per thread at the most threads, each cut at pieces/games), so
    # the rates compare equal work: how fast a game runs depends on how far into it the pieces are.
    games = 32 * max(set_threads(n) for n in threads)
    best: dict[int | None, tuple[float, float, float]] = {}
    used: dict[int | None, int] = {}
    for r in range(repeats):  # interleaved, so that a change in the machine's speed hits every thread count
        for n in threads:
            used[n] = set_threads(n)
            started = time.perf_counter()
            res = play_games(w, features, games, np.random.default_rng(r), max_pieces=max(pieces // games, 1))
            wall = time.perf_counter() - started
            rec = (res.pieces.sum() / wall, res.afterstates.sum() / wall, res.lines.sum() / wall)
            if n not in best or rec[1] > best[n][1]:
                best[n] = rec
            if on_measurement is not None:
                on_measurement(r * len(threads) + threads.index(n) + 1)
    for n in threads:
        suffix = "" if n == 1 else "_all_cores"
        for j, what in enumerate(("placements", "afterstates", "lines")):
            out[f"{what}_per_second{suffix}"] = float(best[n][j])
        out[f"threads{suffix}"] = used[n]
    set_threads(before)
    return out


def _cmd_bench(args: argparse.Namespace, console: Any) -> int:
    with progress(args.json) as bar:
        task = bar.add_task("measurements", total=2 * args.repeats, status="")
        data = run_bench(args.features, args.pieces, args.repeats,
                         on_measurement=lambda done: bar.update(task, completed=done))
    if args.json:
        console.file.write(json_line(data))
        return 0
    table = right_table(f"greedy play on 10×20, {args.features} features (best of {args.repeats})",
                        ("threads", "placements/s", "afterstates/s", "lines/s"))
    for suffix in ("", "_all_cores"):
        table.add_row(str(data[f"threads{suffix}"]), f"{data[f'placements_per_second{suffix}']:,.0f}",
                      f"{data[f'afterstates_per_second{suffix}']:,.0f}", f"{data[f'lines_per_second{suffix}']:,.0f}")
    console.print(table)
    return 0


def run_tetris(args: argparse.Namespace, console: Any) -> int:
    """Run the parsed ``covariant tetris …`` command; returns the exit status."""
    commands = {"train": run_train, "play": _cmd_play, "afterstates": _cmd_afterstates, "bench": _cmd_bench}
    if getattr(args, "tetris_command", None) is None:
        raise ValueError("tetris: give a sub-command (train, play, afterstates or bench)")
    return commands[args.tetris_command](args, console)
