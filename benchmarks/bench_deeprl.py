"""Deep-RL comparison (issue 12): covariant's natural gradient — a 64-64 tanh network, a linear policy and a linear
policy over random Fourier (RBF) features — against sb3-contrib TRPO and tianshou NPG with the same network, on the
same env-step budget, side by side.

For each task and seed the learners run one after another, each in its own process (ours in this Python, the peers
in their own venvs), the order alternating with the seed (even seeds: ours first; odd seeds: the peers first), every
one given the same torch threads (``--threads``, default 1; sb3's default of 2 threads slows it 3–5× under load),
and the same OpenMP/BLAS threads (numpy's linear algebra: ours' linear policies solve their metric with it).

Every learner logs the same learning curve: one point per update — the env-steps so far, the mean return of the
training episodes that finished since the previous point, and how many finished. The **final return** of a run is
the episode-weighted mean of those returns over the points that end after 0.9 × budget: the mean return of the
training episodes of the last 10 % of the budget (the stochastic policy's, the same for all learners; no separate
evaluation). A run whose last 10 % saw no finished episode falls back to its last point with episodes. **Wall time**
is the training alone, measured inside each learner's process (imports and start-up excluded). With ``--evaluate N``
each run also plays its final policy's *mean* actions (a categorical head's most probable action) for N episodes
after training, untimed, episode i from ``reset(seed=EVAL_SEED + i)`` for every learner and run
(:func:`mean_policy_returns`; TRPO's ``predict(deterministic=True)``, NPG's ``compute_action`` with deterministic
evaluation): ``eval_returns`` and their mean
``eval_return`` per run, ``eval_median``/``eval_min``/``eval_max`` per row. It separates the gait a policy has learned
from the cost of its exploration noise, which the final return includes.

Budgets (``--budget`` overrides all): CartPole-v1 and Acrobot-v1 100 000 env-steps; Pendulum-v1 200 000; the MuJoCo
v5 tasks Hopper, HalfCheetah, Swimmer and Walker2d 1 000 000 (the budget of Duan et al. 2016 and Henderson et al.
2018 for these tasks).

Learners (``--learners``):

* ``covariant-mlp`` — ``covariant.training.train(env=…, policy="mlp:64,64")``: the natural gradient with the per-step
  metric normalised per visited step (TRPO's mean KL) as the exact Gauss–Newton product, CG with TRPO's damping to
  relative tolerance 1e-3 (on MuJoCo TRPO's 15 iterations, on normalised inputs: :data:`MUJOCO`), the backtracking
  step (below), GPOMDP with GAE(λ = 0.95) advantages from a learned 64-64
  tanh V(o, t/T), T the time limit (``value-function mlp:64,64``: fitted on each batch by 10 passes of Adam, learning
  rate 1e-3, minibatches of 128 steps — TRPO's critic — and used on the next) and trace β = 0.99 (TRPO's γ), the
  finite objective, the env's own time limit; weights from the run's seed. On MuJoCo an episode cut at the time limit
  continues by β·V of its last observation instead (``truncation bootstrap``, V(o) without the time input;
  ``--truncation end`` gives the finite V(o, t/T) of the record until 2026-12-17, HISTORY.md). ``--baseline mean
  --beta 1 --gae-lambda 1`` gives the per-time mean baseline of the earlier record (HISTORY.md).
* ``covariant-linear`` — a linear policy over the raw observations with a constant feature (softmax for Discrete,
  Gaussian with a learned state-free log σ for Box actions), otherwise the same settings (the same learned V) but no
  damping (the metric is small and solved exactly: ours' default solver).
* ``covariant-rbf`` — the same over ``fourier:COUNT:BANDWIDTH:std`` random Fourier features (Rahimi & Recht 2007;
  the RBF policies of Rajeswaran et al. 2017): 256 features whose bandwidth in each observation entry is 8 of that
  entry's standard deviations over a 2000-step random-action pilot, unless ``--rbf`` says otherwise. The multiple 8
  was chosen on seed 0 of the classic-control tasks among 1, 2, 4, 8 and 16 (RESULTS.md); the earlier scalar
  bandwidth 1 (``--rbf 256:1.0``) is in HISTORY.md.
* ``sb3-trpo`` — benchmarks/peers/sb3_trpo.py: sb3-contrib TRPO, default MlpPolicy (64-64 tanh actor and critic) and
  hyperparameters (2048 env-steps per update); ``--trpo-gamma`` gives it another discount γ (its default 0.99).
* ``tianshou-npg`` — benchmarks/peers/tianshou_npg.py: tianshou NPG, 64-64 tanh actor and critic, NPG's defaults,
  2048 env-steps per update.

Ours' batches (``--episodes``, ``--batch-steps`` override): 10 episodes per update on CartPole, Acrobot and Pendulum
(Pendulum's 200-step episodes make 2000 env-steps, TRPO's rollout), stepped on 10 environment copies side by side,
with the backtracking step of metric length 0.1 (``--step`` overrides), halved until the sampled KL ≤ 0.01. On the
four MuJoCo tasks (:data:`MUJOCO`) ours takes TRPO's own settings, measured in ours' units: a batch is the fewest whole
episodes with at least 2000 env-steps (``batch-steps``: TRPO's rollout at every stage, from the first falls to
1000-step episodes) on 2 copies; the advantages are centred (``centre-advantages``: TRPO normalises them, and their
scale does not change a step of fixed KL); and the trust region, damping and line search are sb3 TRPO's
(:func:`trpo_region`). sb3's KL is a mean over the steps *and* the d action dimensions of the diagonal Gaussian
(``benchmarks/peers/sb3_trpo_kl.py`` measures it), so its target 0.01 and damping 0.1 are, in ours' per-step KL of
the whole action distribution, a sampled-KL bound of 0.01·d (``max-kl``), a proposed step of that quadratic KL
(metric length √(0.02·d)) and damping 0.1·d; the step shrinks by 0.8 (TRPO's factor; ours' default is 0.5) until the
sampled KL is within the bound and the surrogate improves. On classic control the two units agree (Pendulum has
d = 1; a categorical head's KL is one number per step). Until 2026-12-17 ours bounded the whole distribution's KL at
0.01 on MuJoCo — a sixth of TRPO's bound on Walker2d and HalfCheetah, a third on Hopper, half on Swimmer — and each
task's variant was chosen on the evaluation seeds (HISTORY.md); one recipe on all four tasks replaces both.

Writes the record (``--out``, default benchmarks/results/deeprl.json; rewritten after every run, its meta's ``complete``
false until the last, so a stopped invocation keeps its finished runs): one row per task and learner with the median
and range of the final return and the wall time over seeds (each learner's training alone: ours' clock starts after
torch's imports, as the peers' runners start theirs after their imports and the learner's construction), the wall
time over sb3 TRPO's (median of the per-seed ratios), and every run with its curve (on Box actions also ``log_std``, the policy's mean log σ over the action
dimensions: ours' after each update, TRPO's of the policy that collected each rollout; with a learned V
``explained_variance``, 1 − Var(R − V)/Var(R) of the λ-returns R of each batch by the V fitted before it: ours'
``value_explained_variance``, TRPO's from its rollout buffer; for ours ``kl``, each accepted step's sampled KL,
and ``backtracks``, how often each update's step was shrunk; for TRPO ``line_search``, each update's trials and
the last one's sampled KL, by sb3's measure: ``benchmarks/peers/sb3_trpo.py``);
and one figure per task
(median and min–max band over seeds of the return against env-steps) under ``--figures`` (default
docs/deeprl/TASK.png).

    python benchmarks/bench_deeprl.py [--tasks CartPole-v1 …] [--seeds 5] [--budget N] [--threads 1]
        [--learners covariant-mlp … sb3-trpo tianshou-npg] [--sb3-python PATH] [--tianshou-python PATH]
    python benchmarks/bench_deeprl.py --from A.json B.json …   # runs made in pieces (tasks, seeds) as one record
        [--skip A.json:TASK:LEARNER …]   # leave out runs a later piece supersedes (one row: one set of settings)
    peers' venvs: bash benchmarks/peers/setup_sb3.sh; bash benchmarks/peers/setup_tianshou.sh
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, cpu_model, cpu_signature, machine_meta, write_results  # noqa: E402

HERE = Path(__file__).resolve().parent
PEERS = HERE / "peers"
LEARNERS = ("covariant-mlp", "covariant-linear", "covariant-rbf", "sb3-trpo", "tianshou-npg")
FINAL_FRACTION = 0.1
EVAL_SEED = 1_000_000
"""``--evaluate``: episode i of every learner's evaluation starts from ``reset(seed=EVAL_SEED + i)``."""
DEFAULT_STEP = 0.1


TRPO_KL, TRPO_DAMPING = 0.01, 0.1
"""sb3-contrib TRPO's defaults: target_kl and cg_damping."""
ACTION_DIMS = {"Pendulum-v1": 1, "Hopper-v5": 3, "HalfCheetah-v5": 6, "Swimmer-v5": 2, "Walker2d-v5": 6}
"""The Box action dimension d of each continuous task (Discrete tasks: none)."""


def trpo_region(task: str) -> tuple[float, float, float]:
    """sb3-contrib TRPO's trust region in ours' units on ``task``: (metric length, sampled-KL bound, damping).

    sb3 measures the KL as ``kl_divergence(new, old).mean()``, and for a diagonal Gaussian its ``kl_divergence`` is
    torch's KL per action dimension, so the mean runs over the steps *and* the d action dimensions: its target 0.01
    bounds the KL of the whole action distribution, which ours measures, at 0.01·d per step, and its damping 0.1 is
    added to the Hessian of that mean, F/d, so it is 0.1·d beside ours' per-step metric F. A categorical head's KL is
    one number per step (d = 1). The proposed step has quadratic KL equal to the bound (TRPO's), so its metric length
    is √(2·0.01·d). ``benchmarks/peers/sb3_trpo_kl.py`` measures both KLs of sb3's own updates."""
    d = ACTION_DIMS.get(task, 1)
    bound = TRPO_KL * d
    return math.sqrt(2.0 * bound), bound, TRPO_DAMPING * d


@dataclass(frozen=True)
class Task:
    """A task's env-step budget and ours' defaults on it: episodes per update, and either the backtracking step of
    metric length 0.1 with the rule's default bound (its square) or, with ``trpo_region``, sb3 TRPO's trust region
    and damping measured in ours' units (:func:`trpo_region`)."""

    budget: int
    episodes: int
    shrink: float | None = None  # the backtracking's shrink factor (None: the rule's default, 0.5)
    batch_steps: int | None = None  # a batch of at least this many env-steps instead of ``episodes`` (batch-steps)
    centre: bool = False  # centre the advantages per batch (centre-advantages)
    trpo_region: bool = False  # step, bound and damping from trpo_region(task)
    truncation: str = "end"  # what a path cut at the time limit is worth past it (truncation)
    policy_inputs: str = "raw"  # covariant-mlp: its steps on raw or running-standardised inputs (policy-inputs)
    cg_iterations: int | None = None  # covariant-mlp: CG cut at this many iterations, its iterate the direction


MUJOCO = Task(1_000_000, 2, shrink=0.8, batch_steps=2000, centre=True, trpo_region=True, truncation="bootstrap",
              policy_inputs="normalised", cg_iterations=15)
"""Ours' MuJoCo recipe, TRPO's settings in ours' units: its rollout (2000 env-steps per update, in whole episodes),
its trust region and damping (:func:`trpo_region`), its line-search factor (0.8), its normalised advantages
(centred: their scale does not change a step of fixed KL), its bootstrap at the time limit (``truncation
bootstrap``: an episode cut at 1000 steps continues by β·V(o) of its last observation, V without a time input, as
sb3's rollout buffer adds γ·V(terminal observation) on a truncation) and its truncated CG (``max-iter 15
cg-truncated``: the iterate after 15 iterations is the direction). The network's steps are taken in the coordinates
of its inputs standardised by running moments (``policy-inputs normalised``), sb3's VecNormalize for the policy.
Until 2026-12-24 the recipe took raw inputs and CG solved to relative residual 1e-3 (``--policy-inputs raw
--cg-truncated no``: the record's rows then are in HISTORY.md); each of the two changes alone was measured first
(RESULTS.md)."""

TASKS: dict[str, Task] = {
    "CartPole-v1": Task(100_000, 10), "Acrobot-v1": Task(100_000, 10), "Pendulum-v1": Task(200_000, 10),
    "Hopper-v5": MUJOCO, "HalfCheetah-v5": MUJOCO, "Swimmer-v5": MUJOCO, "Walker2d-v5": MUJOCO,
}
"""Per task: ours' batch and step (classic control: 10 episodes, metric length 0.1; MuJoCo: :data:`MUJOCO`)."""


def final_return(curve: list[list[Any]], budget: int) -> float | None:
    """The episode-weighted mean return of the curve's points that end after (1 − FINAL_FRACTION) × budget; the last
    point with episodes if none does; None if no episode finished at all."""
    points = [(s, r, n) for s, r, n in curve if r is not None and n > 0]
    if not points:
        return None
    tail = [(r, n) for s, r, n in points if s > (1.0 - FINAL_FRACTION) * budget] or [points[-1][1:]]
    return sum(r * n for r, n in tail) / sum(n for _, n in tail)


def task_step(task: str, args: argparse.Namespace) -> tuple[float, float | None]:
    """Ours' backtracking metric length and sampled-KL bound on ``task``: ``--step`` (with the rule's default bound)
    when given, else the task's own (:func:`trpo_region` where it says so), else 0.1."""
    if args.step is not None:
        return args.step, None
    return trpo_region(task)[:2] if TASKS[task].trpo_region else (DEFAULT_STEP, None)


def task_damping(task: str, args: argparse.Namespace) -> float:
    """covariant-mlp's CG damping on ``task``: ``--damping`` when given, else TRPO's in ours' units where the task
    takes its trust region (:func:`trpo_region`), else TRPO's 0.1."""
    if args.damping is not None:
        return float(args.damping)
    return trpo_region(task)[2] if TASKS[task].trpo_region else TRPO_DAMPING


def task_batch(task: str, args: argparse.Namespace) -> tuple[int | None, bool]:
    """Ours' batch in env-steps (None: ``episodes`` episodes) and whether the advantages are centred on ``task``:
    ``--batch-steps`` (0: episodes) and ``--centre-advantages`` when given, else the task's own."""
    steps = TASKS[task].batch_steps if args.batch_steps is None else (args.batch_steps or None)
    centre = TASKS[task].centre if args.centre_advantages is None else args.centre_advantages == "yes"
    return steps, centre


def task_network(task: str, args: argparse.Namespace) -> dict[str, Any]:
    """covariant-mlp's solve and coordinates on ``task``: CG's iteration limit (``max_iter``), whether its iterate
    there is the direction (``cg_truncated``) and ``policy_inputs``, from ``--max-iter``, ``--cg-truncated`` and
    ``--policy-inputs`` when given, else the task's own (:data:`MUJOCO`: TRPO's 15 iterations, normalised inputs).
    Each is kept out of the settings where it is covariant's default (no limit, not truncated, raw), as the records'
    runs before these task defaults had them."""
    own = TASKS[task]
    truncated = own.cg_iterations is not None if args.cg_truncated is None else args.cg_truncated == "yes"
    max_iter = args.max_iter if args.max_iter is not None else (own.cg_iterations if truncated else None)
    if truncated and max_iter is None:
        raise SystemExit(f"--cg-truncated: {task} has no CG iteration limit of its own; give --max-iter")
    inputs = args.policy_inputs or own.policy_inputs
    out: dict[str, Any] = {} if max_iter is None else {"max_iter": max_iter}
    if truncated:
        out["cg_truncated"] = True
    if inputs != "raw":
        out["policy_inputs"] = inputs
    return out


def ours_settings(learner: str, task: str, args: argparse.Namespace) -> dict[str, Any]:
    """The options of ``covariant.training.train`` for one of ours' learners on ``task``."""
    episodes = args.episodes or TASKS[task].episodes
    step, max_kl = task_step(task, args)
    batch_steps, centre = task_batch(task, args)
    # a batch in steps mostly ends with a piece of one or two episodes: few copies, so few step idle beside them
    copies = args.num_envs or (2 if batch_steps is not None else min(episodes, 10))
    common = dict(env=task, iterations=10**7, episodes=episodes, num_envs=copies, metric="per-step",
                  metric_scale="step", tol=args.tol, step=f"backtracking:{step}", baseline=args.baseline,
                  gae_lambda=args.gae_lambda, beta=args.beta, torch_threads=args.threads)
    if batch_steps is not None:  # replaces episodes
        del common["episodes"]
        common["batch_steps"] = batch_steps
    if centre:
        common["centre_advantages"] = True
    if args.batch_end is not None and batch_steps is not None:  # kept out of the settings unless given, as the
        common["batch_end"] = args.batch_end                      # records had them
    if args.damped_length:
        common["damped_length"] = True
    truncation = args.truncation or TASKS[task].truncation
    if truncation != "end":
        common["truncation"] = truncation
    if max_kl is not None:
        common["max_kl"] = max_kl
    if TASKS[task].shrink is not None and args.step is None:
        common["shrink"] = TASKS[task].shrink
    if args.baseline == "value":
        common["value_function"] = args.value_function
    if args.network_dtype != "float64" and (learner == "covariant-mlp" or args.value_function.startswith("mlp")):
        common["network_dtype"] = args.network_dtype  # kept out of float64 runs' settings, as the records had them
    if args.value_lr is not None and args.baseline == "value":
        common["value_lr"] = args.value_lr
    for name in ("value_targets", "value_adam", "value_inputs"):  # out of the settings unless given, as records had
        if getattr(args, name) is not None and args.baseline == "value":
            common[name] = getattr(args, name)
    if learner == "covariant-mlp":
        cg = task_network(task, args)
        if args.relative_damping is not None:
            cg["relative_damping"] = args.relative_damping
        if args.mlp_features is not None:
            cg["features"] = args.mlp_features
        return {**common, "policy": "mlp:64,64", "damping": task_damping(task, args), **cg}
    if learner == "covariant-linear":
        return {**common, "features": "identity", "bias": True}
    return {**common, "features": f"fourier:{args.rbf}", "bias": True}


def run_ours(learner: str, task: str, seed: int, budget: int, args: argparse.Namespace) -> dict[str, Any]:
    """One run of ours (called in a child process: see ``--one``)."""
    import statistics as st

    from covariant.training import train

    def stop_at_budget(state: Any) -> None:
        if state.total_steps >= budget:
            state.stop = True

    dims = ACTION_DIMS.get(task)  # None: a discrete action space

    def record_log_std(state: Any) -> None:
        # a diagonal Gaussian policy (linear, RBF or network) keeps log σ as θ's last d entries, at scale 1
        state.record["mean_log_std"] = st.fmean(float(v) for v in state.theta[-dims:])

    options = ours_settings(learner, task, args)
    if args.float32_cg:
        use_float32_cg()
    if args.reverse_kl:
        use_reverse_kl()
    if args.value_adam_eps is not None:
        use_value_adam_eps(args.value_adam_eps)
    callbacks = [stop_at_budget] if dims is None else [stop_at_budget, record_log_std]
    # The clock starts where TRPO's does (benchmarks/peers/sb3_trpo.py: after its imports and TRPO(...), which
    # builds its optimizers, whose first construction imports torch._dynamo): ours' network policy and V import
    # torch, and V's first Adam torch._dynamo, inside train(): about 3 s that the records until 2026-12-25 timed.
    import torch._dynamo  # noqa: F401
    t0 = time.perf_counter()
    result = train(seed=seed, callbacks=callbacks, **options)
    seconds = time.perf_counter() - t0
    history = result.history
    # a batch cut at its steps (batch-end cut or continue) has J over its whole episodes: weigh it by those
    curve = [[int(h["total_steps"]), float(h["J"]) if h.get("J") is not None else None,
              int(h.get("complete_episodes", h.get("episodes", 0)))] for h in history]
    log_std = [[int(h["total_steps"]), h["mean_log_std"]] for h in history if "mean_log_std" in h]
    # the V used on each batch, measured on that batch (fitted on the earlier ones): 1 − Var(R − V)/Var(R)
    explained = [[int(h["total_steps"]), h["value_explained_variance"]] for h in history
                 if h.get("value_explained_variance") is not None]
    # each accepted step's sampled KL (ours' units: the per-step KL of the whole action distribution)
    kl = [[int(h["total_steps"]), h["kl"]] for h in history if h.get("accepted") and h.get("kl") is not None]
    # how many times each update's step was shrunk before it was accepted (or given up)
    backtracks = [[int(h["total_steps"]), int(h["backtracks"])] for h in history if h.get("backtracks") is not None]
    # with relative-damping, the damping δ = damping + ρ·λ_max(G) each update solved with (it grows as σ falls)
    damping = [[int(h["total_steps"]), h["solver_damping"]] for h in history
               if options.get("relative_damping") and h.get("solver_damping") is not None]
    torch = sys.modules.get("torch")  # imported by the network policy only
    evaluation = {}
    if args.evaluate:
        parts = result.parts
        features = parts.extra["features"]

        def act(obs: Any) -> Any:
            return parts.policy.mode(result.theta, features(obs[None]))[0]

        evaluation = {"eval_returns": mean_policy_returns(task, act, args.evaluate)}
    return {"train_steps": int(history[-1]["total_steps"]) if history else 0, "seconds": seconds, "curve": curve,
            "updates": len(history), "accepted": sum(bool(h.get("accepted")) for h in history),
            "diverged": bool(history and history[-1].get("diverged")),
            "cg_iterations_median": st.median(h.get("solver_iterations") or 0 for h in history) if history else None,
            **({"log_std": log_std} if log_std else {}),
            **({"explained_variance": explained} if explained else {}),
            **({"kl": kl} if kl else {}),
            **({"backtracks": backtracks} if backtracks else {}),
            **({"solver_damping": damping} if damping else {}),
            "settings": {k: v for k, v in options.items() if k not in ("env", "iterations")},
            "torch_threads": torch.get_num_threads() if torch is not None else None, **evaluation,
            **({"float32_cg": True} if args.float32_cg else {}),
            **({"reverse_kl": True} if args.reverse_kl else {}),
            **({"value_adam_eps": args.value_adam_eps} if args.value_adam_eps is not None else {})}


def use_float32_cg() -> None:
    """A probe of issue 12, in this process only: replace covariant's CG (``covariant.solvers.solve_cg``) by
    sb3-contrib TRPO's arithmetic, every vector and each product (G + δI)v rounded to float32, textbook CG from 0 for
    the iteration limit (:func:`bench_trpo_direction.float32_cg`; sb3's start 1e-4·N(0, I) left out: it moved the
    iterate by 0.2–1 % on TRPO's batches). The iterate is reported as truncated, as the recipe's ``cg-truncated``
    takes it. Not a setting of covariant's: a benchmark's way to ask whether float32 CG's lost conjugacy is what
    parts ours from TRPO on Swimmer-v5."""
    import covariant.solvers as solvers
    from bench_trpo_direction import float32_cg

    def solve_cg(metric: Any, g: Any, damping: float = 0.0, tol: float = 1e-10, max_iter: int | None = None) -> Any:
        import numpy as np

        k = solvers.default_cg_max_iter(metric.dim) if max_iter is None else max_iter
        shift = np.float32(damping)

        def product(v: Any) -> Any:
            return metric.matvec(v.astype(np.float64)).astype(np.float32) + shift * v

        x = float32_cg(product, np.asarray(g, dtype=np.float64), k)
        if not np.all(np.isfinite(x)):
            return np.zeros_like(g), k, f"CG broke down after {k} iterations (non-finite iterate)"
        return x, k, f"{solvers.CG_LIMIT_REACHED} in {k} iterations"

    solvers.solve_cg = solve_cg


def use_reverse_kl() -> None:
    """A probe of issue 12, in this process only: the step check's sampled KL becomes KL(π_θ' ‖ π_θ), new against
    old, as sb3-contrib TRPO's line search measures it (``kl_divergence(distribution, old_distribution)``), where
    covariant's is KL(π_θ ‖ π_θ') (``covariant.estimators._kl_and_log_ratio``). The two agree to second order (both
    have the metric as their Hessian) and differ at the third, where a step that shrinks σ costs less in the
    reverse one. The log-ratio is covariant's own; the KL it computes beside it is replaced. Not a setting of
    covariant's."""
    import covariant.estimators as estimators

    base = estimators._kl_and_log_ratio

    def kl_and_log_ratio(policy: Any, theta: Any, theta_new: Any, batch: Any, old: Any = None) -> Any:
        log_ratio = base(policy, theta, theta_new, batch, old)[1]
        return policy.kl(theta_new, theta, batch.observations), log_ratio

    estimators._kl_and_log_ratio = kl_and_log_ratio


def use_value_adam_eps(eps: float) -> None:
    """A probe of issue 12, in this process only: every Adam made after it (ours' process makes Adam for V's fits
    alone: ``covariant.value``) takes ``eps`` as its ε, the denominator's floor. sb3's policies give their Adam
    ε = 1e-5 (sb3-contrib TRPO's critic is fitted with it) where torch's default, covariant's, is 1e-8. Not a
    setting of covariant's."""
    import torch

    base = torch.optim.Adam

    class AdamWithEps(base):  # type: ignore[misc, valid-type]
        def __init__(self, params: Any, *rest: Any, **options: Any) -> None:
            options.setdefault("eps", eps)
            super().__init__(params, *rest, **options)

    torch.optim.Adam = AdamWithEps  # type: ignore[misc]


def mean_policy_returns(task: str, act: Any, episodes: int, eval_seed: int = EVAL_SEED) -> list[float]:
    """The returns of ``episodes`` episodes of ``task`` played by ``act`` (observation → action: the final policy's
    mean, or a categorical head's most probable action), episode i from the start state of ``reset(seed=eval_seed +
    i)`` (the same for every learner and run), Box actions clipped to their bounds as in training, each to the env's
    own time limit. ``benchmarks/peers/sb3_trpo.py --evaluate`` plays sb3's ``predict(deterministic=True)`` through
    this function, in its own venv (it needs the standard library, gymnasium and numpy only)."""
    import gymnasium
    import numpy as np

    env = gymnasium.make(task)
    box = isinstance(env.action_space, gymnasium.spaces.Box)
    returns = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=eval_seed + i)
            total, done = 0.0, False
            while not done:
                action = np.asarray(act(np.asarray(obs, dtype=np.float64)))
                if box:
                    action = np.clip(action, env.action_space.low, env.action_space.high)
                else:
                    action = int(action)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return returns


def child(command: list[str], threads: int, env: dict[str, str] | None = None) -> dict[str, Any]:
    """The last JSON line a child process prints; a RuntimeError with its stderr's tail if it fails. The child's
    OpenMP/BLAS threads are pinned to ``threads`` as well (numpy's linear algebra, and torch's default)."""
    pinned = {name: str(threads) for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run(command, capture_output=True, text=True, env={**(env or os.environ), **pinned})
    if out.returncode != 0:
        tail = "\n".join(out.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"{' '.join(command[:4])} … exited {out.returncode}: {tail}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def ours_child_options(args: argparse.Namespace) -> list[str]:
    """The command-line options that give a child process (``--one``) the parent's settings for ours' learners."""
    passed = ["--tol", str(args.tol), "--baseline", args.baseline,
              "--gae-lambda", str(args.gae_lambda), "--beta", str(args.beta), "--value-function",
              args.value_function, "--rbf", args.rbf]
    if args.step is not None:
        passed += ["--step", str(args.step)]
    if args.damping is not None:
        passed += ["--damping", str(args.damping)]
    if args.episodes:
        passed += ["--episodes", str(args.episodes)]
    if args.batch_steps is not None:
        passed += ["--batch-steps", str(args.batch_steps)]
    if args.centre_advantages is not None:
        passed += ["--centre-advantages", args.centre_advantages]
    if args.truncation is not None:
        passed += ["--truncation", args.truncation]
    if args.network_dtype != "float64":
        passed += ["--network-dtype", args.network_dtype]
    if args.value_lr is not None:
        passed += ["--value-lr", str(args.value_lr)]
    if args.batch_end is not None:
        passed += ["--batch-end", args.batch_end]
    if args.damped_length:
        passed += ["--damped-length"]
    if args.max_iter is not None:
        passed += ["--max-iter", str(args.max_iter)]
    if args.relative_damping is not None:
        passed += ["--relative-damping", str(args.relative_damping)]
    if args.mlp_features is not None:
        passed += ["--mlp-features", args.mlp_features]
    if args.policy_inputs is not None:
        passed += ["--policy-inputs", args.policy_inputs]
    if args.cg_truncated is not None:
        passed += ["--cg-truncated", args.cg_truncated]
    if args.value_targets is not None:
        passed += ["--value-targets", args.value_targets]
    if args.value_adam is not None:
        passed += ["--value-adam", args.value_adam]
    if args.value_inputs is not None:
        passed += ["--value-inputs", args.value_inputs]
    if args.evaluate:
        passed += ["--evaluate", str(args.evaluate)]
    if args.float32_cg:
        passed += ["--float32-cg"]
    if args.reverse_kl:
        passed += ["--reverse-kl"]
    if args.value_adam_eps is not None:
        passed += ["--value-adam-eps", repr(args.value_adam_eps)]
    if args.num_envs is not None:
        passed += ["--num-envs", str(args.num_envs)]
    return passed


def peer_command(learner: str, task: str, seed: int, budget: int, args: argparse.Namespace) -> list[str]:
    """The command line of one run of a peer (``sb3-trpo`` or ``tianshou-npg``) in its own venv's Python; TRPO's
    discount only when ``--trpo-gamma`` gives one (its own default otherwise, so earlier records' runs stand)."""
    common = ["--env", task, "--seed", str(seed), "--budget", str(budget), "--threads", str(args.threads)]
    if learner == "sb3-trpo":
        gamma = [] if args.trpo_gamma is None else ["--gamma", str(args.trpo_gamma)]
        evaluate = ["--evaluate", str(args.evaluate), "--eval-seed", str(EVAL_SEED)] if args.evaluate else []
        reset = ["--reset-each-rollout"] if args.trpo_reset_each_rollout else []
        return [args.sb3_python, str(PEERS / "sb3_trpo.py"), *common, *gamma, *evaluate, *reset]
    if learner == "tianshou-npg":
        evaluate = ["--evaluate", str(args.evaluate), "--eval-seed", str(EVAL_SEED)] if args.evaluate else []
        return [args.tianshou_python, str(PEERS / "tianshou_npg.py"), *common, *evaluate]
    raise ValueError(f"learner: {learner!r} is not a peer (sb3-trpo or tianshou-npg)")


def run_one(learner: str, task: str, seed: int, budget: int, args: argparse.Namespace) -> dict[str, Any]:
    """One run of ``learner`` in its own process; the row of the record."""
    threads = ["--threads", str(args.threads)]
    if learner.startswith("covariant-"):
        passed = ours_child_options(args)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
        data = child([sys.executable, str(Path(__file__).resolve()), "--one", learner, task, str(seed), str(budget),
                      *threads, *passed], args.threads, env)
    else:
        data = child(peer_command(learner, task, seed, budget, args), args.threads)
    keep = ("train_steps", "seconds", "curve", "updates", "accepted", "diverged", "cg_iterations_median", "log_std",
            "explained_variance", "kl", "backtracks", "solver_damping", "settings", "torch_threads", "version",
            "eval_returns", "float32_cg", "reverse_kl", "value_adam_eps", "line_search")
    row = {"task": task, "learner": learner, "seed": seed, "budget": budget, "cpu": cpu_model(),
           "cpu_signature": cpu_signature(), "final_return": final_return(data["curve"], budget),
           **{k: data[k] for k in keep if k in data}}
    if row.get("eval_returns"):
        row["eval_return"] = statistics.fmean(row["eval_returns"])
    return row


def summarize(runs: list[dict[str, Any]], tasks: list[str], learners: list[str]) -> list[dict[str, Any]]:
    """One row per task and learner: median and range of the final return and of the wall time over seeds, and the
    median over seeds of the wall time / sb3 TRPO's on the same seed and the same machine (a run's ``cpu`` and
    ``cpu_signature``; None, the runs of records older than those fields, matches None); None where no seed has such
    a pair."""
    rows = []

    def machine(r: dict[str, Any]) -> tuple[Any, Any, Any]:
        return r["seed"], r.get("cpu"), r.get("cpu_signature")

    for task in tasks:
        trpo = {machine(r): r["seconds"] for r in runs if r["task"] == task and r["learner"] == "sb3-trpo"}
        for learner in learners:
            mine = [r for r in runs if r["task"] == task and r["learner"] == learner]
            if not mine:
                continue
            finals = [r["final_return"] for r in mine if r["final_return"] is not None]
            evals = [r["eval_return"] for r in mine if r.get("eval_return") is not None]
            walls = [r["seconds"] for r in mine]
            ratios = [r["seconds"] / trpo[machine(r)] for r in mine if machine(r) in trpo]
            rows.append({"task": task, "learner": learner, "seeds": len(mine), "budget": mine[0]["budget"],
                         "final_median": statistics.median(finals) if finals else None,
                         "final_min": min(finals) if finals else None, "final_max": max(finals) if finals else None,
                         "wall_median": statistics.median(walls), "wall_min": min(walls), "wall_max": max(walls),
                         "wall_over_trpo": statistics.median(ratios) if ratios and learner != "sb3-trpo" else None,
                         **({"eval_median": statistics.median(evals), "eval_min": min(evals),
                             "eval_max": max(evals)} if evals else {}),
                         "runs": mine})
    return rows


def plot(task: str, runs: list[dict[str, Any]], budget: int, path: Path) -> None:
    """Median and min–max band over seeds of each learner's return against env-steps (each curve held constant
    between its points), on a grid of 200 env-step counts."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = np.linspace(0, budget, 201)[1:]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for learner in LEARNERS:
        curves = []
        for r in (r for r in runs if r["task"] == task and r["learner"] == learner):
            pts = [(s, v) for s, v, n in r["curve"] if v is not None and n > 0]
            if not pts:
                continue
            steps, values = np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)
            idx = np.searchsorted(steps, grid, side="right") - 1
            curves.append(np.where(idx >= 0, values[np.clip(idx, 0, None)], np.nan))
        if not curves:
            continue
        stack = np.vstack(curves)
        with np.errstate(all="ignore"):
            ok = ~np.all(np.isnan(stack), axis=0)
            med = np.full(grid.shape, np.nan)
            lo, hi = med.copy(), med.copy()
            med[ok] = np.nanmedian(stack[:, ok], axis=0)
            lo[ok], hi[ok] = np.nanmin(stack[:, ok], axis=0), np.nanmax(stack[:, ok], axis=0)
        line, = ax.plot(grid, med, label=f"{learner} ({len(curves)})")
        ax.fill_between(grid, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("env-steps")
    ax.set_ylabel("mean training-episode return")
    ax.set_title(f"{task}: median and min–max over seeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def parse_skip(entries: list[str], sources: list[str]) -> dict[str, set[tuple[str, str, int | None]]]:
    """``--skip RECORD:TASK:LEARNER[:SEEDS] …`` → {record: {(task, learner, seed or None: every seed)}}; RECORD is
    one of the ``--from`` paths, SEEDS seeds joined by commas (e.g. ``0,1,2``)."""
    out: dict[str, set[tuple[str, str, int | None]]] = {}
    for entry in entries:
        head, _, tail = entry.rpartition(":")
        seeds: list[int | None] = [None]
        if tail.replace(",", "").isdigit() and head.count(":") >= 2:
            entry_core, seeds = head, [int(x) for x in tail.split(",")]
        else:
            entry_core = entry
        parts = entry_core.rsplit(":", 2)
        record, task, learner = parts if len(parts) == 3 else (entry, "", "")
        if record not in sources or task not in TASKS or learner not in LEARNERS:
            raise ValueError(f"--skip: expected RECORD:TASK:LEARNER[:SEEDS] with RECORD one of --from's, got "
                             f"'{entry}'")
        out.setdefault(record, set()).update((task, learner, seed) for seed in seeds)
    return out


def skipped(run: dict[str, Any], left_out: set[tuple[str, str, int | None]]) -> bool:
    """Whether ``--skip`` leaves ``run`` out (its task and learner, at every seed or at its own)."""
    return (run["task"], run["learner"], None) in left_out or (run["task"], run["learner"], run["seed"]) in left_out


def current_settings(settings: Any) -> Any:
    """A run's recorded settings with the switches that one option later replaced under that option
    (``covariant.config.RENAMED``: ``batch_cut`` and ``batch_continue`` became ``batch_end`` on 2026-12-25; a true
    switch gives its value, a false one is dropped), so that runs recorded before the rename gather with runs of the
    same configuration after it."""
    if not isinstance(settings, dict):
        return settings
    from covariant.config import renamed_settings

    dashed = renamed_settings({k.replace("_", "-"): v for k, v in settings.items()})  # the options' spelling
    return {k.replace("-", "_"): v for k, v in dashed.items()}


def check_gathered(runs: list[dict[str, Any]]) -> None:
    """The runs of one task and learner must be distinct seeds with the same settings (a row summarises one
    configuration); a ValueError naming the first clash otherwise (leave superseded runs out with ``--skip``)."""
    seen: dict[tuple[str, str], dict[str, Any]] = {}
    seeds: set[tuple[str, str, int]] = set()
    for run in runs:
        key = (run["task"], run["learner"])
        if key + (run["seed"],) in seeds:
            raise ValueError(f"--from: two runs of {key[1]} on {key[0]} with seed {run['seed']}")
        seeds.add(key + (run["seed"],))
        settings = run.get("settings")
        if key in seen and seen[key].get("settings") != settings:
            raise ValueError(f"--from: runs of {key[1]} on {key[0]} with different settings (seeds "
                             f"{seen[key]['seed']} and {run['seed']}); --skip {key[0]}:{key[1]} leaves a piece's out")
        seen.setdefault(key, run)


def source_cpu(meta: dict[str, Any]) -> str | None:
    """The machine of a record's runs that lack their own ``cpu``: its meta's, or for a gathered record (whose
    meta's ``cpu`` is the gathering machine) its sources' when they all agree; None when they do not."""
    if "sources" not in meta:
        return meta.get("cpu")
    cpus = {source_cpu(m) for m in meta["sources"]}
    return cpus.pop() if len(cpus) == 1 else None


def gather(args: argparse.Namespace) -> None:
    """``--from``: the runs of several records of this script as one record (its meta lists theirs) and figures."""
    metas, runs = [], []
    skip = parse_skip(args.skip or [], args.sources)
    for source in args.sources:
        data = json.loads(Path(source).read_text(encoding="utf-8"))
        left_out = skip.get(source, set())
        named = sorted(f"{t}:{ln}" + ("" if seed is None else f":{seed}") for t, ln, seed in left_out)
        metas.append({**data["meta"], **({"left_out": named} if left_out else {})})
        cpu = source_cpu(data["meta"])
        runs += [{**run, "cpu": run.get("cpu", cpu), **({"settings": current_settings(run["settings"])}
                                                         if "settings" in run else {})}
                 for row in data["rows"] for run in row["runs"] if not skipped(run, left_out)]
    check_gathered(runs)
    tasks = [t for t in TASKS if any(r["task"] == t for r in runs)]
    learners = [name for name in LEARNERS if any(r["learner"] == name for r in runs)]
    for task in tasks:
        plot(task, runs, max(r["budget"] for r in runs if r["task"] == task), Path(args.figures) / f"{task}.png")
    write_results(args.out, machine_meta(tasks=tasks, learners=learners, sources=metas,
                                         final_return=metas[0]["final_return"]), summarize(runs, tasks, learners))


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed-list", type=int, nargs="*", default=None, help="these seeds instead of 0 … seeds − 1")
    ap.add_argument("--budget", type=int, default=None, help="env-steps per run for every task (default: per task)")
    ap.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of every learner")
    ap.add_argument("--episodes", type=int, default=None, help="ours: episodes per update (default: per task)")
    ap.add_argument("--batch-steps", type=int, default=None,
                    help="ours: a batch of at least N env-steps instead of --episodes (0: episodes; default: per task)")
    ap.add_argument("--batch-end", choices=("whole", "cut", "continue"), default=None,
                    help="ours, with a batch in env-steps: covariant's batch-end — whole episodes, exactly N steps "
                         "with the last episode cut (cut), or exactly N steps, an equal share of each copy, whose "
                         "episodes run on into the next batch, as TRPO's rollouts (continue); cut and continue need "
                         "truncation bootstrap (default: covariant's, whole)")
    ap.add_argument("--centre-advantages", choices=("yes", "no"), default=None,
                    help="ours: centre the advantages per batch (default: per task)")
    ap.add_argument("--truncation", choices=("end", "bootstrap"), default=None,
                    help="ours: a path cut at the time limit ends there or continues by V (default: per task)")
    ap.add_argument("--damping", type=float, default=None,
                    help="covariant-mlp: CG damping (default: per task, TRPO's in ours' units)")
    ap.add_argument("--relative-damping", type=float, default=None,
                    help="covariant-mlp: ρ, adding ρ·λ_max(G) to the damping each update (covariant's "
                         "relative-damping; default: none)")
    ap.add_argument("--policy-inputs", choices=("raw", "normalised"), default=None,
                    help="covariant-mlp: its steps on the observations as they are or standardised by their running "
                         "moments (policy-inputs; default: per task, normalised on MuJoCo, raw elsewhere)")
    ap.add_argument("--mlp-features", default=None,
                    help="covariant-mlp: the network's inputs (covariant's features, e.g. identity:std for the "
                         "observations standardised by a random-action pilot's moments; default: identity)")
    ap.add_argument("--tol", type=float, default=1e-3, help="ours: CG relative tolerance")
    ap.add_argument("--max-iter", type=int, default=None,
                    help="covariant-mlp: CG's iteration limit (default: per task, TRPO's 15 on MuJoCo with "
                         "--cg-truncated, else covariant's, min(10n, 1000))")
    ap.add_argument("--cg-truncated", nargs="?", const="yes", choices=("yes", "no"), default=None,
                    help="covariant-mlp: take CG's iterate at --max-iter as the direction, TRPO's truncated CG "
                         "(covariant's cg-truncated; bare: yes; default: per task, yes on MuJoCo); no: CG solved to "
                         "--tol")
    ap.add_argument("--damped-length", action="store_true",
                    help="ours: measure the step in the damped metric G + δI, as TRPO's step size (damped-length)")
    ap.add_argument("--float32-cg", action="store_true",
                    help="covariant-mlp, a probe: CG's recurrences in float32 as sb3-contrib TRPO's solver runs them "
                         "(use_float32_cg; started from 0)")
    ap.add_argument("--reverse-kl", action="store_true",
                    help="ours, a probe: the step check bounds KL(new ‖ old), as sb3-contrib TRPO's line search "
                         "(use_reverse_kl)")
    ap.add_argument("--value-adam-eps", type=float, default=None,
                    help="ours, value-function mlp, a probe: Adam's ε for V's fits (sb3's 1e-5; default: torch's, "
                         "1e-8; use_value_adam_eps)")
    ap.add_argument("--num-envs", type=int, default=None,
                    help="ours: environment copies stepped side by side (default: 2 with a batch in env-steps, else "
                         "min(episodes, 10))")
    ap.add_argument("--network-dtype", choices=("float64", "float32"), default="float64",
                    help="ours: the floating-point type of the policy network and V (covariant's network-dtype)")
    ap.add_argument("--step", type=float, default=None,
                    help="ours: backtracking metric length, accepted at a sampled KL ≤ step² (default: per task)")
    ap.add_argument("--baseline", default="value", help="ours: value (a learned V, GAE) or mean (per time step)")
    ap.add_argument("--value-function", default="mlp:64,64", help="ours, baseline value: V's model (linear or mlp:…)")
    ap.add_argument("--gae-lambda", type=float, default=0.95, help="ours, baseline value: GAE's λ")
    ap.add_argument("--value-lr", type=float, default=None,
                    help="ours, value-function mlp: Adam's learning rate (default: covariant's, 1e-3)")
    ap.add_argument("--value-targets", choices=("popart", "raw"), default=None,
                    help="ours, value-function mlp: V's targets PopArt-normalised or raw (default: covariant's, popart)")
    ap.add_argument("--value-adam", choices=("reset", "keep"), default=None,
                    help="ours, value-function mlp: a fresh Adam per fit or one for the run (default: covariant's, "
                         "reset)")
    ap.add_argument("--value-inputs", choices=("raw", "normalised"), default=None,
                    help="ours, value-function mlp: V's inputs as they are or standardised by their running moments "
                         "(default: covariant's, raw)")
    ap.add_argument("--beta", type=float, default=0.99, help="ours: GPOMDP's trace β (TRPO's γ)")
    ap.add_argument("--trpo-gamma", type=float, default=None,
                    help="sb3-trpo: its discount γ (default: TRPO's own, 0.99)")
    ap.add_argument("--trpo-reset-each-rollout", action="store_true",
                    help="sb3-trpo, a probe: every rollout starts new episodes, as ours' batch-end cut batches do "
                         "(peers/sb3_trpo.py --reset-each-rollout)")
    ap.add_argument("--rbf", default="256:8:std",
                    help="covariant-rbf: COUNT:BANDWIDTH[:std] of the Fourier features (fourier:… of --features)")
    ap.add_argument("--sb3-python", default=str(HERE / ".venv-sb3" / "bin" / "python"))
    ap.add_argument("--tianshou-python", default=str(HERE / ".venv-tianshou" / "bin" / "python"))
    ap.add_argument("--out", default=str(HERE / "results" / "deeprl.json"))
    ap.add_argument("--figures", default=str(ROOT / "docs" / "deeprl"), help="folder of the figures (TASK.png)")
    ap.add_argument("--from", dest="sources", nargs="+", default=None, metavar="RECORD",
                    help="run nothing: gather the runs of these records (of this script) into one record and figures")
    ap.add_argument("--skip", nargs="+", default=None, metavar="RECORD:TASK:LEARNER[:SEEDS]",
                    help="with --from: leave out that record's runs of that task and learner, or of those seeds "
                         "(joined by commas; superseded by another piece's); the record's meta in the gathered one "
                         "lists what was left out")
    ap.add_argument("--evaluate", type=int, default=0, metavar="EPISODES",
                    help="ours and sb3-trpo: after training (untimed), play the final policy's mean actions for this "
                         "many episodes from the same start states for every learner and run (default: 0, none)")
    ap.add_argument("--one", nargs=4, metavar=("LEARNER", "TASK", "SEED", "BUDGET"), help=argparse.SUPPRESS)
    return ap


def main(argv: list[str]) -> None:
    args = parser().parse_args(argv)
    if args.one:  # a child process: one run of ours
        learner, task, seed, budget = args.one
        print(json.dumps(run_ours(learner, task, int(seed), int(budget), args)), flush=True)
        return
    if args.sources:
        gather(args)
        return
    if args.trpo_reset_each_rollout and "sb3-trpo" not in args.learners:
        raise SystemExit("--trpo-reset-each-rollout: sb3-trpo is not among --learners")
    if args.trpo_gamma is not None and "sb3-trpo" not in args.learners:
        raise SystemExit("--trpo-gamma: sb3-trpo is not among --learners (ours' discount is --beta)")
    if args.evaluate < 0:
        raise SystemExit(f"--evaluate: expected a number of episodes >= 0, got {args.evaluate}")
    if args.num_envs is not None and args.num_envs < 1:
        raise SystemExit(f"--num-envs: expected a number of copies >= 1, got {args.num_envs}")
    if args.value_adam_eps is not None and not (math.isfinite(args.value_adam_eps) and args.value_adam_eps > 0):
        raise SystemExit(f"--value-adam-eps: expected a finite number > 0, got {args.value_adam_eps}")
    if "covariant-mlp" in args.learners:
        for task in args.tasks:  # refuse a solve a task cannot take before any run, not in a child after others
            task_network(task, args)
    for learner, python in (("sb3-trpo", args.sb3_python), ("tianshou-npg", args.tianshou_python)):
        if learner in args.learners and not Path(python).exists():
            raise SystemExit(f"{learner}: no peer python at {python} (run benchmarks/peers/setup_*.sh, or give "
                             f"--{learner.split('-')[0]}-python)")
    seeds = args.seed_list if args.seed_list else list(range(args.seeds))
    runs: list[dict[str, Any]] = []
    for task in args.tasks:
        budget = args.budget or TASKS[task].budget
        for seed in seeds:
            order = list(args.learners) if seed % 2 == 0 else list(reversed(args.learners))
            for learner in order:
                row = run_one(learner, task, seed, budget, args)
                runs.append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "curve"}), flush=True)
                write_record(args, seeds, runs, complete=False)  # a stopped invocation keeps its finished runs
        plot(task, runs, budget, Path(args.figures) / f"{task}.png")
    rows = write_record(args, seeds, runs, complete=True)
    for r in rows:
        print(f"{r['task']:15s} {r['learner']:17s} final {r['final_median']} [{r['final_min']}, {r['final_max']}] "
              f"wall {r['wall_median']:.1f} s  /TRPO {r['wall_over_trpo']}")


def write_record(args: argparse.Namespace, seeds: list[int], runs: list[dict[str, Any]],
                 complete: bool) -> list[dict[str, Any]]:
    """Write the record of ``runs`` to ``--out`` and return its rows: after each run with ``complete`` false (the
    meta still lists every task and seed asked for; the rows hold the runs made), once more at the end with it
    true. ``--from`` gathers either kind."""
    rows = summarize(runs, args.tasks, args.learners)
    write_results(args.out, machine_meta(tasks=args.tasks, seeds=seeds, learners=args.learners, threads=args.threads,
                                         budgets={t: args.budget or TASKS[t].budget for t in args.tasks},
                                         final_return=f"mean training-episode return over the last "
                                                      f"{FINAL_FRACTION:.0%} of the budget",
                                         damping={t: task_damping(t, args) for t in args.tasks},
                                         tol=args.tol, baseline=args.baseline,
                                         steps={t: task_step(t, args) for t in args.tasks},
                                         value_function=args.value_function, gae_lambda=args.gae_lambda,
                                         beta=args.beta, trpo_gamma=args.trpo_gamma, rbf=args.rbf,
                                         episodes=args.episodes, complete=complete),
                  rows, quiet=not complete)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
