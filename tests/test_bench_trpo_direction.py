"""benchmarks/bench_trpo_direction.py against TRPO's update computed independently: a dump in sb3's layout (its
parameter names, log σ first) whose gradient is autograd's of TRPO's surrogate, whose direction is a hand-written
15-iteration CG on the double-backpropagation Hessian of TRPO's KL (a mean over the steps and the action dimensions)
plus 0.1·I, as sb3-contrib computes them — so the script's name mapping and its factor d between the two units
are checked, not assumed."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import bench_trpo_direction  # noqa: E402

from covariant.policies.neural import make_mlp_policy  # noqa: E402

SB3 = {"layers.0.weight": "mlp_extractor.policy_net.0.weight", "layers.0.bias": "mlp_extractor.policy_net.0.bias",
       "layers.1.weight": "mlp_extractor.policy_net.2.weight", "layers.1.bias": "mlp_extractor.policy_net.2.bias",
       "layers.2.weight": "action_net.weight", "layers.2.bias": "action_net.bias", "head.log_std": "log_std"}


def _gaussian(params, x):
    h = torch.tanh(x @ params["layers.0.weight"].T + params["layers.0.bias"])
    h = torch.tanh(h @ params["layers.1.weight"].T + params["layers.1.bias"])
    return h @ params["layers.2.weight"].T + params["layers.2.bias"], params["head.log_std"]


def _cg(product, b, iterations):
    x, r = torch.zeros_like(b), b.clone()
    p, rr = r.clone(), r @ r
    for _ in range(iterations):
        ap = product(p)
        alpha = rr / (p @ ap)
        x, r = x + alpha * p, r - alpha * ap
        new = r @ r
        p, rr = r + new / rr * p, new
    return x


def _trpo_dump(path, n_obs=3, d=2, n_rows=96, seed=0):
    """One TRPO update in sb3's layout and units, computed with torch alone (module docstring)."""
    rng = np.random.default_rng(seed)
    policy, theta = make_mlp_policy(n_obs, False, d, (64, 64), seed=seed)
    theta = theta.copy()
    theta[-d:] = [-0.3, 0.2]  # log σ away from 0
    named = {k: torch.tensor(v, dtype=torch.float64) for k, v in policy.named_arrays(theta).items()}
    obs = torch.tensor(rng.normal(size=(n_rows, n_obs)) * [1.0, 3.0, 0.2])
    with torch.no_grad():
        mean, log_std = _gaussian(named, obs)
        acts = mean + torch.exp(log_std) * torch.tensor(rng.normal(size=(n_rows, d)))
    adv = torch.tensor(rng.normal(size=n_rows))
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    order = list(named)
    var = {k: v.clone().requires_grad_(True) for k, v in named.items()}
    mu, ls = _gaussian(var, obs)
    old = torch.distributions.Normal(mean, torch.exp(log_std))
    new = torch.distributions.Normal(mu, torch.exp(ls).expand_as(mu))
    ratio = torch.exp(new.log_prob(acts).sum(-1) - old.log_prob(acts).sum(-1))
    grads = torch.autograd.grad((ratio * adv).mean(), [var[k] for k in order], retain_graph=True)
    g = torch.cat([x.reshape(-1) for x in grads])
    kl = torch.distributions.kl_divergence(new, old).mean()  # over the steps and the d dimensions: sb3's
    kl_grad = torch.cat([x.reshape(-1) for x in torch.autograd.grad(kl, [var[k] for k in order], create_graph=True)])

    def product(v):
        hv = torch.autograd.grad(kl_grad @ v, [var[k] for k in order], retain_graph=True)
        return torch.cat([x.reshape(-1) for x in hv]) + 0.1 * v

    s = _cg(product, g, 15).detach()
    damped = float(s @ product(s))
    step = 0.8 * math.sqrt(2 * 0.01 / damped) * s  # one backtrack: any vector, reported as it is
    sizes = np.cumsum([0] + [named[k].numel() for k in order])
    parts = {}
    for k, lo, hi in zip(order, sizes[:-1], sizes[1:]):
        shape = tuple(named[k].shape)
        parts.update({f"theta:{SB3[k]}": named[k].numpy(), f"gradient:{SB3[k]}": g[lo:hi].numpy().reshape(shape),
                      f"direction:{SB3[k]}": s[lo:hi].numpy().reshape(shape),
                      f"step:{SB3[k]}": step[lo:hi].numpy().reshape(shape)})
    parts = dict(sorted(parts.items(), key=lambda kv: not kv[0].endswith("log_std")))  # sb3 keeps log σ first
    x = obs.numpy()
    np.savez(path, observations=x, actions=acts.numpy(), advantages=adv.numpy(), damped_quadratic=damped,
             target_kl=0.01, cg_damping=0.1, cg_max_steps=15, moments_count=n_rows, moments_mean=x.mean(0),
             moments_m2=((x - x.mean(0)) ** 2).sum(0), update=7, env_steps=16384, **parts)
    return policy, theta, step.numpy()


def test_the_recomputed_update_is_trpos_own(tmp_path):
    path = tmp_path / "update-7.npz"
    policy, theta, accepted = _trpo_dump(path)
    row = bench_trpo_direction.compare(path)
    assert row["update"] == 7 and row["env_steps"] == 16384 and row["action_dim"] == 2
    assert row["gradient_rel_diff"] < 1e-10
    # 15 CG iterations on an ill-conditioned system: rounding, not the algorithm, parts the two at 1e-7–1e-6
    assert row["direction_rel_diff"] < 1e-5 and row["direction_cosine"] == pytest.approx(1.0, abs=1e-10)
    assert row["damped_quadratic_rel_diff"] < 1e-5
    # this TRPO computed in float64: the nearest float64 iterate is its own, and float32 rounding moves it but little
    assert row["nearest_rel_diff"] < 1e-5 and row["nearest_cosine"] == pytest.approx(1.0, abs=1e-10)
    assert 1e-9 < row["float32_rel_diff"] < 1e-2
    steps = row["steps"]
    # ours' length: quadratic KL 0.01·d exactly; TRPO's, measured in G + δI, is less (its share of the damped length)
    assert steps["raw"]["kl"] == pytest.approx(0.02, rel=1e-9)
    assert 0 < steps["trpo"]["kl"] < 0.02 and steps["trpo"]["cosine"] == pytest.approx(1.0, abs=1e-10)
    # both on the same direction: their log σ changes stand in the ratio of their lengths
    ratio = math.sqrt(steps["raw"]["kl"] / steps["trpo"]["kl"])
    assert steps["raw"]["dlog_std"] == pytest.approx(ratio * steps["trpo"]["dlog_std"], rel=1e-5)
    assert steps["trpo-accepted"]["dlog_std"] == pytest.approx(float(np.mean(accepted[-2:])), rel=1e-12)
    assert steps["trpo-accepted"]["kl"] == pytest.approx(0.64 * steps["trpo"]["kl"], rel=1e-9)
    # the recipe's solve in standardised coordinates is another direction, of the same length
    assert steps["recipe"]["kl"] == pytest.approx(0.02, rel=1e-9)
    assert 0.5 < row["recipe_direction_cosine"] < 1 - 1e-6


def test_a_dump_of_another_network_is_refused(tmp_path):
    path = tmp_path / "update-0.npz"
    _trpo_dump(path)
    with np.load(path) as dump:
        arrays = {k: dump[k] for k in dump.files if k != "step:action_net.bias"}
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="dump: its step has parameters"):
        bench_trpo_direction.compare(path)
    with pytest.raises(ValueError, match="unexpected actor parameter 'value_net.weight'"):
        bench_trpo_direction.ours_name("value_net.weight")


def _sb3_gae(rewards, values, starts, last_value, last_done, gamma, lam):
    """sb3's RolloutBuffer.compute_returns_and_advantage for one environment, written out."""
    n, adv, last = len(rewards), np.zeros(len(rewards)), 0.0
    for step in range(n - 1, -1, -1):
        if step == n - 1:
            non_terminal, next_value = 1.0 - float(last_done), last_value
        else:
            non_terminal, next_value = 1.0 - starts[step + 1], values[step + 1]
        delta = rewards[step] + gamma * next_value * non_terminal - values[step]
        last = delta + gamma * lam * non_terminal * last
        adv[step] = last
    return adv


@pytest.mark.parametrize("last_done", [False, True])
def test_ours_gae_on_a_rollout_in_sb3s_layout_is_sb3s(last_done):
    """rollout_advantages: pieces split at the episode starts, each ended at the next start and the last continued
    by V after the rollout (or not, after a last step that ended an episode), against sb3's recursion."""
    rng = np.random.default_rng(2)
    n = 40
    rewards, values = rng.normal(size=n), rng.normal(size=n)
    starts = np.zeros(n)
    starts[[0, 7, 8, 23]] = 1.0  # a one-step episode at 7
    got = bench_trpo_direction.rollout_advantages(rewards, values, starts, 0.7, last_done, 0.99, 0.95)
    np.testing.assert_allclose(got, _sb3_gae(rewards, values, starts, 0.7, last_done, 0.99, 0.95), atol=1e-12)
    starts[0] = 0.0  # the rollout began mid-episode: the same pieces
    np.testing.assert_allclose(bench_trpo_direction.rollout_advantages(rewards, values, starts, 0.7, last_done, 0.99,
                                                                       0.95), got, atol=1e-15)


def test_a_dump_with_its_rollout_reports_ours_advantages_against_trpos(tmp_path):
    path = tmp_path / "update-7.npz"
    _trpo_dump(path)
    rng = np.random.default_rng(5)
    n = 96
    rewards, values, starts = rng.normal(size=n), rng.normal(size=n), (np.arange(n) % 40 == 0).astype(float)
    trpo = _sb3_gae(rewards, values, starts, 0.3, False, 0.99, 0.95)
    with np.load(path) as dump:
        arrays = {k: dump[k] for k in dump.files}
    rollout = dict(rewards=rewards, values=values, episode_starts=starts, last_value=0.3, last_done=False,
                   gamma=0.99, gae_lambda=0.95)
    np.savez(path, **arrays, **rollout, raw_advantages=trpo)
    assert bench_trpo_direction.compare(path)["advantages_rel_diff"] < 1e-12
    np.savez(path, **arrays, **rollout, raw_advantages=trpo + 0.01 * (np.arange(n) == 39))  # one step off
    assert bench_trpo_direction.compare(path)["advantages_rel_diff"] > 1e-3


def _sb3_critic_fit(weights, moments, steps, obs, returns, orders, lr, eps, batch):
    """sb3-contrib TRPO's critic fit written out: a 64-64 tanh network, torch's Adam over its parameters continued
    from (moments, steps), one pass per order over minibatches of ``batch`` rows, F.mse_loss by autograd."""
    net = torch.nn.Sequential(torch.nn.Linear(obs.shape[1], 64), torch.nn.Tanh(), torch.nn.Linear(64, 64),
                              torch.nn.Tanh(), torch.nn.Linear(64, 1)).double()
    params = list(net.parameters())
    sizes = np.cumsum([0] + [p.numel() for p in params])
    optimizer = torch.optim.Adam(params, lr=lr, eps=eps)
    with torch.no_grad():
        for p, lo, hi in zip(params, sizes[:-1], sizes[1:]):
            p.copy_(torch.tensor(weights[lo:hi]).view(p.shape))
            if steps:
                optimizer.state[p] = {"step": torch.tensor(float(steps)),
                                      "exp_avg": torch.tensor(moments[0, lo:hi]).view(p.shape),
                                      "exp_avg_sq": torch.tensor(moments[1, lo:hi]).view(p.shape)}
    x, y = torch.tensor(obs), torch.tensor(returns)
    for order in orders:
        for start in range(0, len(order), batch):
            rows = torch.as_tensor(order[start:start + batch])
            loss = torch.nn.functional.mse_loss(y[rows], net(x[rows]).flatten())
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    flat = np.concatenate([p.detach().numpy().ravel() for p in params])
    state = [optimizer.state[p] for p in params]
    moments = np.stack([np.concatenate([s[k].numpy().ravel() for s in state]) for k in ("exp_avg", "exp_avg_sq")])
    return flat, moments, int(state[0]["step"])


def _with_critic(path, planted=False):
    """Add a critic fit in sb3's layout to the dump at ``path``: a warmed-up Adam (one earlier pass), then three
    passes; ``planted`` swaps two rows of the second pass's order in what the dump says TRPO drew."""
    rng = np.random.default_rng(11)
    with np.load(path) as dump:
        arrays = {k: dump[k] for k in dump.files}
    obs = arrays["observations"]
    n, size = obs.shape[0], obs.shape[1] * 64 + 64 + 64 * 64 + 64 + 64 + 1
    returns = obs @ [1.0, -0.5, 2.0] + np.sin(obs[:, 0]) + 3.0
    start = rng.normal(size=size) * 0.1
    before, adam_before, steps = _sb3_critic_fit(start, np.zeros((2, size)), 0, obs, returns, [rng.permutation(n)],
                                                 1e-3, 1e-5, 16)
    orders = np.stack([rng.permutation(n) for _ in range(3)])
    after, adam_after, steps_after = _sb3_critic_fit(before, adam_before, steps, obs, returns, orders, 1e-3, 1e-5, 16)
    if planted:
        orders[1, [0, 40]] = orders[1, [40, 0]]
    np.savez(path, **arrays, returns=returns, critic_before=before, critic_after=after, adam_before=adam_before,
             adam_after=adam_after, adam_steps_before=steps, adam_steps_after=steps_after, critic_lr=1e-3,
             adam_eps=1e-5, critic_batch_size=16, critic_orders=orders)


def test_ours_critic_fit_from_trpos_start_ends_where_trpos_does(tmp_path):
    path = tmp_path / "update-7.npz"
    _trpo_dump(path)
    _with_critic(path)
    adam = torch.optim.Adam
    row = bench_trpo_direction.compare(path)
    assert torch.optim.Adam is adam  # the dump's ε was given to the fit's Adam alone
    exact, rounded = row["critic_float64"], row["critic_float32"]
    assert exact["adam_steps_equal"] and exact["weights_rel_diff"] < 1e-12 and exact["values_rel_diff"] < 1e-12
    assert exact["adam_first_rel_diff"] < 1e-12
    assert exact["loss_ours"] == pytest.approx(exact["loss_trpo"], rel=1e-9)
    assert 1e-9 < rounded["weights_rel_diff"] < 1e-3 and rounded["values_rel_diff"] < 1e-3


def test_a_critic_fit_in_other_orders_is_told_apart(tmp_path):
    path = tmp_path / "update-7.npz"
    _trpo_dump(path)
    _with_critic(path, planted=True)
    assert bench_trpo_direction.compare(path)["critic_float64"]["weights_rel_diff"] > 1e-4
    with np.load(path) as dump:
        orders = dump["critic_orders"]
    recorded = bench_trpo_direction.RecordedOrders(orders[:1])
    np.testing.assert_array_equal(recorded.permutation(96), orders[0])
    with pytest.raises(ValueError, match="critic_orders: the fit asked for pass 2's order of 96 rows"):
        recorded.permutation(96)
