"""covariant/Tetris-v0 through Gymnasium: API conformance, masks, features and rewards that agree with the
simulator."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import covariant  # noqa: F401  (registers the environments)
from covariant.tetris.board import Board
from covariant.tetris.env import TetrisEnv


def test_passes_gymnasium_checker():
    env = gymnasium.make("covariant/Tetris-v0", width=6, height=8)
    assert isinstance(env.unwrapped, TetrisEnv)
    check_env(env.unwrapped, skip_render_check=True)


def test_episode_agrees_with_the_board_and_ends_at_game_over():
    env = TetrisEnv(width=6, height=6, features="dellacherie", render_mode="ansi")
    obs, info = env.reset(seed=3)
    shadow = Board(6, 6)
    total, done, steps = 0.0, False, 0
    rng = np.random.default_rng(0)
    while not done:
        mask = info["action_mask"].astype(bool)
        valid = np.flatnonzero(mask)
        expected = shadow.afterstates(obs["piece"], "dellacherie")
        np.testing.assert_array_equal(info["afterstate_features"][valid], expected.features)
        assert not mask[len(expected):].any()
        a = int(rng.choice(valid))
        obs, reward, terminated, truncated, info = env.step(a)
        lines, over = shadow.place(expected.piece, int(expected.orientation[a]), int(expected.column[a]))
        assert reward == lines and terminated == over and not truncated
        assert obs["board"].astype(bool).tolist() == shadow.cells().tolist()
        total += reward
        done = terminated
        steps += 1
    assert steps > 1 and info["pieces"] == steps and info["lines"] == total
    with pytest.raises(RuntimeError, match="game is over"):
        env.step(0)
    assert isinstance(env.render(), str)
    env.reset(seed=1)
    n_valid = int(env._info()["action_mask"].sum())
    _, reward, terminated, _, info = env.step(n_valid)  # the first masked index
    assert terminated and reward == 0 and info["invalid_action"]


def test_seeding_reproduces_pieces():
    a, b = TetrisEnv(), TetrisEnv()
    pa = [a.reset(seed=5)[0]["piece"]] + [a.step(0)[0]["piece"] for _ in range(10)]
    pb = [b.reset(seed=5)[0]["piece"]] + [b.step(0)[0]["piece"] for _ in range(10)]
    assert pa == pb
