"""CartPole-v1 with a 64-64 tanh network (issue 12): covariant's natural gradient against sb3-contrib TRPO.

Both learners use the same network (64-64 tanh MLP, categorical head over CartPole's 4 raw observations), the same
torch threads (``--threads``, default 1, pinned in both processes), the same env-step budget (``--budget``, default
300 000) and the same solved criterion as benchmarks/bench_cartpole.py: a mean return ≥ 475 over 100 fresh evaluation
episodes of the stochastic policy. Seeds run alternately: ours, then the peer, for each seed.

Ours: ``covariant.training.train(env="CartPole-v1", policy="mlp:64,64", …)`` — 10 episodes per update on 10 vector
copies, GPOMDP with the per-time baseline, the per-step metric normalised per visited step (TRPO's mean KL) as the
exact Gauss–Newton product, solved by CG with damping ``--damping`` (0.1, TRPO's) to relative tolerance ``--tol``,
the backtracking step of metric length ``--step`` (0.1: sampled KL ≤ ε² = 0.01, TRPO's target), an evaluation every
``--eval-every`` updates; the run stops when solved or past the budget. Peer: benchmarks/peers/sb3_trpo_cartpole.py
(default MlpPolicy — 64-64 tanh — and hyperparameters; its own venv, ``bash benchmarks/peers/setup_sb3.sh``).

    python benchmarks/bench_cartpole_mlp.py [--seeds 5] [--threads 1] [--budget 300000] [--baseline value --gae-lambda 0.95]
        [--value-function mlp:64,64] [--beta 0.99] [--no-peer] [--peer-python PATH] [--out FILE]

``--baseline value --value-function mlp:64,64 --gae-lambda 0.95 --beta 0.99 --step 0.1414 --max-kl 0.01
--eval-every 1 --out benchmarks/results/cartpole_mlp_value.json`` is TRPO's critic, γ and trust region (a proposed
step of quadratic KL ½ΔᵀGΔ = 0.1414²/2 = 0.01, accepted at a sampled KL ≤ 0.01: sb3's ``target_kl``), evaluated
after every update as the peer is after every rollout (benchmarks/RESULTS.md, second table).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_meta, write_results  # noqa: E402

HERE = Path(__file__).resolve().parent
PEER_PYTHON = HERE / ".venv-sb3" / "bin" / "python"
PEER_SCRIPT = HERE / "peers" / "sb3_trpo_cartpole.py"


def ours(seed: int, args: argparse.Namespace) -> dict:
    from covariant.training import train

    def budget(state):
        if state.total_steps >= args.budget:
            state.stop = True

    t0 = time.perf_counter()
    result = train(env="CartPole-v1", policy="mlp:64,64", torch_threads=args.threads, iterations=10_000,
                   episodes=10, num_envs=10, metric="per-step", metric_scale="step", damping=args.damping,
                   tol=args.tol, step=f"backtracking:{args.step}", seed=seed, eval_episodes=100,
                   eval_every=args.eval_every, target_return=475.0, baseline=args.baseline, gae_lambda=args.gae_lambda,
                   beta=args.beta, max_kl=args.max_kl, callbacks=[budget],
                   **({"value_function": args.value_function} if args.baseline == "value" else {}))
    seconds = time.perf_counter() - t0
    solved = result.solved_at is not None
    last = result.history[-1]
    return {"learner": "covariant", "seed": seed, "solved": solved, "updates": len(result.history),
            "train_steps": last["total_steps"], "seconds": seconds,
            "eval_seconds": sum(e["seconds"] for e in result.evaluations),
            "final_eval": result.evaluations[-1]["mean_return"] if result.evaluations else None,
            "cg_iterations_median": statistics.median(h["solver_iterations"] or 0 for h in result.history)}


def peer(seed: int, args: argparse.Namespace) -> dict:
    out = subprocess.run([args.peer_python, str(PEER_SCRIPT), "--seed", str(seed), "--max-steps", str(args.budget),
                          "--threads", str(args.threads)], check=True, capture_output=True, text=True)
    data = json.loads(out.stdout.strip().splitlines()[-1])
    return {"learner": "sb3-contrib TRPO", "seed": seed, "solved": data["solved"] is not None,
            "train_steps": data["solved"]["steps"] if data["solved"] else data["train_steps"],
            "seconds": data["seconds"], "eval_seconds": data["eval_seconds"],
            "final_eval": data["evaluations"][-1]["mean_return"] if data["evaluations"] else None,
            "torch_threads": data["torch_threads"], "version": data["version"]}


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--budget", type=int, default=300_000)
    ap.add_argument("--damping", type=float, default=0.1)
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--step", type=float, default=0.1)
    ap.add_argument("--baseline", default="mean", help="ours: mean (per time step) or value (fitted V, GAE)")
    ap.add_argument("--gae-lambda", type=float, default=1.0)
    ap.add_argument("--value-function", default="linear", help="ours, baseline value: linear or mlp:H1,H2,...")
    ap.add_argument("--beta", type=float, default=None, help="ours: GPOMDP's trace β (default 1)")
    ap.add_argument("--max-kl", type=float, default=None, help="ours: bound on the sampled KL (default step²)")
    ap.add_argument("--seed-list", type=int, nargs="*", default=None, help="these seeds instead of 0 … seeds − 1")
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--peer-python", default=str(PEER_PYTHON), help="the sb3-contrib venv's python")
    ap.add_argument("--out", default="benchmarks/results/cartpole_mlp.json")
    args = ap.parse_args(argv)
    rows = []
    for seed in args.seed_list if args.seed_list else range(args.seeds):
        for learner in (ours,) if args.no_peer else (ours, peer):
            row = learner(seed, args)
            rows.append(row)
            print(json.dumps(row), flush=True)
    for name in sorted({r["learner"] for r in rows}):
        mine = [r for r in rows if r["learner"] == name]
        solved = [r["train_steps"] for r in mine if r["solved"]]
        print(f"{name}: solved {len(solved)}/{len(mine)}, env-steps {[r['train_steps'] for r in mine]}, median "
              f"{statistics.median(solved) if solved else None}, median wall "
              f"{statistics.median(r['seconds'] for r in mine):.1f} s")
    write_results(args.out, machine_meta(threads=args.threads, budget=args.budget, damping=args.damping,
                                         tol=args.tol, step=args.step, baseline=args.baseline,
                                         gae_lambda=args.gae_lambda, value_function=args.value_function,
                                         beta=args.beta, max_kl=args.max_kl, eval_every=args.eval_every), rows)


if __name__ == "__main__":
    main(sys.argv[1:])
