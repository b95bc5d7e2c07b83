"""Peer dump: sb3-contrib TRPO's own updates — its rollout, its policy before the update and the direction and step
it took — for ``benchmarks/bench_trpo_direction.py`` to recompute with covariant's solver on the same batch.

TRPO runs with its defaults (64-64 tanh MlpPolicy, 2048 env-steps per rollout) on ``--env``. Before each update listed
in ``--updates`` (0 is the first) the script keeps the rollout's observations and actions, the advantages as TRPO's
``train`` normalises them ((A − mean)/(std + 1e-8), std with Bessel's correction: torch's), the actor's parameters
(the policy network, ``action_net`` and ``log_std``: covariant's ``mlp:64,64`` θ, there in the order layers then log
σ), and, split by parameter as they are (``FIELD:NAME``), the policy objective's gradient, the search direction s its
CG returned and, after the update, the change of the actor's parameters (the line search's accepted step, or zeros);
and sᵀ(H + δI)s by TRPO's own damped KL-Hessian product. For ours' advantages on the same rollout it keeps the
buffer's rewards (γ·V(terminal observation) added on a truncation), values, episode starts and TRPO's advantages
before normalising (``raw_advantages``), V after the rollout's last step and whether that step ended an episode
(``last_value``, ``last_done``: what ``compute_returns_and_advantage`` was given), γ and λ. It also keeps the count,
mean and sum of squared deviations of every observation of the rollouts so far, this one included (what covariant's
``policy-inputs normalised`` standardises by, there with a random-action pilot's moments in front). For the critic's
fit on the same data it keeps the buffer's λ-returns (``returns``, the fit's targets), the critic's weights before and
after the update's fit (``critic_before``, ``critic_after``: flat, in covariant's ``mlp:64,64`` V order, each layer's
weight then bias), Adam's state for them before and after (``adam_before``, ``adam_after``: the first and second moment
estimates stacked; ``adam_steps_before``, ``adam_steps_after``), Adam's learning rate and ε, the minibatch size, and
the minibatch orders of its passes (``critic_orders``: the permutations its buffer drew, one per pass).

Run with the benchmark's sb3 venv (setup_sb3.sh); one ``update-K.npz`` per listed update in ``--out``, no pickle:

    benchmarks/.venv-sb3/bin/python benchmarks/peers/sb3_trpo_batches.py --env Swimmer-v5 --updates 0 50 150 \\
        --out /tmp/trpo-batches
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import sb3_contrib
import sb3_contrib.trpo.trpo as trpo_module
import torch
from sb3_contrib import TRPO


class DumpingTRPO(TRPO):
    """TRPO that writes its rollout, its actor before the update, its search direction and its step for the
    updates in ``wanted`` (:func:`main`)."""

    def __init__(self, *args, wanted=(), out=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.wanted, self.out, self.count = set(wanted), Path(out), 0
        self.moments = (0, None, None)  # count, mean, sum of squared deviations of the observations so far
        self._captured = []
        compute = self.rollout_buffer.compute_returns_and_advantage

        def capture(last_values, dones):  # what the rollout's end bootstraps from
            self._last = (float(last_values.flatten()[0]), bool(np.asarray(dones).flatten()[0]))
            return compute(last_values=last_values, dones=dones)

        self.rollout_buffer.compute_returns_and_advantage = capture

    def _merge(self, rows):
        n, mean, m2 = self.moments
        k, batch_mean = rows.shape[0], rows.mean(axis=0)
        batch_m2 = ((rows - batch_mean) ** 2).sum(axis=0)
        if n == 0:
            self.moments = (k, batch_mean, batch_m2)
            return
        delta, total = batch_mean - mean, n + k
        self.moments = (total, mean + delta * k / total, m2 + batch_m2 + delta ** 2 * n * k / total)

    def _capturing(self, solver):
        def solve(matrix_vector_dot_fn, b, max_iter=10, residual_tol=1e-10):
            s = solver(matrix_vector_dot_fn, b, max_iter=max_iter, residual_tol=residual_tol)
            self._captured.append((s.detach().double().numpy().copy(),
                                   float(s @ matrix_vector_dot_fn(s, retain_graph=True)),
                                   b.detach().double().numpy().copy()))
            return s
        return solve

    def _actor(self):
        return [(name, p) for name, p in self.policy.named_parameters() if "value" not in name]

    def _critic(self):
        """The critic's weights, flat (sb3's order: its value branch's layers then ``value_net``, each weight then
        bias, which is covariant's V order), and Adam's first and second moment estimates and step count for them
        (zeros and 0 before Adam's first step)."""
        params = [p for name, p in self.policy.named_parameters() if "value" in name]
        state = self.policy.optimizer.state
        weights = np.concatenate([p.detach().double().numpy().ravel() for p in params])
        if not all(p in state for p in params):
            return weights, np.zeros((2, weights.size)), 0
        moments = np.stack([np.concatenate([state[p][k].detach().double().numpy().ravel() for p in params])
                            for k in ("exp_avg", "exp_avg_sq")])
        return weights, moments, int(state[params[0]]["step"])

    def train(self):
        buffer, index = self.rollout_buffer, self.count
        self.count += 1
        obs = buffer.observations.reshape(-1, *buffer.obs_shape).astype(np.float64)
        self._merge(obs)
        if index not in self.wanted:
            return super().train()
        before = {name: p.detach().double().numpy().copy() for name, p in self._actor()}
        rollout = {k: getattr(buffer, k).flatten().astype(np.float64) for k in
                   ("rewards", "values", "episode_starts", "advantages")}
        advantages = torch.as_tensor(buffer.advantages.flatten())
        normalised = ((advantages - advantages.mean()) / (advantages.std() + 1e-8)).double().numpy()
        returns = buffer.returns.flatten().astype(np.float64)
        critic_before, adam_before, steps_before = self._critic()
        solver, self._captured = trpo_module.conjugate_gradient_solver, []
        trpo_module.conjugate_gradient_solver = self._capturing(solver)
        permutation, orders = np.random.permutation, []

        def recording(n):  # the buffer's minibatch orders: one for the policy's pass, then one per critic pass
            order = permutation(n)
            orders.append(np.asarray(order, dtype=np.int64).copy())
            return order

        np.random.permutation = recording
        try:
            super().train()
        finally:
            trpo_module.conjugate_gradient_solver = solver
            np.random.permutation = permutation
        if len(orders) != 1 + self.n_critic_updates:
            raise RuntimeError(f"expected {1 + self.n_critic_updates} minibatch orders in TRPO's train, got "
                               f"{len(orders)}")
        critic_after, adam_after, steps_after = self._critic()
        group = self.policy.optimizer.param_groups[0]
        direction, damped_quadratic, gradient = self._captured[0]
        after = {name: p.detach().double().numpy() for name, p in self._actor()}
        n, mean, m2 = self.moments
        offsets = np.cumsum([0] + [before[k].size for k in before])
        parts = {}  # FIELD:NAME, each actor parameter's own array (sb3 orders log_std first)
        for (name, value), lo, hi in zip(before.items(), offsets[:-1], offsets[1:]):
            parts.update({f"theta:{name}": value, f"step:{name}": after[name] - value,
                          f"direction:{name}": direction[lo:hi].reshape(value.shape),
                          f"gradient:{name}": gradient[lo:hi].reshape(value.shape)})
        np.savez(self.out / f"update-{index}.npz", observations=obs,
                 actions=buffer.actions.reshape(obs.shape[0], -1).astype(np.float64), advantages=normalised,
                 damped_quadratic=np.float64(damped_quadratic), **parts, target_kl=np.float64(self.target_kl),
                 cg_damping=np.float64(self.cg_damping), cg_max_steps=np.int64(self.cg_max_steps),
                 moments_count=np.int64(n), moments_mean=mean, moments_m2=m2, update=np.int64(index),
                 env_steps=np.int64(self.num_timesteps), rewards=rollout["rewards"], values=rollout["values"],
                 episode_starts=rollout["episode_starts"], raw_advantages=rollout["advantages"],
                 last_value=np.float64(self._last[0]), last_done=np.bool_(self._last[1]),
                 gamma=np.float64(self.gamma), gae_lambda=np.float64(self.gae_lambda), returns=returns,
                 critic_before=critic_before, critic_after=critic_after, adam_before=adam_before,
                 adam_after=adam_after, adam_steps_before=np.int64(steps_before),
                 adam_steps_after=np.int64(steps_after), critic_lr=np.float64(group["lr"]),
                 adam_eps=np.float64(group["eps"]), critic_batch_size=np.int64(self.batch_size),
                 critic_orders=np.stack(orders[1:]))
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Swimmer-v5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--updates", type=int, nargs="+", default=[0, 50, 150])
    ap.add_argument("--out", required=True, help="folder of the update-K.npz files (created)")
    args = ap.parse_args(argv)
    if any(k < 0 for k in args.updates):
        sys.exit(f"--updates: expected update indices >= 0, got {args.updates}")
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = DumpingTRPO("MlpPolicy", args.env, seed=args.seed, device="cpu", verbose=0, wanted=args.updates, out=out)
    model.learn(total_timesteps=(max(args.updates) + 1) * model.n_steps)
    print(json.dumps({"env": args.env, "seed": args.seed, "updates": sorted(args.updates), "out": str(out),
                      "sb3_contrib": sb3_contrib.__version__, "torch": torch.__version__}))


if __name__ == "__main__":
    main()
