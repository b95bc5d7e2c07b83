"""The compiled Tetris simulator against hand-computed boards and an independent cell-by-cell reference.

The reference below works on lists of cells, drops a piece by moving it down one row at a time until it would
overlap, and computes every feature from its definition in docs/tetris.md; it shares nothing with the bitboard
kernels but the piece shapes (which are checked separately).
"""

from __future__ import annotations

import numpy as np
import pytest

from covariant.tetris.board import Board, parse_board_size
from covariant.tetris.features import feature_names, n_features
from covariant.tetris.pieces import N_ORIENT, PIECE_NAMES, orientation_cells
from covariant.tetris.policy import gibbs_probs
from covariant.tetris.simulator import play_games, sample_learning_batch

# ---------------------------------------------------------------------------------------------------------------
# Reference implementation (cells; row 0 at the bottom)
# ---------------------------------------------------------------------------------------------------------------

def ref_heights(grid, W):
    return [max([r + 1 for r in range(len(grid)) if grid[r][c]], default=0) for c in range(W)]


def ref_drop(grid, cells, x, W, H):
    """Drop from far above until the next row down would overlap or leave the floor; returns (grid, y)."""
    g = [row[:] for row in grid] + [[False] * W for _ in range(8)]
    y = len(g) - 4

    def free(yy):
        return all(yy + r >= 0 and not g[yy + r][x + c] for c, r in cells)

    while free(y - 1):
        y -= 1
    for c, r in cells:
        g[y + r][x + c] = True
    return g, y


def ref_features(grid, W, H, landing, eroded):
    h = ref_heights(grid, W)
    top = max(h + [H])

    def cell(r, c):
        return r < len(grid) and grid[r][c]

    holes = hole_depth = 0
    hole_rows = set()
    for c in range(W):
        for r in range(h[c]):
            if not cell(r, c):
                holes += 1
                hole_depth += sum(cell(rr, c) for rr in range(r + 1, h[c]))
                hole_rows.add(r)
    row_tr = 0
    for r in range(max(H, top)):
        line = [True] + [cell(r, c) for c in range(W)] + [True]
        row_tr += sum(line[i] != line[i + 1] for i in range(W + 1)) if (r < H or any(line[1:-1])) else 0
    col_tr = 0
    for c in range(W):
        col = [True] + [cell(r, c) for r in range(max(H, top))]
        col_tr += sum(col[i] != col[i + 1] for i in range(len(col) - 1))
    wells = 0
    for c in range(W):
        depth = 0
        for r in range(top + 4, h[c] - 1, -1):
            left = c == 0 or cell(r, c - 1)
            right = c == W - 1 or cell(r, c + 1)
            if left and right:
                depth += 1
                wells += depth
            else:
                depth = 0
    bt = h + [abs(h[c + 1] - h[c]) for c in range(W - 1)] + [max(h), holes, 1]
    dell = [landing, eroded, row_tr, col_tr, holes, wells]
    return {"bt22": bt, "dellacherie": dell, "bcts": dell + [hole_depth, len(hole_rows)]}


def ref_afterstates(grid, W, H, piece):
    out = []
    for o in range(int(N_ORIENT[piece])):
        cells = orientation_cells(piece, o)
        w = max(c for c, _ in cells) + 1
        ph = max(r for _, r in cells) + 1
        for x in range(W - w + 1):
            g, y = ref_drop(grid, cells, x, W, H)
            over = y + ph > H
            full = [] if over else [r for r in range(y, y + ph) if all(g[r])]
            eroded = len(full) * sum(1 for _, r in cells if y + r in full)
            g = [row for r, row in enumerate(g) if r not in full]
            while len(g) > H + 4:
                g.pop()  # drop empty rows from the top
            out.append((o, x, len(full), over, ref_features(g, W, H, y + (ph + 1) / 2, eroded), g))
    return out


def random_reachable_grid(rng, W, H, n_pieces):
    """A board reached by dropping random pieces at random places (it has holes, wells and overhangs)."""
    grid = [[False] * W for _ in range(H)]
    for _ in range(n_pieces):
        options = [a for a in ref_afterstates(grid, W, H, int(rng.integers(7))) if not a[3]]
        if not options:
            break
        g = options[int(rng.integers(len(options)))][5]
        grid = [row[:] for row in g[:H]]
    return grid


def board_of(grid, W, H):
    return Board.from_cells([grid[r] for r in range(H - 1, -1, -1)])


# ---------------------------------------------------------------------------------------------------------------

def test_orientations_are_the_distinct_rotations():
    assert dict(zip(PIECE_NAMES, N_ORIENT.tolist())) == {"I": 2, "O": 1, "T": 4, "S": 2, "Z": 2, "L": 4, "J": 4}
    for p in range(7):
        shapes = {orientation_cells(p, o) for o in range(int(N_ORIENT[p]))}
        assert len(shapes) == N_ORIENT[p]
        cells = list(orientation_cells(p, 0))
        for _ in range(4):  # every quarter turn of orientation 0 is one of the orientations
            cells = [(-r, c) for c, r in cells]
            mx, my = min(c for c, _ in cells), min(r for _, r in cells)
            assert tuple(sorted((c - mx, r - my) for c, r in cells)) in shapes
        for o in range(int(N_ORIENT[p])):
            assert len(orientation_cells(p, o)) == 4


HAND_BOARD = """\
..........
..........
#.........
##..#.....
###.##.###
"""


def test_hand_board_flat_I_all_feature_sets():
    # Worked example of docs/tetris.md: I flat at column 0 lands on column 0 (height 3) in row 4 (counted from 1).
    board = Board.from_text(HAND_BOARD)
    assert board.heights.tolist() == [3, 2, 1, 0, 2, 1, 0, 1, 1, 1]
    expected = {
        "bt22": [4, 4, 4, 4, 2, 1, 0, 1, 1, 1] + [0, 0, 0, 2, 1, 1, 1, 0, 0] + [4, 6, 1],
        "dellacherie": [4, 0, 14, 16, 6, 1],
        "bcts": [4, 0, 14, 16, 6, 1, 6, 3],
    }
    for fs, want in expected.items():
        a = board.afterstates("I", fs)
        assert (a.orientation[0], a.column[0], a.rows_cleared[0], a.game_over[0]) == (0, 0, 0, False)
        assert a.features[0].tolist() == want, fs
        assert len(a.feature_names) == len(want)


def test_hand_board_well_holes_and_depth():
    board = Board.from_text("......\n......\n#.....\n#.#...\n#.#..#\n#.##.#\n")
    a = board.afterstates("O", "bcts")
    j = int(np.flatnonzero(a.column == 4)[0])
    # landing 2 + 1.5; row transitions 4+4+4+2+2+2; column transitions 1+1+1+1+3+1; holes 2 (column 4);
    # wells: column 1 is a well 3 deep (1+2+3), column 3 one cell (1); hole depth 2+2; two rows with holes.
    assert a.features[j].tolist() == [3.5, 0, 18, 8, 2, 7, 4, 2]


def test_line_clear_and_eroded_cells():
    board = Board.from_text("." * 10 + "\n" + ("." * 10 + "\n") * 4 + "#########.\n")
    a = board.afterstates("I", "dellacherie")
    j = int(np.flatnonzero((a.orientation == 1) & (a.column == 9))[0])
    assert a.rows_cleared[j] == 1
    # landing (1 + 4)/2; eroded 1 row × 1 cell; rows 3 × 2 + 3 empty × 2; columns 9 × 1 + 1; no holes or wells
    assert a.features[j].tolist() == [2.5, 1, 12, 10, 0, 0]
    lines, over = board.place("I", 1, 9)
    assert (lines, over) == (1, False)
    assert board.heights.tolist() == [0] * 9 + [3] and board.filled == 3


def test_game_over_placement_is_flagged():
    board = Board.from_text("....\n#...\n#...\n#...\n")
    a = board.afterstates("I", "bt22")
    vertical_on_col0 = (a.orientation == 1) & (a.column == 0)
    assert a.game_over[vertical_on_col0].all() and not a.game_over[~vertical_on_col0].any()
    assert board.place("I", 1, 0) == (0, True) and board.game_over
    with pytest.raises(ValueError, match="game is over"):
        board.afterstates("O")
    with pytest.raises(ValueError, match="game is over"):
        board.place("O", 0, 2)


@pytest.mark.parametrize("size", [(10, 20), (6, 8)])
def test_afterstates_match_reference_on_random_boards(size):
    W, H = size
    rng = np.random.default_rng(7)
    for trial in range(6):
        grid = random_reachable_grid(rng, W, H, n_pieces=int(rng.integers(3, 4 * H)))
        board = board_of(grid, W, H)
        for piece in range(7):
            ref = ref_afterstates(grid, W, H, piece)
            for fs in ("bt22", "dellacherie", "bcts"):
                a = board.afterstates(piece, fs)
                assert len(a) == len(ref)
                for j, (o, x, lines, over, feats, _) in enumerate(ref):
                    assert (a.orientation[j], a.column[j], a.rows_cleared[j], bool(a.game_over[j])) == \
                        (o, x, lines, over)
                    if not over:
                        np.testing.assert_array_equal(a.features[j], feats[fs], err_msg=f"{fs} {trial} {piece}")


def test_place_matches_reference_drop():
    W, H = 7, 9
    rng = np.random.default_rng(3)
    grid = [[False] * W for _ in range(H)]
    board = Board(W, H)
    for _ in range(40):
        piece = int(rng.integers(7))
        options = [a for a in ref_afterstates(grid, W, H, piece) if not a[3]]
        if not options:
            break
        o, x, lines, _, _, g = options[int(rng.integers(len(options)))]
        assert board.place(piece, o, x) == (lines, False)
        grid = [row[:] for row in g[:H]]
        assert board.cells().tolist() == [grid[r] for r in range(H - 1, -1, -1)]
        assert board.heights.tolist() == ref_heights(grid, W)


def test_board_text_errors():
    with pytest.raises(ValueError, match="line 2 has 3 cells"):
        Board.from_text("....\n...\n....\n....\n")
    with pytest.raises(ValueError, match="'x'"):
        Board.from_text("....\n..x.\n....\n....\n")
    with pytest.raises(ValueError, match="full row"):
        Board.from_text("....\n....\n....\n####\n")
    with pytest.raises(ValueError, match="width must be"):
        Board.from_text("...\n...\n...\n...\n")
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        parse_board_size("10by20")
    assert parse_board_size("10x20") == (10, 20)
    assert Board.from_text(HAND_BOARD).to_text() == HAND_BOARD


# ---------------------------------------------------------------------------------------------------------------
# The compiled game loop against a Python replay of the same random stream
# ---------------------------------------------------------------------------------------------------------------

MASK64 = (1 << 64) - 1


def py_splitmix(state):
    state = (state + 0x9E3779B97F4A7C15) & MASK64
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return state, z ^ (z >> 31)


def py_play(theta, fs, W, H, seed, beta):
    """One Gibbs-policy game replayed in Python: numpy policy formulas, Board for the afterstates."""
    board = Board(W, H)
    state = int(seed)
    d = len(theta)
    out = {"lines": 0, "pieces": 0, "z": np.zeros(d), "y": np.zeros(d), "f": np.zeros((d, d)), "ret": 0.0,
           "steps": 0}
    trace, ret_trace = np.zeros(d), 0.0
    while True:
        state, bits = py_splitmix(state)
        piece = ((bits >> 32) * 7) >> 32
        a = board.afterstates(int(piece), fs)
        out["pieces"] += 1
        if a.game_over.all():
            return out
        p = gibbs_probs(theta, a.features, a.game_over)
        state, bits = py_splitmix(state)
        u = (bits >> 11) / 2.0 ** 53
        chosen = int(np.flatnonzero(np.cumsum(p) > u)[0]) if (np.cumsum(p) > u).any() else int(np.flatnonzero(p)[-1])
        mu = p @ a.features
        psi = a.features[chosen] - mu
        out["z"] += psi
        out["f"] += ((a.features - mu) * p[:, None]).T @ (a.features - mu)
        trace = beta * trace + psi
        ret_trace = beta * ret_trace + 1.0
        out["steps"] += 1
        r, _ = board.place(int(piece), int(a.orientation[chosen]), int(a.column[chosen]))
        out["lines"] += r
        out["y"] += r * trace
        out["ret"] += r * ret_trace


@pytest.mark.parametrize("fs", ["bt22", "bcts"])
def test_compiled_game_loop_matches_python_replay(fs):
    W, H = 6, 10
    d = n_features(fs, W)
    theta = np.random.default_rng(1).normal(scale=0.4, size=d)
    theta[:] = -np.abs(theta)
    if fs == "bcts":
        theta[1] = 0.8  # reward eroded cells, so that rows are cleared
    beta = 0.9
    batch = sample_learning_batch(theta, fs, 5, np.random.default_rng(11), board=(W, H), beta=beta)
    seeds = np.random.default_rng(11).integers(0, 2 ** 63 - 1, size=5, dtype=np.int64).astype(np.uint64)
    assert batch.lines.sum() > 0
    for i in range(5):
        ref = py_play(theta, fs, W, H, int(seeds[i]), beta)
        assert (batch.lines[i], batch.pieces[i], batch.steps[i]) == (ref["lines"], ref["pieces"], ref["steps"])
        np.testing.assert_allclose(batch.score_sums[i], ref["z"], atol=1e-9)
        np.testing.assert_allclose(batch.trace_sums[i], ref["y"], atol=1e-9)
        np.testing.assert_allclose(batch.fisher_sums[i], ref["f"], atol=1e-9)
        assert batch.return_sums[i] == pytest.approx(ref["ret"])


def test_games_are_reproducible_and_thread_independent():
    theta = np.array([-1.0, 1, -1, -1, -4, -1])
    a = play_games(theta, "dellacherie", 6, np.random.default_rng(5), board=(8, 8), greedy=False)
    b = play_games(theta, "dellacherie", 6, np.random.default_rng(5), board=(8, 8), greedy=False, parallel=False)
    assert a.lines.tolist() == b.lines.tolist() and a.pieces.tolist() == b.pieces.tolist()
    c = play_games(theta, "dellacherie", 6, np.random.default_rng(6), board=(8, 8), greedy=False)
    assert c.pieces.tolist() != a.pieces.tolist()


def test_dellacherie_greedy_survives_and_piece_frequencies_are_uniform():
    # Dellacherie's hand weights (Fahey 2003) are known to clear hundreds of thousands of rows on 10×20: a capped
    # run must survive its 20 000 pieces, clearing 0.4 rows per piece up to what is left on the board.
    theta = np.array([-1.0, 1, -1, -1, -4, -1])
    res = play_games(theta, "dellacherie", 2, np.random.default_rng(0), board=(10, 20), max_pieces=20_000)
    assert res.truncated.all()
    assert np.all(np.abs(res.lines - 0.4 * 20_000) <= 20)
    # Piece frequencies of the generator (the replay test above shows the kernel draws exactly these):
    # chi-square over 70 000 draws, 6 degrees of freedom.
    state, counts = 123, np.zeros(7)
    for _ in range(70_000):
        state, bits = py_splitmix(state)
        counts[((bits >> 32) * 7) >> 32] += 1
    chi2 = float(((counts - 10_000) ** 2 / 10_000).sum())
    assert chi2 < 22.5  # p ≈ 0.001


def test_feature_names_and_bad_weights():
    assert len(feature_names("bt22", 10)) == 22 and feature_names("bcts")[-1] == "rows_with_holes"
    with pytest.raises(ValueError, match="need 22 weights"):
        play_games(np.zeros(3), "bt22", 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="features: unknown"):
        play_games(np.zeros(3), "nope", 1, np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------------------------
# The Tetris sampler: games seeded from the keyed stream, any split of a batch gives the same per-game sums
# ---------------------------------------------------------------------------------------------------------------

SUM_FIELDS = ("values", "lengths", "terminated", "signal_scores", "unit_scores", "baseline_total", "baseline_count",
              "scores", "returns", "metric_scores", "fisher", "metric_weight", "critic_scores", "critic_returns")
DELL_THETA = np.array([-0.3, 0.6, -0.2, -0.25, -0.5, -0.15])


def tetris_setup(max_pieces=0, beta=None, estimator="gpomdp"):
    from covariant.estimators import EstimatorSettings, Reduction
    from covariant.objectives import make_objective
    from covariant.samplers.tetris import TetrisSampler
    from covariant.tetris.policy import GibbsPolicy

    sampler = TetrisSampler("dellacherie", "6x8", max_pieces)
    reduction = Reduction(make_objective("finite", max_pieces or None, episodic=True),
                          EstimatorSettings(estimator, "constant", "per-step", beta, "step"))
    return sampler, GibbsPolicy(sampler.n_params), reduction


def assert_same_sums(a, b):
    for name in SUM_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.summary == b.summary


@pytest.mark.parametrize("max_pieces, beta", [(0, None), (12, 0.9)])
def test_tetris_sampler_ranges_join_to_the_whole_batch(max_pieces, beta):
    from covariant.batch import PathSums
    from covariant.samplers.streams import StreamKey, path_words

    sampler, policy, reduction = tetris_setup(max_pieces, beta)
    key = StreamKey.for_iteration(4, 2)
    whole = sampler.sample_sums(policy, DELL_THETA, 23, key, reduction)
    for cut in (1, 9, 22):
        parts = [sampler.sample_sums(policy, DELL_THETA, cut, key, reduction),
                 sampler.sample_sums(policy, DELL_THETA, 23 - cut, key, reduction, first_path=cut)]
        assert_same_sums(whole, PathSums.concatenate(parts))
    # game i is the simulator's game seeded by the i-th word of the key's stream, and the sums are its sums
    from covariant.tetris.simulator import learning_sums

    ref = learning_sums(DELL_THETA, "dellacherie", path_words(key, 0, 23), board=(6, 8), beta=beta or 1.0,
                        max_pieces=max_pieces)
    assert whole.values.tolist() == ref.lines.tolist() and whole.lengths.tolist() == ref.steps.tolist()
    assert whole.signal_scores.tobytes() == ref.trace_sums.tobytes()
    assert whole.unit_scores.tobytes() == ref.score_sums.tobytes()
    assert whole.fisher.tobytes() == ref.fisher_sums.tobytes()
    assert whole.baseline_total.tobytes() == ref.return_sums.tobytes()
    assert whole.terminated.tolist() == (~ref.truncated).tolist()
    assert whole.summary == {"pieces": int(ref.pieces.sum()), "truncated_games": int(ref.truncated.sum()),
                             "afterstates": int(ref.afterstates.sum())}
    assert whole.values.sum() > 0 and (ref.truncated.any() if max_pieces else not ref.truncated.any())
    other = sampler.sample_sums(policy, DELL_THETA, 23, StreamKey.for_iteration(4, 3), reduction)
    assert other.lengths.tolist() != whole.lengths.tolist()


def test_tetris_sampler_trial_sums_replay_ranges_and_refusals():
    from covariant.batch import TrialSums
    from covariant.samplers.streams import StreamKey, path_words
    from covariant.tetris.policy import GibbsPolicy
    from covariant.tetris.simulator import trial_sums

    sampler, policy, reduction = tetris_setup(beta=0.9)
    key = StreamKey(7, (1,))
    trials = DELL_THETA + 0.1 * np.random.default_rng(0).normal(size=(3, 6))
    whole = sampler.trial_sums(policy, DELL_THETA, trials, 15, key, reduction)
    joined = TrialSums.concatenate([sampler.trial_sums(policy, DELL_THETA, trials, 6, key, reduction),
                                    sampler.trial_sums(policy, DELL_THETA, trials, 9, key, reduction, first_path=6)])
    ref = trial_sums(DELL_THETA, trials, "dellacherie", path_words(key, 0, 15), board=(6, 8), beta=0.9)
    for name in ("kl", "signal", "unit"):
        assert getattr(whole, name).tobytes() == getattr(joined, name).tobytes(), name
    assert whole.kl.tobytes() == ref.kl.tobytes() and whole.signal.tobytes() == ref.ratio_trace.tobytes()
    assert whole.unit.tobytes() == ref.ratio_sum.tobytes() and np.all(whole.kl > 0)
    with pytest.raises(ValueError, match="gather: Tetris games are reduced"):
        sampler.sample(policy, DELL_THETA, 4, key)
    with pytest.raises(ValueError, match="rng: Tetris games are seeded from a StreamKey"):
        sampler.sample_sums(policy, DELL_THETA, 4, np.random.default_rng(0), reduction)
    with pytest.raises(ValueError, match="policy: Tetris with the dellacherie features"):
        sampler.sample_sums(GibbsPolicy(5), np.zeros(5), 4, key, reduction)


def test_tetris_sampler_play_is_the_simulator_on_the_keyed_seeds():
    from covariant.samplers.streams import StreamKey, path_words

    sampler, _, _ = tetris_setup()
    key = StreamKey(3, (0, 1))
    theta = np.array([-1.0, 1, -1, -1, -4, -1])
    for greedy in (True, False):
        got = sampler.play(theta, 6, key, board=(8, 8), greedy=greedy, max_pieces=200)
        ref = play_games(theta, "dellacherie", seeds=path_words(key, 0, 6), board=(8, 8), greedy=greedy,
                         max_pieces=200).summary()
        assert got == ref and got["games"] == 6
