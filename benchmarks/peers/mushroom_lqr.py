"""Peer benchmark: MushroomRL 1.10 eNAC and GPOMDP on its own LQR.generate(dimensions=2, horizon=100, gamma=0.99).

Run with the benchmark's own venv (see setup_mushroom.sh), never the project's:

    benchmarks/.venv-mushroom/bin/python benchmarks/peers/mushroom_lqr.py --algorithm enac --eps 0.01 \
        --episodes 20 --fits 200 --sigma 0.5 --seed 0

The policy is MushroomRL's GaussianPolicy (fixed covariance sigma^2 I) over a LinearApproximator mean
u = K x from K = 0, updated by the algorithm's own AdaptiveOptimizer(eps) (a step of Euclidean length sqrt(eps)
along the algorithm's direction — for eNAC its natural gradient w, for GPOMDP the vanilla gradient). Each fit uses
``--episodes`` episodes of 100 steps through mushroom's Core.

Prints one JSON object: the policy weights K (row-major, output x input) after every fit, so the caller can score
each iterate exactly, and the wall time of all the learn calls (sampling + fit), hence env-steps/s.
"""
import argparse
import json
import os
import sys
import time

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import mushroom_rl
import numpy as np
from mushroom_rl.algorithms.policy_search import GPOMDP, eNAC
from mushroom_rl.approximators.parametric import LinearApproximator
from mushroom_rl.approximators.regressor import Regressor
from mushroom_rl.core import Core
from mushroom_rl.environments import LQR
from mushroom_rl.policy import GaussianPolicy
from mushroom_rl.utils.optimizers import AdaptiveOptimizer


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algorithm", choices=["enac", "gpomdp"], required=True)
    ap.add_argument("--eps", type=float, required=True, help="AdaptiveOptimizer eps (squared step length)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per fit")
    ap.add_argument("--fits", type=int, default=200)
    ap.add_argument("--sigma", type=float, default=0.5, help="fixed action standard deviation")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    np.random.seed(args.seed)  # mushroom's policies and environments use the global numpy RNG
    mdp = LQR.generate(dimensions=2, horizon=100, gamma=0.99)
    mu = Regressor(LinearApproximator, input_shape=mdp.info.observation_space.shape,
                   output_shape=mdp.info.action_space.shape)
    policy = GaussianPolicy(mu, args.sigma ** 2 * np.eye(mdp.info.action_space.shape[0]))
    algorithm = {"enac": eNAC, "gpomdp": GPOMDP}[args.algorithm]
    agent = algorithm(mdp.info, policy, AdaptiveOptimizer(eps=args.eps))
    core = Core(agent, mdp)
    weights = [policy.get_weights().tolist()]
    seconds = 0.0
    steps = 0
    for _ in range(args.fits):
        t0 = time.perf_counter()
        core.learn(n_episodes=args.episodes, n_episodes_per_fit=args.episodes, quiet=True)
        seconds += time.perf_counter() - t0
        steps += core._total_steps_counter  # the steps of this learn call
        w = policy.get_weights()
        weights.append(w.tolist())
        if not np.all(np.isfinite(w)):
            break
    print(json.dumps({
        "peer": "mushroom-rl", "version": mushroom_rl.__version__, "algorithm": args.algorithm, "eps": args.eps,
        "episodes_per_fit": args.episodes, "fits": len(weights) - 1, "sigma": args.sigma, "seed": args.seed,
        "steps": steps, "seconds": seconds, "steps_per_second": steps / seconds if seconds else None,
        "weights": weights, "numpy": np.__version__, "python": sys.version.split()[0],
    }))


if __name__ == "__main__":
    main()
