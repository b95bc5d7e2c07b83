"""Peer benchmark: MushroomRL 1.10 GPOMDP on its own FiniteMDP.

Run with the benchmark's own venv (see setup_mushroom.sh), never the project's:

    benchmarks/.venv-mushroom/bin/python benchmarks/peers/mushroom_gpomdp.py \
        --states 50 --actions 4 --horizon 100 --episodes 100 --seed 0 --repeats 3 --json

What is timed:
  * "steps_per_second": one ``core.learn(n_episodes=N, n_episodes_per_fit=N)``,
    i.e. N episodes of ``horizon`` steps sampled through mushroom's Core plus a
    single GPOMDP fit over them (GPOMDP accumulates its per-step score sums and
    baselines inside ``fit``).
  * "sampling_steps_per_second": ``core.evaluate(n_episodes=N)`` alone (same
    Core loop, no fit).
Each figure is the best of ``--repeats`` runs after one untimed warm-up.

Note: MushroomRL's GPOMDP._compute_gradient recomputes the per-step baseline
(a mean over all N episodes) inside its loop over episodes, so one fit costs
O(N^2 * H * d). At S=50, A=4, H=100 the fit dominates from N ~ 100 on
(N=1000: ~140 s per learn call on a 2-core machine, so the whole run with
--repeats 3 is ~10 minutes). Sampling alone is linear in N.
"""
import argparse
import json
import os
import sys
import time

# pygame (imported by mushroom_rl.environments) prints a banner to stdout.
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402

import mushroom_rl  # noqa: E402
from mushroom_rl.algorithms.policy_search import GPOMDP  # noqa: E402
from mushroom_rl.core import Core  # noqa: E402
from mushroom_rl.environments import FiniteMDP  # noqa: E402
from mushroom_rl.policy import ParametricPolicy  # noqa: E402
from mushroom_rl.utils.optimizers import SGDOptimizer  # noqa: E402


class TabularSoftmaxPolicy(ParametricPolicy):
    """Boltzmann policy with one parameter per (state, action) pair.

    With one-hot features phi(s, a) = e_{s*A + a}, the logits are
    theta[s*A + a], so pi(a|s) = softmax(theta[s*A : s*A + A])[a] and
    grad log pi(a|s) = phi(s, a) - sum_b pi(b|s) phi(s, b).
    MushroomRL 1.10 ships no numpy discrete-action ParametricPolicy
    (its Boltzmann is a TD policy over Q-values), hence this class.
    """

    def __init__(self, n_states, n_actions, theta=None):
        super().__init__()
        self._n_states = n_states
        self._n_actions = n_actions
        size = n_states * n_actions
        self._theta = np.zeros(size) if theta is None else np.array(theta, dtype=float)
        self._add_save_attr(_n_states="primitive", _n_actions="primitive", _theta="numpy")

    def _probs(self, s):
        logits = self._theta[s * self._n_actions:(s + 1) * self._n_actions]
        z = np.exp(logits - logits.max())
        return z / z.sum()

    def __call__(self, state, action=None):
        pi = self._probs(int(state[0]))
        return pi if action is None else pi[int(action[0])]

    def draw_action(self, state):
        pi = self._probs(int(state[0]))
        return np.array([np.random.choice(self._n_actions, p=pi)])

    def diff_log(self, state, action):
        s = int(state[0])
        a = int(action[0])
        g = np.zeros(self._theta.size)
        lo = s * self._n_actions
        g[lo:lo + self._n_actions] = -self._probs(s)
        g[lo + a] += 1.0
        return g

    def set_weights(self, weights):
        self._theta = np.array(weights, dtype=float)

    def get_weights(self):
        return self._theta

    @property
    def weights_size(self):
        return self._theta.size


def random_finite_mdp(n_states, n_actions, gamma, horizon, seed, start):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))  # (S, A, S)
    rew = rng.standard_normal((n_states, n_actions, n_states))
    if start == "uniform":
        mu = np.full(n_states, 1.0 / n_states)
    else:
        mu = rng.dirichlet(np.ones(n_states))
    return FiniteMDP(p, rew, mu, gamma=gamma, horizon=horizon)


def best_time(fn, repeats):
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=50)
    ap.add_argument("--actions", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--lr", type=float, default=1e-3, help="fixed SGD step size")
    ap.add_argument("--start", choices=["uniform", "dirichlet"], default="uniform")
    ap.add_argument("--no-sampling", action="store_true", help="skip the evaluate()-only timing")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.episodes < 2:
        ap.error("GPOMDP.fit needs at least 2 episodes per fit")

    np.random.seed(args.seed)  # mushroom's FiniteMDP and our policy use the global numpy RNG
    mdp = random_finite_mdp(args.states, args.actions, args.gamma, args.horizon, args.seed, args.start)
    policy = TabularSoftmaxPolicy(args.states, args.actions)
    agent = GPOMDP(mdp.info, policy, SGDOptimizer(lr=args.lr))
    core = Core(agent, mdp)
    n = args.episodes

    # Sanity check: FiniteMDP never reports absorbing states for Dirichlet rows,
    # so every episode must run the full horizon.
    ds = core.evaluate(n_episodes=n, quiet=True)
    lasts = sum(1 for sample in ds if sample[-1])
    if len(ds) != n * args.horizon or lasts != n:
        raise SystemExit(f"unexpected dataset: {len(ds)} steps, {lasts} episode ends")
    steps = n * args.horizon

    learn_s = best_time(lambda: core.learn(n_episodes=n, n_episodes_per_fit=n, quiet=True), args.repeats)
    if core._total_steps_counter != steps:
        raise SystemExit(f"learn took {core._total_steps_counter} steps, expected {steps}")
    result = {
        "peer": "mushroom-rl",
        "version": mushroom_rl.__version__,
        "states": args.states,
        "actions": args.actions,
        "horizon": args.horizon,
        "episodes": n,
        "steps": steps,
        "seconds": learn_s,
        "steps_per_second": steps / learn_s,
    }
    if not args.no_sampling:
        eval_s = best_time(lambda: core.evaluate(n_episodes=n, quiet=True), args.repeats)
        result["sampling_seconds"] = eval_s
        result["sampling_steps_per_second"] = steps / eval_s
    result.update({
        "seed": args.seed,
        "repeats": args.repeats,
        "gamma": args.gamma,
        "lr": args.lr,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
    })

    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>26}: {v}")


if __name__ == "__main__":
    main()
