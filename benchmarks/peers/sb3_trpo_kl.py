"""Peer check: the KL that sb3-contrib TRPO bounds, against the KL of the whole action distribution.

sb3-contrib TRPO bounds ``kl_divergence(new, old).mean()`` by ``target_kl``. For a diagonal Gaussian,
stable-baselines3's ``kl_divergence`` returns torch's KL per action dimension, so that mean runs over the rollout's
steps and the d action dimensions. This script runs TRPO (default settings) for a few updates and reports, after each,
both numbers on the update's rollout: sb3's ``mean_per_dimension`` and ``per_step`` (summed over the dimensions, then
averaged over steps: the KL between the two policies' action distributions, which covariant measures). Their ratio is
d, so TRPO's target 0.01 is a bound of 0.01·d on the KL per step (bench_deeprl.trpo_region).

Run with the benchmark's sb3 venv (setup_sb3.sh):

    benchmarks/.venv-sb3/bin/python benchmarks/peers/sb3_trpo_kl.py --env Walker2d-v5 --updates 3

Prints one JSON object: the env, d, and per update the two KLs.
"""
import argparse
import copy
import json

import torch
from sb3_contrib import TRPO


class MeasuredTRPO(TRPO):
    """TRPO that measures the KL between the policies before and after each update on that update's rollout."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.kls = []

    def train(self):
        before = copy.deepcopy(self.policy)
        buffer = self.rollout_buffer
        obs = torch.as_tensor(buffer.observations.reshape(-1, *buffer.obs_shape))
        super().train()
        with torch.no_grad():
            old = before.get_distribution(obs).distribution
            new = self.policy.get_distribution(obs).distribution
            per_dimension = torch.distributions.kl_divergence(new, old)  # (steps, d): what sb3's mean runs over
            self.kls.append({"mean_per_dimension": float(per_dimension.mean()),
                             "per_step": float(per_dimension.sum(dim=-1).mean())})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Walker2d-v5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--updates", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = MeasuredTRPO("MlpPolicy", args.env, seed=args.seed, device="cpu", verbose=0)
    model.learn(total_timesteps=args.updates * model.n_steps)
    print(json.dumps({"env": args.env, "action_dim": int(model.action_space.shape[0]),
                      "target_kl": model.target_kl, "updates": model.kls}))


if __name__ == "__main__":
    main()
