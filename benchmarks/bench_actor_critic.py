"""Learning benchmark: vanilla, natural, eNAC and NAC on the two-state MDP and a 20-state random MDP (issue 4).

Average reward, tabular softmax, GPOMDP with the β trace and a mean baseline for the gradient, the per-step
metric for every step rule. All four methods get the same samples per iteration (``--episodes`` paths of
``--horizon`` steps). Each method runs a small step-size sweep (constant α and backtracking ε, see ``SWEEP``) over
``--seeds`` seeds; its best setting is the one with the smallest median number of env-steps until the exact J
of the iterate first reaches 95% of the optimal J (the paper's 1.9 on the two-state MDP).

Problems: the paper's two-state MDP from its start policy (``--episodes`` paths of ``--horizon`` steps per
iteration), and ``random_model(20, 4, default_rng(0), concentration=0.05)`` with rewards uniform on [0, 1] (drawn
next from the same generator), from θ = 0, with the same env-steps per iteration as 100 paths (eNAC's regression
has 81 unknowns there; fewer paths than that leave it under-determined); its optimal J comes from relative value
iteration.

Second part: at the start θ of each problem, the spread of the natural direction at equal samples — eNAC's
regression vs the solve G⁺g of the GPOMDP gradient in the per-step metric — over ``--repeats`` batches, as the
mean squared error to the exact natural gradient (relative to its squared norm), split into bias² and variance.
The batches come from ``FiniteModelSampler(model, horizon).sample`` (one generator, seed 123, per problem and
batch size); eNAC is ``critics.enac_fit``, G⁺g is ``solvers.solve`` of ``estimators.estimate``'s metric and gradient.

Each learning run is ``covariant.training.train(model=…, method=…, objective="average", horizon=…, episodes=…,
step="RULE:SIZE", theta=…, seed=…)`` — the loop of ``covariant train`` (the random MDP goes in as a temporary
JSON model file).

    python benchmarks/bench_actor_critic.py [--seeds 3] [--iterations 200] [--episodes 10] [--horizon 100]
        [--repeats 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine_meta, write_results

from covariant import FiniteModel, Objective, TabularSoftmaxPolicy, analyze, random_model, two_state_mdp
from covariant.critics import enac_fit
from covariant.estimators import EstimatorSettings, Reduction, estimate
from covariant.models import load_model
from covariant.samplers import FiniteModelSampler
from covariant.solvers import solve
from covariant.training import train

METHODS = ("vanilla", "natural", "enac", "nac")
SWEEP = [("constant", a) for a in (0.1, 0.3, 1.0, 3.0, 10.0)] + [("backtracking", e) for e in (0.1, 0.3)]


def optimal_average_reward(model: FiniteModel, tol: float = 1e-12, max_sweeps: int = 100_000) -> float:
    """Relative value iteration on the aperiodic transform P' = ½(P + I) (same optimal gain, Puterman §8.5.4)."""
    P = 0.5 * (model.transitions + np.eye(model.n_states)[:, None, :])
    h = np.zeros(model.n_states)
    for _ in range(max_sweeps):
        new = (model.rewards + np.einsum("sat,t->sa", P, h)).max(axis=1)
        gain = new - h
        if gain.max() - gain.min() < tol:
            return float(0.5 * (gain.max() + gain.min()))
        h = new - new[0]
    raise RuntimeError("relative value iteration did not converge")


def problems(args: argparse.Namespace) -> list[tuple[str, FiniteModel, np.ndarray, int, int]]:
    """(name, model, start θ, paths per iteration, path length): the random MDP has 81 unknowns in eNAC's
    regression, so it gets more, shorter paths (the same env-steps per iteration as the two-state runs)."""
    rng = np.random.default_rng(0)
    base = random_model(20, 4, rng, concentration=0.05)
    rewards = rng.uniform(0.0, 1.0, size=(20, 4))
    random20 = FiniteModel(base.transitions, rewards, base.start, name="random-20")
    two = two_state_mdp()
    start_two = TabularSoftmaxPolicy(2, 2).theta_from_logits(np.log([[0.8, 0.2], [0.1, 0.9]]))
    short = max(1, args.episodes * args.horizon // 100)
    return [("two-state", two, start_two, args.episodes, args.horizon),
            ("random-20", random20, np.zeros(80), 100, short)]


def first_reaching(history: tuple[dict, ...], level: float) -> int | None:
    for h in history:
        if h["exact_J"] is not None and h["exact_J"] >= level:
            return int(h["iteration"])
    return None


def model_spec(model: FiniteModel, folder: Path) -> str:
    """What ``train(model=…)`` takes: the built-in name, or a JSON file of the model (read back identical)."""
    if model.name == "two-state":
        return "two-state"
    path = folder / f"{model.name}.json"
    path.write_text(json.dumps(model.to_mapping()))
    back = load_model(str(path))
    assert all(np.array_equal(a, b) for a, b in ((back.transitions, model.transitions),
                                                 (back.rewards, model.rewards), (back.start, model.start)))
    return str(path)


def learning(args: argparse.Namespace) -> list[dict]:
    with tempfile.TemporaryDirectory() as folder:
        return _learning(args, Path(folder))


def _learning(args: argparse.Namespace, folder: Path) -> list[dict]:
    rows = []
    for name, model, theta0, episodes, horizon in problems(args):
        spec = model_spec(model, folder)
        steps_per_iteration = episodes * horizon
        policy = TabularSoftmaxPolicy(model.n_observations, model.n_actions)
        j_star = optimal_average_reward(model)
        target = 0.95 * j_star
        print(f"\n{name}: optimal J {j_star:.4f}, target {target:.4f}, start J "
              f"{analyze(model, policy, theta0, Objective.average()).J:.4f}; {episodes} paths x {horizon} steps per "
              f"iteration; env-steps to the target "
              f"(median over {args.seeds} seeds; budget {args.iterations * steps_per_iteration})")
        for method in METHODS:
            best = None
            for rule, size in SWEEP:
                started = time.perf_counter()
                hits = []
                for seed in range(args.seeds):
                    result = train(model=spec, method=method, objective="average", horizon=horizon,
                                   iterations=args.iterations, episodes=episodes, step=f"{rule}:{size}", seed=seed,
                                   theta=theta0.tolist())
                    hit = first_reaching(result.history, target)
                    hits.append(None if hit is None else (hit + 1) * steps_per_iteration)
                median = float(np.median([np.inf if h is None else h for h in hits]))
                row = {"problem": name, "method": method, "rule": rule, "step_size": size,
                       "steps_to_target": hits, "median": median if np.isfinite(median) else None,
                       "reached": sum(h is not None for h in hits), "optimal_J": j_star, "target": target,
                       "episodes": episodes, "horizon": horizon,
                       "wall_s": time.perf_counter() - started}
                rows.append(row)
                if best is None or (row["reached"], -median) > (best["reached"], -(best["median"] or np.inf)):
                    best = row
            assert best is not None
            med = "never" if best["median"] is None else f"{best['median']:.0f}"
            print(f"  {method:>8}: best {best['rule']} {best['step_size']:g}: median {med} env-steps, "
                  f"{best['reached']}/{args.seeds} seeds reached")
            best["best_of_sweep"] = True
    return rows


def direction_spread(args: argparse.Namespace) -> list[dict]:
    rows = []
    reduction = Reduction(Objective.average(), EstimatorSettings(estimator="gpomdp", baseline="mean",
                                                                  metric="per-step", beta=0.95))
    print(f"\nnatural direction at the start θ over {args.repeats} batches: MSE / ‖G⁺∇J‖² (bias², variance)")
    for name, model, theta0, _, horizon in problems(args):
        policy = TabularSoftmaxPolicy(model.n_observations, model.n_actions)
        objective = Objective.average()
        exact = analyze(model, policy, theta0, objective).natural_gradient
        sampler = FiniteModelSampler(model, horizon)
        for episodes in (10, 100, 1000):
            estimates: dict[str, list[np.ndarray]] = {"enac": [], "G+g": []}
            rng = np.random.default_rng(123)
            for _ in range(args.repeats):
                batch = sampler.sample(policy, theta0, episodes, rng)
                estimates["enac"].append(enac_fit(policy, theta0, batch, objective).natural)
                est = estimate(policy, theta0, batch, reduction)
                estimates["G+g"].append(solve(est.metric, est.gradient.gradient).x)
            norm2 = float(exact @ exact)
            for kind, values in estimates.items():
                stack = np.array(values)
                bias2 = float(((stack.mean(axis=0) - exact) ** 2).sum()) / norm2
                variance = float(stack.var(axis=0).sum()) / norm2
                rows.append({"problem": name, "episodes": episodes, "horizon": horizon, "estimator": kind,
                             "relative_mse": bias2 + variance, "relative_bias2": bias2,
                             "relative_variance": variance, "repeats": args.repeats})
                print(f"  {name:>9} N={episodes:<4} {kind:>4}: MSE {bias2 + variance:.4f} "
                      f"(bias² {bias2:.4f}, variance {variance:.4f})")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--out", default="benchmarks/results/actor_critic.json")
    args = parser.parse_args()
    started = time.perf_counter()
    rows = learning(args) + direction_spread(args)
    write_results(args.out, machine_meta(wall_s=time.perf_counter() - started, **vars(args)), rows)


if __name__ == "__main__":
    main()
