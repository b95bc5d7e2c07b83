"""Peer runner: sb3-contrib 2.9 TRPO (default MlpPolicy — 64-64 tanh actor and critic — and default
hyperparameters; ``--gamma`` sets another discount) on any Gymnasium environment id, for a fixed env-step budget,
logging its learning curve.

Run with the benchmark's own venv (see setup_sb3.sh), never the project's:

    benchmarks/.venv-sb3/bin/python benchmarks/peers/sb3_trpo.py --env Hopper-v5 --seed 0 --budget 1000000 --threads 1

The curve has one point per rollout (TRPO's default n_steps = 2048 env-steps): the env-steps so far, the mean return
of the training episodes that finished in that rollout (null if none did) and how many finished. On a Box action
space ``log_std`` has one point per rollout too: the env-steps so far and the mean over the action dimensions of the
policy's log σ that collected it, and ``explained_variance`` one point per rollout: the env-steps so far and
1 − Var(R − V)/Var(R) of the rollout's λ-returns R by the values V its critic gave them when it was collected (fitted
on the earlier rollouts; sb3's own ``explained_variance``). With ``--evaluate N``, ``eval_returns``: the returns of N
episodes of the final policy's mean actions (``bench_deeprl.mean_policy_returns``), played after ``learn``. Prints
one JSON object; ``seconds`` is the wall time of ``learn`` alone (imports, the model's construction and the
evaluation excluded). ``line_search`` has one point per update: the env-steps so far, the trials its line search
made (1: the proposed step passed; ``line_search_max_iter`` trials may also mean none passed) and the sampled KL of
the last one (sb3's measure, KL(new ‖ old) averaged over the steps and the action dimensions), counted by wrapping
the ``kl_divergence`` TRPO's ``train`` calls (once for its gradient, once per trial); the numbers are not changed.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import sb3_contrib
import stable_baselines3
import torch
import sb3_contrib.trpo.trpo as trpo_module
from sb3_contrib import TRPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import explained_variance

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench_deeprl import EVAL_SEED, mean_policy_returns  # noqa: E402  (its imports: stdlib, gymnasium, numpy)


class CurveCallback(BaseCallback):
    """Collects the returns of the training episodes that finish (the Monitor wrapper's ``episode`` info) and, at
    the end of each rollout, appends [env-steps so far, their mean or None, their count], and [env-steps so far,
    the mean log σ] for a diagonal Gaussian policy. With ``reset_each_rollout`` (a probe) every rollout after the
    first starts by resetting the environment: the episode the rollout before cut (bootstrapped there by V, as sb3
    does at a rollout's end) is dropped, and its return never logged — ours' ``batch-end cut`` batches."""

    def __init__(self, reset_each_rollout=False):
        super().__init__()
        self.reset_each_rollout = reset_each_rollout
        self.curve = []
        self.log_std = []
        self.explained_variance = []
        self._returns = []

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:
                self._returns.append(float(info["episode"]["r"]))
        return True

    def _on_rollout_start(self):
        if self.reset_each_rollout and self.num_timesteps > 0:  # learn() has just reset it for the first
            self.model._last_obs = self.model.env.reset()
            self.model._last_episode_starts = np.ones((self.model.env.num_envs,), dtype=bool)

    def _on_rollout_end(self):
        mean = float(np.mean(self._returns)) if self._returns else None
        self.curve.append([int(self.num_timesteps), mean, len(self._returns)])
        self._returns = []
        log_std = getattr(self.model.policy, "log_std", None)  # DiagGaussianDistribution's parameter
        if log_std is not None:
            self.log_std.append([int(self.num_timesteps), float(log_std.detach().mean())])
        buffer = self.model.rollout_buffer  # its returns are computed before this callback runs
        ev = explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        self.explained_variance.append([int(self.num_timesteps), None if not np.isfinite(ev) else float(ev)])


def count_line_search(model):
    """Record each update's line-search trials and last sampled KL (module docstring) into the returned list."""
    kl_divergence, calls, points = trpo_module.kl_divergence, [], []

    def counted(*args, **kwargs):
        value = kl_divergence(*args, **kwargs)
        calls.append(float(value.detach().mean()))
        return value

    trpo_module.kl_divergence = counted
    train = model.train

    def counted_train(*args, **kwargs):
        calls.clear()
        out = train(*args, **kwargs)
        points.append([int(model.num_timesteps), len(calls) - 1, calls[-1] if len(calls) > 1 else None])
        return out

    model.train = counted_train
    return points


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", type=int, required=True, help="env-steps of training")
    ap.add_argument("--threads", type=int, default=None, help="pin torch's threads (default: torch's own)")
    ap.add_argument("--gamma", type=float, default=None, help="TRPO's discount γ (default: TRPO's own, 0.99)")
    ap.add_argument("--evaluate", type=int, default=0, metavar="EPISODES",
                    help="after learn (untimed): play the final policy's predict(deterministic=True) for this many "
                         "episodes, episode i from reset(seed=EVAL_SEED + i) (default: 0, none)")
    ap.add_argument("--reset-each-rollout", action="store_true",
                    help="a probe: start every rollout with new episodes (CurveCallback), as ours' batch-end cut does; "
                         "TRPO's own episodes run on across its rollouts")
    ap.add_argument("--eval-seed", type=int, default=EVAL_SEED, help="EVAL_SEED of --evaluate")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    overrides = {} if args.gamma is None else {"gamma": args.gamma}
    model = TRPO("MlpPolicy", args.env, seed=args.seed, device="cpu", verbose=0, **overrides)
    cb = CurveCallback(reset_each_rollout=args.reset_each_rollout)
    line_search = count_line_search(model)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.budget, callback=cb)
    seconds = time.perf_counter() - t0
    evaluation = {}
    if args.evaluate:  # bench_deeprl's own episodes, played by sb3's predict (the mean, clipped to a Box's bounds)
        returns = mean_policy_returns(args.env, lambda obs: model.predict(obs, deterministic=True)[0], args.evaluate,
                                      args.eval_seed)
        evaluation = {"eval_returns": returns}
    print(json.dumps({"peer": "sb3-contrib", "version": sb3_contrib.__version__,
                      "stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
                      "gymnasium": gymnasium.__version__, "algorithm": "TRPO", "policy": "MlpPolicy (defaults)",
                      "env": args.env, "seed": args.seed, "train_steps": int(model.num_timesteps),
                      "seconds": seconds, "curve": cb.curve, **({"log_std": cb.log_std} if cb.log_std else {}),
                      "explained_variance": cb.explained_variance, "line_search": line_search,
                      "settings": {"gamma": float(model.gamma),
                                   **({"reset_each_rollout": True} if args.reset_each_rollout else {})},
                      "torch_threads": torch.get_num_threads(),
                      "python": sys.version.split()[0], **evaluation}))


if __name__ == "__main__":
    main()
