"""The `covariant tetris` commands: outputs that agree with the library, files written, bad input exits 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from covariant.cli import main
from covariant.cli.tetris import load_weights
from covariant.tetris import WEIGHTS_DIR
from covariant.tetris.board import Board

BOARD = "..........\n..........\n#.........\n##..#.....\n###.##.###\n"


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_afterstates_json(tmp_path, capsys):
    path = tmp_path / "board.txt"
    path.write_text(BOARD)
    code, out, _ = run(capsys, "tetris", "afterstates", "--board", str(path), "--piece", "I", "--features",
                       "bcts", "--json")
    assert code == 0
    data = json.loads(out)
    assert len(data["placements"]) == 17
    first = data["placements"][0]
    assert {k: first[k] for k in ("orientation", "column", "rows_cleared")} == \
        {"orientation": 0, "column": 0, "rows_cleared": 0}
    assert first["features"] == [4, 0, 14, 16, 6, 1, 6, 3]  # the hand-computed worked example
    verticals = [p for p in data["placements"] if p["orientation"] == 1]
    assert [p["column"] for p in verticals] == list(range(10))


def test_train_play_round_trip(tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, _ = run(capsys, "tetris", "train", "--features", "dellacherie", "--method", "natural",
                          "--iterations", "3", "--episodes", "20", "--board", "6x8", "--seed", "1", "--out",
                          str(out), "--json")
    assert code == 0
    printed = json.loads(stdout)
    final = printed["final"]
    assert final["iteration"] == 2 and final["episodes"] == 20
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert len(history) == 3 and all(h["accepted"] for h in history)
    assert history[-1]["total_steps"] == sum(h["steps"] for h in history) and all(h["pieces"] > 0 for h in history)
    doc = load_weights(str(out / "weights.json"))
    assert doc["features"] == "dellacherie" and len(doc["weights"]) == 6 and doc["iterations"] == 3
    assert doc["total_games"] == 60 and doc["total_pieces"] == sum(h["pieces"] for h in history)
    assert doc["weights"] == printed["theta"] == json.loads((out / "theta.json").read_text())["theta"]
    assert (out / "learning.png").stat().st_size > 1000
    # same seed, same run (the natural method is the default)
    code, stdout2, _ = run(capsys, "tetris", "train", "--features", "dellacherie", "--iterations", "3", "--episodes",
                           "20", "--board", "6x8", "--seed", "1", "--out", str(tmp_path / "again"), "--json")
    assert code == 0 and json.loads(stdout2)["theta"] == doc["weights"]
    code, stdout, _ = run(capsys, "tetris", "play", "--weights", str(out / "weights.json"), "--episodes", "5",
                          "--board", "6x8", "--greedy", "--json")
    assert code == 0
    res = json.loads(stdout)
    lines = np.array(res["lines"], dtype=float)
    assert res["mean_lines"] == pytest.approx(lines.mean()) and res["max_lines"] == lines.max()
    assert res["stderr_lines"] == pytest.approx(lines.std(ddof=1) / np.sqrt(5))


def test_play_draws_its_games_from_the_keyed_stream_of_its_seed(capsys):
    """``tetris play --seed s``: game i is the game of seed word i of the stream (s, (PLAY,)) — any prefix of the
    games is the shorter command's, another seed gives other games, and a negative seed is refused by name."""
    from covariant.samplers.streams import PLAY, StreamKey, path_words
    from covariant.tetris.simulator import play_games
    weights = np.array(load_weights("bt22")["weights"])
    flags = ["tetris", "play", "--weights", "bt22", "--max-pieces", "200", "--json"]
    code, stdout, _ = run(capsys, *flags, "--episodes", "6", "--seed", "3")
    assert code == 0
    expected = play_games(weights, "bt22", board=(10, 20), greedy=False, max_pieces=200,
                          seeds=path_words(StreamKey(3, (PLAY,)), 0, 6))
    assert json.loads(stdout)["lines"] == expected.lines.tolist()
    code, stdout, _ = run(capsys, *flags, "--episodes", "4", "--seed", "3")
    assert json.loads(stdout)["lines"] == expected.lines.tolist()[:4]
    code, stdout, _ = run(capsys, *flags, "--episodes", "6", "--seed", "4")
    assert json.loads(stdout)["lines"] != expected.lines.tolist()
    code, _, err = run(capsys, *flags, "--episodes", "2", "--seed", "-1")
    assert code == 2 and "seed" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", sorted(p.stem for p in WEIGHTS_DIR.glob("*.json")))
def test_committed_weights_load_and_play(name, capsys):
    doc = load_weights(name)
    code, stdout, _ = run(capsys, "tetris", "play", "--weights", name, "--episodes", "2", "--max-pieces", "300",
                          "--greedy", "--json")
    assert code == 0 and json.loads(stdout)["games"] == 2
    assert doc["iterations"] >= 1 and doc["total_games"] >= 1 and doc["wall_time_s"] > 0


def test_bench_json(capsys):
    code, stdout, _ = run(capsys, "tetris", "bench", "--pieces", "4000", "--repeats", "1", "--json")
    assert code == 0
    data = json.loads(stdout)
    for key in ("placements_per_second", "afterstates_per_second", "placements_per_second_all_cores",
                "afterstates_per_second_all_cores"):
        assert data[key] > 0
    assert data["afterstates_per_second"] > 5 * data["placements_per_second"]  # ≥ 9 placements per piece


@pytest.mark.parametrize("argv, needle", [
    (["tetris", "train", "--iterations", "1", "--episodes", "1", "--out", "{tmp}"], "episodes: must be >= 2"),
    (["tetris", "train", "--iterations", "1", "--episodes", "4", "--board", "3x20", "--out", "{tmp}"],
     "board: width"),
    (["tetris", "train", "--games", "4", "--out", "{tmp}"], "unrecognized arguments: --games"),  # now --episodes
    (["tetris", "play", "--weights", "{tmp}/missing.json", "--episodes", "2"], "committed: bcts, bt22, bt22_vanilla"),
    (["tetris", "play", "--weights", "{tmp}/bad.json", "--episodes", "2"], "needs the keys"),
    (["tetris", "afterstates", "--board", "{tmp}/board.txt", "--piece", "Q"], "invalid choice"),
    (["tetris", "afterstates", "--board", "{tmp}/ragged.txt", "--piece", "I"], "line 2 has 3 cells"),
    (["tetris"], "give a sub-command"),
])
def test_bad_input_exits_2(tmp_path, capsys, argv, needle):
    (tmp_path / "bad.json").write_text('{"weights": [1]}')
    (tmp_path / "board.txt").write_text(BOARD)
    (tmp_path / "ragged.txt").write_text("....\n...\n....\n....\n")
    code, _, err = run(capsys, *[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert code == 2 and needle in err and "Traceback" not in err
    assert err.count("\n") == 1


def test_board_file_round_trip(tmp_path):
    path = tmp_path / "b.txt"
    path.write_text(BOARD)
    assert Board.from_file(path).to_text() == BOARD


def test_committed_learned_weights_survive_on_10x20():
    # The committed natural-gradient weights were evaluated at a mean of ~2 900 (BT-22) and over a million (BCTS)
    # rows per game on 10×20 (benchmarks/RESULTS.md); θ = 0 clears no row at all. BCTS must survive both
    # 5 000-piece games; BT-22 (a heavy-tailed level: its 20 evaluation games ranged from 77 to 14 478 rows) must
    # clear at least 250 rows a game on these two 2 000-piece games.
    from covariant.tetris.simulator import play_games

    zero = play_games(np.zeros(22), "bt22", 2, np.random.default_rng(0), greedy=True, max_pieces=2000)
    assert zero.lines.max() == 0
    doc = load_weights("bt22")
    res = play_games(np.array(doc["weights"]), doc["features"], 2, np.random.default_rng(0), greedy=True,
                     max_pieces=2000)
    assert res.lines.min() >= 250, res.lines
    doc = load_weights("bcts")
    res = play_games(np.array(doc["weights"]), doc["features"], 2, np.random.default_rng(0), greedy=True,
                     max_pieces=5000)
    assert res.truncated.all()
