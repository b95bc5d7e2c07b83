"""Peer check: the KL that sb3-contrib TRPO bounds, against the KL of the whole action distribution, and how much of
its step's damped length lies in the metric.

sb3-contrib TRPO bounds ``kl_divergence(new, old).mean()`` by ``target_kl``. For a diagonal Gaussian,
stable-baselines3's ``kl_divergence`` returns torch's KL per action dimension, so that mean runs over the rollout's
steps and the d action dimensions. This script runs TRPO (default settings) for a few updates and reports, after each,
both numbers on the update's rollout: sb3's ``mean_per_dimension`` and ``per_step`` (summed over the dimensions, then
averaged over steps: the KL between the two policies' action distributions, which covariant measures). Their ratio is
d, so TRPO's target 0.01 is a bound of 0.01·d on the KL per step (bench_deeprl.trpo_region).

It also records, per update, ``share`` = sᵀHs / sᵀ(H + δI)s of TRPO's search direction s (its CG at 15 iterations on
the damped KL-Hessian product H + δI, δ = ``cg_damping``), the quantity ``benchmarks/bench_step_length.py`` records
for ours: TRPO sizes its step by the damped length, so its step's quadratic KL is ``share`` × target. ``cosine`` is
the cosine between s and the same system solved by CG to convergence (200 iterations), so 1 means the 15 iterations
had already solved it.

Run with the benchmark's sb3 venv (setup_sb3.sh):

    benchmarks/.venv-sb3/bin/python benchmarks/peers/sb3_trpo_kl.py --env Walker2d-v5 --updates 3

Prints one JSON object: the env, d, and per update the two KLs, the share and the cosine. With ``--out`` it also
writes a record (its meta and one row per ``--stretch`` updates: the medians) for ``results_tables.py``.
"""
import argparse
import copy
import json
import statistics
import sys
from pathlib import Path

import sb3_contrib.trpo.trpo as trpo_module
import torch
from sb3_contrib import TRPO

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import machine_meta, write_results  # noqa: E402

CONVERGED_ITERATIONS = 200
"""CG iterations of the reference solve that ``cosine`` compares TRPO's 15-iteration direction with."""


class MeasuredTRPO(TRPO):
    """TRPO that measures the KL between the policies before and after each update on that update's rollout, and the
    share of its search direction's damped length that lies in the undamped KL Hessian."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.kls = []
        self._directions = []

    def _measured_solver(self, solver):
        """``solver`` (sb3's CG), recording each direction's share and its cosine with the converged solve."""
        def solve(matrix_vector_dot_fn, b, max_iter=10, residual_tol=1e-10):
            s = solver(matrix_vector_dot_fn, b, max_iter=max_iter, residual_tol=residual_tol)
            converged = solver(matrix_vector_dot_fn, b, max_iter=CONVERGED_ITERATIONS, residual_tol=1e-20)
            damped = float(s @ matrix_vector_dot_fn(s))  # sb3's product includes the damping
            cosine = float(s @ converged) / float(s.norm() * converged.norm())
            self._directions.append({"share": (damped - self.cg_damping * float(s @ s)) / damped, "cosine": cosine})
            return s
        return solve

    def train(self):
        before = copy.deepcopy(self.policy)
        buffer = self.rollout_buffer
        obs = torch.as_tensor(buffer.observations.reshape(-1, *buffer.obs_shape))
        solver = trpo_module.conjugate_gradient_solver
        trpo_module.conjugate_gradient_solver = self._measured_solver(solver)
        try:
            super().train()
        finally:
            trpo_module.conjugate_gradient_solver = solver
        with torch.no_grad():
            old = before.get_distribution(obs).distribution
            new = self.policy.get_distribution(obs).distribution
            per_dimension = torch.distributions.kl_divergence(new, old)  # (steps, d): what sb3's mean runs over
            self.kls.append({"mean_per_dimension": float(per_dimension.mean()),
                             "per_step": float(per_dimension.sum(dim=-1).mean()), **self._directions[-1]})


def stretches(updates, env, stretch):
    """One row per ``stretch`` updates: the medians of the per-update figures."""
    rows = []
    for lo in range(0, len(updates), stretch):
        chunk = updates[lo:lo + stretch]
        rows.append({"task": env, "updates": f"{lo}–{lo + len(chunk) - 1}", "count": len(chunk),
                     **{key: statistics.median(u[key] for u in chunk)
                        for key in ("mean_per_dimension", "per_step", "share", "cosine")}})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Walker2d-v5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--stretch", type=int, default=50, help="with --out: updates per row of the record")
    ap.add_argument("--out", default=None, help="also write the record here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = MeasuredTRPO("MlpPolicy", args.env, seed=args.seed, device="cpu", verbose=0)
    model.learn(total_timesteps=args.updates * model.n_steps)
    print(json.dumps({"env": args.env, "action_dim": int(model.action_space.shape[0]),
                      "target_kl": model.target_kl, "updates": model.kls}))
    if args.out:
        write_results(args.out, machine_meta(env=args.env, seed=args.seed, target_kl=model.target_kl,
                                             cg_damping=model.cg_damping, cg_max_steps=model.cg_max_steps,
                                             torch=torch.__version__),
                      stretches(model.kls, args.env, args.stretch))


if __name__ == "__main__":
    main()
