"""TRPO's own updates recomputed by covariant (issue 12): on the same batch and the same weights, is ours' natural
direction TRPO's, and how do the MuJoCo recipe's two departures from TRPO's step — the network's steps on
standardised inputs (``policy-inputs normalised``) and the step measured in the metric G rather than in G + δI —
change the step TRPO would have taken?

The batches come from ``benchmarks/peers/sb3_trpo_batches.py`` (sb3-contrib TRPO's rollouts, weights, gradient,
search direction and accepted step at chosen updates). For each, with ours' 64-64 tanh Gaussian network
(``mlp:64,64``, float64) holding TRPO's weights:

* ``gradient``: ours' g = (1/N) Σ_t Â_t ∇ log π(a_t|o_t) (per-sample scores, TRPO's normalised advantages) against
  TRPO's own policy-objective gradient: their relative difference (TRPO computes in float32).
* ``advantages`` (dumps that keep the rollout's rewards and values): ours' GAE(λ)
  (:func:`covariant.estimators.gae_weights`) on TRPO's own rollout — its rewards (γ·V(terminal observation) added on
  a truncation, as its buffer holds them), its critic's values, its episode starts, and V of the observation after
  the rollout's last step — against the advantages TRPO computed from them: their relative difference
  (:func:`rollout_advantages`).
* ``critic_float32``, ``critic_float64`` (dumps that keep the critic's fit): ours' fit of V from TRPO's critic
  weights and Adam state before its fit, on its λ-returns and in its minibatch orders, in either type, against the
  weights and values TRPO's fit ended with (:func:`critic_fit`).
* ``direction``: ours' CG on the per-step metric G = (1/N) Σ_t F(o_t) (the exact Gauss–Newton product) with damping
  0.1·d, 15 iterations, the iterate taken (TRPO's solve in ours' units, :func:`bench_deeprl.trpo_region`), against
  TRPO's direction s/d (TRPO's KL is a mean over the d action dimensions, so its H + 0.1 I is (G + 0.1·d I)/d and the
  two CG runs are the same up to that factor): cosine and relative difference. TRPO's CG runs in float32, where
  rounding costs CG its conjugacy once the metric is ill-conditioned (σ small), so ``float32_*`` is the same 15
  iterations with the product and every vector in float32 (:func:`float32_cg`), and ``nearest_*`` the float64 iterate
  (of 1 … 15) nearest TRPO's direction: how many exact iterations TRPO's 15 are worth.
* Four steps on the batch, each reported by its quadratic KL ½ΔᵀGΔ (per step, the whole action distribution), its
  first-order gain gᵀΔ, the mean change of log σ over the action dimensions, and its cosine with TRPO's direction:
  ``trpo`` (TRPO's proposed step, √(2·0.01/sᵀ(H + δI)s)·s, before its line search), ``trpo-accepted`` (what its
  line search kept), ``raw`` (the recipe's step length √(0.02·d) measured in G, on TRPO's direction) and
  ``recipe`` (the recipe's direction: the same solve in the coordinates of the network on inputs standardised by
  the observations' moments so far, :class:`covariant.metric.PulledBackMetric`, to the recipe's tolerance 1e-3, and
  its length measured in G). The recipe's moments here have no random-action pilot in front (the dump's are TRPO's
  rollouts' alone).

    benchmarks/.venv-sb3/bin/python benchmarks/peers/sb3_trpo_batches.py --env Swimmer-v5 --updates 0 25 50 100 \\
        150 200 300 400 --out /tmp/trpo-batches
    python benchmarks/bench_trpo_direction.py /tmp/trpo-batches [--out benchmarks/results/trpo_direction.json]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_meta, write_results  # noqa: E402

SB3_NAMES = {"mlp_extractor.policy_net.0": "layers.0", "mlp_extractor.policy_net.2": "layers.1",
             "action_net": "layers.2"}
"""sb3's actor parameter prefixes → covariant's MLP layer names (``log_std`` → ``head.log_std``)."""


def ours_name(sb3_name: str) -> str:
    """covariant's name of an sb3 actor parameter."""
    if sb3_name == "log_std":
        return "head.log_std"
    prefix, _, kind = sb3_name.rpartition(".")
    if prefix not in SB3_NAMES:
        raise ValueError(f"dump: unexpected actor parameter '{sb3_name}'")
    return f"{SB3_NAMES[prefix]}.{kind}"


def flat(dump: Any, field: str, names: list[str]) -> np.ndarray:
    """The dump's ``field`` (theta, step, direction, gradient) as one vector in covariant's θ order ``names``."""
    by_name = {ours_name(k.split(":", 1)[1]): np.asarray(dump[k], dtype=np.float64)
               for k in dump.files if k.startswith(field + ":")}
    if set(by_name) != set(names):
        raise ValueError(f"dump: its {field} has parameters {sorted(by_name)}, the network {names}")
    return np.concatenate([by_name[n].reshape(-1) for n in names])


def cosine(u: np.ndarray, v: np.ndarray) -> float:
    return float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))


def step_figures(delta: np.ndarray, metric: Any, g: np.ndarray, trpo_direction: np.ndarray, d: int) -> dict[str, float]:
    """A step's quadratic KL ½ΔᵀGΔ, first-order gain gᵀΔ, mean Δ log σ (θ's last d entries) and cosine with TRPO's
    direction."""
    return {"kl": 0.5 * float(metric.quadratic(delta)), "gain": float(g @ delta),
            "dlog_std": float(np.mean(delta[-d:])), "cosine": cosine(delta, trpo_direction)}


def float32_cg(product: Any, b: np.ndarray, iterations: int) -> np.ndarray:
    """``iterations`` steps of textbook CG from 0 on ``product`` (a float32 map) with every vector held in float32, as
    sb3-contrib's solver runs in float32 torch: the rounding its 15 iterations carry."""
    x = np.zeros_like(b, dtype=np.float32)
    r = b.astype(np.float32)
    p, rr = r.copy(), np.float32(r @ r)
    for _ in range(iterations):
        ap = product(p).astype(np.float32)
        alpha = rr / np.float32(p @ ap)
        x, r = x + alpha * p, r - alpha * ap
        new = np.float32(r @ r)
        p, rr = r + (new / rr) * p, new
    return x.astype(np.float64)


def rollout_advantages(rewards: np.ndarray, values: np.ndarray, starts: np.ndarray, last_value: float,
                       last_done: bool, gamma: float, lam: float) -> np.ndarray:
    """Ours' GAE(λ) advantages (:func:`covariant.estimators.gae_weights`, trace β = γ) of one environment's rollout
    in sb3's layout: the steps split into pieces at ``starts`` (an episode's first step), each piece's reward-to-go
    its signal; a piece that a new episode follows ended there (a truncation's γ·V is already in its last reward, as
    sb3 adds it), and the rollout's last piece continues by ``last_value`` unless ``last_done``."""
    from covariant.batch import discounted_suffix_sums
    from covariant.estimators import gae_weights

    n = rewards.shape[0]
    bounds = [0, *[int(i) for i in np.flatnonzero(starts[1:]) + 1], n]
    out = np.empty(n)
    for a, b in zip(bounds[:-1], bounds[1:]):
        signal = discounted_suffix_sums(rewards[None, a:b].astype(np.float64), gamma)  # the piece's reward-to-go
        final = np.array([last_value if (b == n and not last_done) else 0.0])
        out[a:b] = gae_weights(signal, values[None, a:b].astype(np.float64), np.ones((1, b - a), bool), gamma, lam,
                               final)[0]
    return out


class RecordedOrders:
    """Stands in for the fit's random generator: :meth:`permutation` hands out the minibatch orders TRPO's buffer
    drew, one per pass, in turn (``covariant.value.NetworkValue.fit`` draws nothing else)."""

    def __init__(self, orders: np.ndarray) -> None:
        self._orders, self._next = [np.asarray(o, dtype=np.int64) for o in orders], 0

    def permutation(self, n: int) -> np.ndarray:
        if self._next >= len(self._orders) or self._orders[self._next].shape != (n,):
            raise ValueError(f"critic_orders: the fit asked for pass {self._next + 1}'s order of {n} rows; the dump "
                             f"has {len(self._orders)} orders of {self._orders[0].shape[0]} rows")
        order = self._orders[self._next]
        self._next += 1
        return order


def critic_fit(dump: Any, dtype: str) -> dict[str, float]:
    """Ours' fit of V (``covariant.value.NetworkValue``: TRPO's critic settings — targets as they are, one Adam kept
    for the run, inputs raw, V of the observation alone) from TRPO's critic weights and Adam state before its fit,
    on its λ-returns, in its minibatch orders, with its learning rate, minibatch and Adam ε, in ``dtype``, against
    the weights and values TRPO's fit ended with: how far apart the two ends are, relative to how far the fit moved
    (``*_rel_diff``), and the largest difference of V on the batch relative to the largest change of V the fit made
    (``values_rel_diff``)."""
    import torch

    from bench_deeprl import use_value_adam_eps
    from covariant.value import NetworkValue

    obs, returns = np.asarray(dump["observations"], np.float64), np.asarray(dump["returns"], np.float64)
    orders = np.asarray(dump["critic_orders"])

    def critic(weights: np.ndarray, moments: np.ndarray, steps: int) -> NetworkValue:
        value = NetworkValue(obs.shape[1], (64, 64), epochs=orders.shape[0], learning_rate=float(dump["critic_lr"]),
                             minibatch=int(dump["critic_batch_size"]), time_scale=None, dtype=dtype, targets="raw",
                             adam="keep")
        value.load_state_arrays({"weights": weights, "normalisation": np.array([0.0, 1.0]), "adam_moments": moments,
                                 "adam_steps": np.array([float(steps)])})
        return value

    before, after = np.asarray(dump["critic_before"]), np.asarray(dump["critic_after"])
    ours = critic(before, np.asarray(dump["adam_before"]), int(dump["adam_steps_before"]))
    mask = np.ones((1, obs.shape[0]), dtype=bool)
    base = torch.optim.Adam
    use_value_adam_eps(float(dump["adam_eps"]))
    try:
        ours.fit(obs[None], returns[None], mask, RecordedOrders(orders))  # type: ignore[arg-type]
    finally:
        torch.optim.Adam = base
    state = ours.state_arrays()
    moved = float(np.linalg.norm(after - before))
    trpo_values = critic(after, np.zeros((2, after.size)), 0).predict(obs[None], mask)[0]
    start_values = critic(before, np.zeros((2, before.size)), 0).predict(obs[None], mask)[0]
    ours_values = ours.predict(obs[None], mask)[0]
    trpo_adam = np.asarray(dump["adam_after"])
    return {"weights_rel_diff": float(np.linalg.norm(state["weights"] - after)) / moved,
            "adam_first_rel_diff": float(np.linalg.norm(state["adam_moments"][0] - trpo_adam[0])
                                         / np.linalg.norm(trpo_adam[0])),
            "adam_steps_equal": bool(int(state["adam_steps"][0]) == int(dump["adam_steps_after"])),
            "values_rel_diff": float(np.abs(ours_values - trpo_values).max()
                                     / np.abs(trpo_values - start_values).max()),
            "loss_ours": float(np.mean((ours_values - returns) ** 2)),
            "loss_trpo": float(np.mean((trpo_values - returns) ** 2))}


def compare(path: Path) -> dict[str, Any]:
    """One dumped update of TRPO's, recomputed (module docstring)."""
    from covariant.metric import PulledBackMetric
    from covariant.policies.neural import make_mlp_policy
    from covariant.solvers import solve
    from covariant.value import moments_scale

    with np.load(path, allow_pickle=False) as dump:
        obs, acts, adv = dump["observations"], dump["actions"], dump["advantages"]
        n_rows, d = obs.shape[0], acts.shape[1]
        policy, _ = make_mlp_policy(obs.shape[1], False, d, (64, 64))
        names = list(policy.named_arrays(policy.initial_theta()))
        theta = flat(dump, "theta", names)
        trpo_g, trpo_s = flat(dump, "gradient", names), flat(dump, "direction", names)
        accepted = flat(dump, "step", names)
        target, damping, iterations = float(dump["target_kl"]), float(dump["cg_damping"]), int(dump["cg_max_steps"])
        damped_quadratic = float(dump["damped_quadratic"])
        moments = (int(dump["moments_count"]), dump["moments_mean"], dump["moments_m2"])
        update, env_steps = int(dump["update"]), int(dump["env_steps"])
        advantages_rel_diff = None
        if "rewards" in dump.files:  # dumps made before these fields have no rollout to recompute
            ours = rollout_advantages(dump["rewards"], dump["values"], dump["episode_starts"],
                                      float(dump["last_value"]), bool(dump["last_done"]), float(dump["gamma"]),
                                      float(dump["gae_lambda"]))
            trpo_adv = dump["raw_advantages"]
            advantages_rel_diff = float(np.abs(ours - trpo_adv).max() / np.abs(trpo_adv).max())
        critic = {}  # dumps made before the critic's fields have no fit to recompute
        if "critic_orders" in dump.files:
            critic = {f"critic_{dtype}": critic_fit(dump, dtype) for dtype in ("float32", "float64")}
    g = policy.score(theta, obs, acts).T @ adv / n_rows
    metric = policy.fisher_metric(theta, obs, np.full(n_rows, 1.0 / n_rows))
    ours_damping, length = damping * d, math.sqrt(2.0 * target * d)
    raw = solve(metric, g, "cg", damping=ours_damping, tol=1e-10, max_iter=iterations).x
    coordinates = policy.input_coordinates(*moments_scale(*moments))
    pulled = PulledBackMetric(metric, coordinates)
    recipe = coordinates.forward(solve(pulled, coordinates.adjoint(g), "cg", damping=ours_damping, tol=1e-3,
                                       max_iter=iterations).x)
    proposed = math.sqrt(2.0 * target / damped_quadratic) * trpo_s
    # the float64 iterate nearest TRPO's direction, over 1 … its iteration count
    iterates = [solve(metric, g, "cg", damping=ours_damping, tol=1e-10, max_iter=k).x for k in range(1, iterations + 1)]
    gaps = [float(np.linalg.norm(x - trpo_s / d) / np.linalg.norm(trpo_s / d)) for x in iterates]
    nearest = int(np.argmin(gaps))
    policy32, _ = make_mlp_policy(obs.shape[1], False, d, (64, 64), dtype="float32")
    metric32 = policy32.fisher_metric(theta, obs, np.full(n_rows, 1.0 / n_rows))
    in_float32 = float32_cg(lambda v: metric32.matvec(v) + ours_damping * v, g, iterations)

    def ours_length(s: np.ndarray) -> np.ndarray:
        return length / math.sqrt(float(metric.quadratic(s))) * s

    steps = {"trpo": proposed, "trpo-accepted": accepted, "raw": ours_length(raw), "recipe": ours_length(recipe)}
    return {"update": update, "env_steps": env_steps, "action_dim": d, "batch": n_rows,
            "gradient_rel_diff": float(np.linalg.norm(g - trpo_g) / np.linalg.norm(trpo_g)),
            **({} if advantages_rel_diff is None else {"advantages_rel_diff": advantages_rel_diff}), **critic,
            "direction_cosine": cosine(raw, trpo_s),
            "direction_rel_diff": float(np.linalg.norm(raw - trpo_s / d) / np.linalg.norm(trpo_s / d)),
            "damped_quadratic_rel_diff": abs(d * float(raw @ (metric.matvec(raw) + ours_damping * raw))
                                             - damped_quadratic) / damped_quadratic,
            "recipe_direction_cosine": cosine(recipe, trpo_s),
            "nearest_iterations": nearest + 1, "nearest_rel_diff": gaps[nearest],
            "nearest_cosine": cosine(iterates[nearest], trpo_s),
            "float32_rel_diff": float(np.linalg.norm(in_float32 - trpo_s / d) / np.linalg.norm(trpo_s / d)),
            "float32_cosine": cosine(in_float32, trpo_s),
            "steps": {k: step_figures(v, metric, g, trpo_s, d) for k, v in steps.items()}}


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="a folder of update-K.npz files from benchmarks/peers/sb3_trpo_batches.py")
    ap.add_argument("--env", default="Swimmer-v5", help="the task the dump was made on (for the record)")
    ap.add_argument("--out", default=None, help="write the record here (default: print only)")
    args = ap.parse_args(argv)
    files = sorted(Path(args.folder).glob("update-*.npz"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        raise SystemExit(f"{args.folder}: no update-K.npz files (make them with benchmarks/peers/sb3_trpo_batches.py)")
    import torch
    torch.set_num_threads(1)
    rows = []
    for path in files:
        row = {"task": args.env, **compare(path)}
        rows.append(row)
        s = row["steps"]
        adv = f"advantages {row['advantages_rel_diff']:.1e}, " if "advantages_rel_diff" in row else ""
        if "critic_float32" in row:
            adv += (f"critic fit: weights {row['critic_float32']['weights_rel_diff']:.1e}, values "
                    f"{row['critic_float32']['values_rel_diff']:.1e} (float32), ")
        print(f"update {row['update']:4d} ({row['env_steps']:7d} steps): {adv}g {row['gradient_rel_diff']:.1e}, "
              f"direction cos {row['direction_cosine']:.6f} rel {row['direction_rel_diff']:.1e}; float32 rel "
              f"{row['float32_rel_diff']:.1e}; nearest float64 iterate {row['nearest_iterations']} (rel "
              f"{row['nearest_rel_diff']:.2f}); recipe cos "
              f"{row['recipe_direction_cosine']:.3f}; KL " + " ".join(f"{k} {v['kl']:.4f}" for k, v in s.items())
              + "; Δlogσ " + " ".join(f"{k} {v['dlog_std']:+.4f}" for k, v in s.items()), flush=True)
    if args.out:
        write_results(args.out, machine_meta(task=args.env, folder=str(args.folder)), rows)


if __name__ == "__main__":
    main(sys.argv[1:])
