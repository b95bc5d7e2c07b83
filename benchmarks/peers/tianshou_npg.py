"""Peer runner: tianshou 2.0 NPG with a 64-64 tanh actor and a 64-64 tanh critic on any Gymnasium environment id,
for a fixed env-step budget, logging its learning curve.

Run with the benchmark's own venv (see setup_tianshou.sh), never the project's:

    benchmarks/.venv-tianshou/bin/python benchmarks/peers/tianshou_npg.py --env Hopper-v5 --seed 0 --budget 1000000

Settings: NPG's own defaults (trust-region size 0.5, damping 0.1 and 10 CG iterations — fixed inside NPG —, 5
critic steps of Adam at 1e-3 per update, GAE λ = 0.95, γ = 0.99, advantage normalisation), the whole collected batch
per update (``--collect`` env-steps, default 2048 like TRPO's rollout) from ``--train-envs`` copies (DummyVectorEnv),
orthogonal weights with zero biases as tianshou's examples initialise them; Box actions: a Gaussian with a state-free
log σ (starting at 0), its mean unbounded and clipped to the action bounds (tianshou's ``clip``); Discrete actions: a
categorical over the actor's logits. The trainer runs one epoch of ``--budget`` env-steps with no test collector.

The curve has one point per collection: the env-steps so far, the mean return of the training episodes that
finished in it (null if none did) and how many finished — recorded by a logger handed to the trainer, the hook
tianshou offers for that. With ``--evaluate N``, ``eval_returns``: the returns of N episodes of the final policy's
mean actions (a categorical's most probable one), tianshou's own ``compute_action`` with deterministic evaluation,
mapped to the action bounds as in training, played after training through ``bench_deeprl.mean_policy_returns``.
Prints one JSON object; ``seconds`` is the wall time of the training alone.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import tianshou
import torch
from tianshou.algorithm import NPG
from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector, CollectStats, VectorReplayBuffer
from tianshou.env import DummyVectorEnv
from tianshou.trainer import OnPolicyTrainerParams
from tianshou.utils.logger.logger_base import LazyLogger
from tianshou.utils.net.common import Net
from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic
from tianshou.utils.net.discrete import DiscreteActor, DiscreteCritic
from torch import nn
from torch.distributions import Categorical, Independent, Normal

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench_deeprl import EVAL_SEED, mean_policy_returns  # noqa: E402  (its imports: stdlib, gymnasium, numpy)


class CurveLogger(LazyLogger):
    """Keeps [env-steps so far, mean return of the episodes finished in the collection or None, their count] for
    every training collection the trainer reports; writes nothing."""

    def __init__(self):
        super().__init__()
        self.curve = []

    def log_training_data(self, log_data, step):
        returns = np.asarray(log_data.get("returns", []), dtype=float)
        self.curve.append([int(step), float(returns.mean()) if returns.size else None, int(returns.size)])


def gaussian(loc_scale):
    loc, scale = loc_scale
    return Independent(Normal(loc, scale), 1)


def categorical(logits):
    return Categorical(logits=logits)


def build(env, hidden):
    """The NPG algorithm for ``env``'s spaces: actor and critic on 64-64 tanh trunks."""
    obs_shape = env.observation_space.shape
    trunk = lambda: Net(state_shape=obs_shape, hidden_sizes=hidden, activation=nn.Tanh)  # noqa: E731
    if isinstance(env.action_space, gym.spaces.Discrete):
        actor = DiscreteActor(preprocess_net=trunk(), action_shape=int(env.action_space.n), softmax_output=False)
        critic = DiscreteCritic(preprocess_net=trunk())
        policy = ProbabilisticActorPolicy(actor=actor, dist_fn=categorical, action_space=env.action_space,
                                          action_scaling=False, action_bound_method=None)
    else:
        actor = ContinuousActorProbabilistic(preprocess_net=trunk(), action_shape=env.action_space.shape,
                                             unbounded=True)
        critic = ContinuousCritic(preprocess_net=trunk())
        policy = ProbabilisticActorPolicy(actor=actor, dist_fn=gaussian, action_space=env.action_space,
                                          action_scaling=True, action_bound_method="clip")
    for m in list(actor.modules()) + list(critic.modules()):
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)
    return NPG(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=1e-3))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budget", type=int, required=True, help="env-steps of training")
    ap.add_argument("--threads", type=int, default=None, help="pin torch's threads (default: torch's own)")
    ap.add_argument("--collect", type=int, default=2048, help="env-steps per update")
    ap.add_argument("--train-envs", type=int, default=8)
    ap.add_argument("--evaluate", type=int, default=0, metavar="EPISODES",
                    help="after training (untimed): play the final policy's mean actions for this many episodes, "
                         "episode i from reset(seed=EVAL_SEED + i) (default: 0, none)")
    ap.add_argument("--eval-seed", type=int, default=EVAL_SEED, help="EVAL_SEED of --evaluate")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    probe = gym.make(args.env)
    algorithm = build(probe, [64, 64])
    probe.close()
    envs = DummyVectorEnv([lambda: gym.make(args.env) for _ in range(args.train_envs)])
    envs.seed(args.seed)
    collector = Collector[CollectStats](algorithm, envs, VectorReplayBuffer(max(args.collect, 2048) * 2,
                                                                             args.train_envs))
    logger = CurveLogger()
    t0 = time.perf_counter()
    algorithm.run_training(OnPolicyTrainerParams(
        training_collector=collector, max_epochs=1, epoch_num_steps=args.budget,
        collection_step_num_env_steps=args.collect, update_step_num_repetitions=1, batch_size=None,
        logger=logger, verbose=False, show_progress=False))
    seconds = time.perf_counter() - t0
    envs.close()
    evaluation = {}
    if args.evaluate:  # bench_deeprl's own episodes, played by the policy's mode (deterministic evaluation)
        policy = algorithm.policy
        policy.deterministic_eval, policy.is_within_training_step = True, False
        policy.eval()
        with torch.no_grad():
            evaluation = {"eval_returns": mean_policy_returns(args.env, policy.compute_action, args.evaluate,
                                                              args.eval_seed)}
    steps = logger.curve[-1][0] if logger.curve else 0
    print(json.dumps({"peer": "tianshou", "version": tianshou.__version__, "torch": torch.__version__,
                      "gymnasium": gym.__version__, "algorithm": "NPG", "policy": "64-64 tanh actor and critic",
                      "env": args.env, "seed": args.seed, "train_steps": steps, "seconds": seconds,
                      "curve": logger.curve, "torch_threads": torch.get_num_threads(),
                      "python": sys.version.split()[0], **evaluation}))


if __name__ == "__main__":
    main()
