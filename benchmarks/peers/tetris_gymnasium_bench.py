"""Placements per second of tetris-gymnasium 0.3.1's grouped-actions environment with its feature observation.

Run with the peer's own interpreter (benchmarks/.venv-tetris-gymnasium, see setup_tetris_gymnasium.sh); prints one
JSON line. The environment is ``GroupedActionsObservations(Tetris 10×20, observation_wrappers=[
FeatureVectorObservation])``: each step is one placement and returns the feature vector of every one of the
width × 4 grouped actions (its afterstate observation). The agent is greedy on those features (fewest holes, then
lowest bumpiness and height) among the legal actions, so games last; resets count in the time.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import tetris_gymnasium  # noqa: F401  (registers tetris_gymnasium/Tetris)
from tetris_gymnasium.wrappers.grouped import GroupedActionsObservations
from tetris_gymnasium.wrappers.observation import FeatureVectorObservation


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = gym.make("tetris_gymnasium/Tetris", width=10, height=20)
    env = GroupedActionsObservations(env, observation_wrappers=[FeatureVectorObservation(env)])
    obs, info = env.reset(seed=args.seed)
    width = 10
    placements = legal = lines = games = 0
    started = time.perf_counter()
    while time.perf_counter() - started < args.seconds:
        mask = np.asarray(info["action_mask"], dtype=bool)
        feats = np.asarray(obs, dtype=np.float64)  # (40, width + 3): heights, max height, holes, bumpiness
        score = -(4.0 * feats[:, width + 1] + feats[:, width + 2] + 0.5 * feats[:, :width].sum(axis=1))
        score[~mask] = -np.inf
        action = int(np.argmax(score))
        obs, _, terminated, truncated, info = env.step(action)
        placements += 1
        legal += int(mask.sum())
        lines += int(info.get("lines_cleared", 0))
        if terminated or truncated:
            games += 1
            obs, info = env.reset()
    wall = time.perf_counter() - started
    import importlib.metadata as md
    print(json.dumps({"peer": "tetris-gymnasium", "version": md.version("tetris-gymnasium"),
                      "placements_per_second": placements / wall, "legal_afterstates_per_second": legal / wall,
                      "grouped_observations_per_second": placements * 4 * width / wall,
                      "lines_per_second": lines / wall, "placements": placements, "games": games, "seconds": wall}))


if __name__ == "__main__":
    main()
