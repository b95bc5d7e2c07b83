"""The learned value function (covariant.value; ``--value-function mlp:H1,H2``): PopArt's rescaling and the explained
variance against their definitions, the fit against a known V, the gradient against an explicit sum over the steps
with the V fitted before the batch, reproducibility, checkpoints and the Agent, and one-line errors."""

import numpy as np
import pytest

pytest.importorskip("torch")

from covariant.cli import main  # noqa: E402
from covariant.samplers.streams import StreamKey  # noqa: E402
from covariant.training import train  # noqa: E402
from covariant.value import (NetworkValue, explained_variance, input_rescale, merge_moments,  # noqa: E402
                             parse_value_function, popart_rescale)
from history_records import assert_ray_matches, assert_resume_matches  # noqa: E402

CARTPOLE = dict(env="CartPole-v1", policy="mlp:8,8", horizon=30, episodes=6, num_envs=3, seed=5, baseline="value",
                value_function="mlp:16", damping=0.1, step="backtracking:0.1")


def _observations(seed, N=40, T=25, k=3):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(T // 2, T + 1, N)
    mask = np.arange(T)[None, :] < lengths[:, None]
    return rng.uniform(-1.5, 1.5, (N, T, k)) * mask[:, :, None], mask


def _known_value(obs, mask):
    """A nonlinear V*(o, t) of large scale and offset: what PopArt's normalisation is for."""
    t = np.arange(obs.shape[1])[None, :] / 100.0
    return (1000.0 + 300.0 * np.sin(2.0 * obs[..., 0]) + 100.0 * obs[..., 1] ** 2 - 2000.0 * t) * mask


def test_popart_rescale_keeps_every_prediction():
    rng = np.random.default_rng(0)
    W, b, h = rng.standard_normal((1, 5)), rng.standard_normal(1), rng.standard_normal((20, 5))
    old, new = (3.0, 0.5), (-40.0, 17.0)
    W2, b2 = popart_rescale(W, b, old, new)
    np.testing.assert_allclose(new[0] + new[1] * (h @ W2.T + b2), old[0] + old[1] * (h @ W.T + b), rtol=1e-13)


def test_explained_variance_by_its_definition():
    y = np.array([1.0, 2.0, 4.0, 8.0])
    assert explained_variance(y, y) == 1.0
    assert explained_variance(np.full(4, y.mean()), y) == pytest.approx(0.0, abs=1e-15)
    assert explained_variance(y + 1.0, y) == pytest.approx(1.0)  # a shift is not variance
    assert explained_variance(y[::-1], y) == pytest.approx(1.0 - np.var(y - y[::-1]) / np.var(y))
    assert explained_variance(y, np.ones(4)) is None


def test_the_network_learns_a_known_value_out_of_sample_and_is_reproducible():
    """Fitted 25 times on fresh batches of V*'s values, V explains ≥ 90 % of V*'s variance on a batch it never saw
    (fixed seeds); the same minibatch streams give the same weights to the bit, another stream other weights."""
    value = NetworkValue(3, (32, 32), epochs=10, learning_rate=3e-3, minibatch=64, seed=1)
    for k in range(25):
        obs, mask = _observations(100 + k)
        value.fit(obs, _known_value(obs, mask), mask, np.random.default_rng(k))
    obs, mask = _observations(7)
    V = value.predict(obs, mask)
    assert np.all(V[~mask] == 0.0)
    assert explained_variance(V[mask], _known_value(obs, mask)[mask]) >= 0.9
    twin, other = NetworkValue(3, (32, 32), epochs=10, learning_rate=3e-3, minibatch=64, seed=1), \
        NetworkValue(3, (32, 32), epochs=10, learning_rate=3e-3, minibatch=64, seed=1)
    for k in range(3):
        o, m = _observations(100 + k)
        twin.fit(o, _known_value(o, m), m, np.random.default_rng(k))
        other.fit(o, _known_value(o, m), m, np.random.default_rng(k + 50))
    first = NetworkValue(3, (32, 32), epochs=10, learning_rate=3e-3, minibatch=64, seed=1)
    for k in range(3):
        o, m = _observations(100 + k)
        first.fit(o, _known_value(o, m), m, np.random.default_rng(k))
    assert first.state_arrays()["weights"].tobytes() == twin.state_arrays()["weights"].tobytes()
    assert not np.array_equal(first.state_arrays()["weights"], other.state_arrays()["weights"])


@pytest.mark.parametrize("activation", ["tanh", "relu", "elu"])
def test_the_written_out_loss_gradient_is_autograds(activation):
    import torch
    value = NetworkValue(3, (16, 8), activation=activation, seed=4)
    rng = np.random.default_rng(1)
    x, y = torch.from_numpy(rng.standard_normal((50, 4))), torch.from_numpy(rng.standard_normal(50))
    params = list(value.net.parameters())
    reference = torch.autograd.grad(torch.mean((value.net(x)[:, 0] - y) ** 2), params)
    with torch.no_grad():
        ours = value.loss_gradient(x, y)
    assert [g.shape for g in ours] == [p.shape for p in params]
    for a, b in zip(ours, reference):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-12, atol=1e-14)


def test_state_arrays_round_trip_and_refuse_what_does_not_fit():
    obs, mask = _observations(3)
    value = NetworkValue(3, (8,), seed=2)
    value.fit(obs, _known_value(obs, mask), mask, np.random.default_rng(0))
    fresh = NetworkValue(3, (8,), seed=9)
    fresh.load_state_arrays(value.state_arrays())
    assert fresh.predict(obs, mask).tobytes() == value.predict(obs, mask).tobytes()
    with pytest.raises(ValueError, match="value weights: expected 49 finite values"):
        fresh.load_state_arrays({"weights": np.zeros(3), "normalisation": np.array([0.0, 1.0])})
    with pytest.raises(ValueError, match="value normalisation"):
        fresh.load_state_arrays({"weights": value.state_arrays()["weights"], "normalisation": np.array([0.0, -1.0])})
    with pytest.raises(ValueError, match=r"value-function: V's network takes \(N, T, 3\)"):
        value.predict(obs[:, :, :2], mask)


def test_a_float32_value_fits_as_the_float64_one_does_and_keeps_float64_state():
    """``network-dtype float32``: V starts from the float64 V's weights rounded to float32, predicts as it does to
    float32 rounding, learns the known V as well out of sample, and its state (float64 arrays) round-trips to the bit;
    an unknown dtype is refused by name."""
    import torch
    v64, v32 = NetworkValue(3, (32, 32), seed=1), NetworkValue(3, (32, 32), seed=1, dtype="float32")
    assert all(p.dtype == torch.float32 for p in v32.net.parameters())
    np.testing.assert_array_equal(v32.state_arrays()["weights"],
                                  v64.state_arrays()["weights"].astype(np.float32).astype(np.float64))
    obs, mask = _observations(7)
    np.testing.assert_allclose(v32.predict(obs, mask), v64.predict(obs, mask), atol=1e-5)
    for value in (v64, v32):
        for k in range(25):
            o, m = _observations(100 + k)
            value.fit(o, _known_value(o, m), m, np.random.default_rng(k))
    ev = [explained_variance(v.predict(obs, mask)[mask], _known_value(obs, mask)[mask]) for v in (v64, v32)]
    assert ev[1] >= 0.9 and abs(ev[1] - ev[0]) < 0.02, ev
    state = v32.state_arrays()
    assert state["weights"].dtype == np.float64
    fresh = NetworkValue(3, (32, 32), seed=9, dtype="float32")
    fresh.load_state_arrays(state)
    assert fresh.predict(obs, mask).tobytes() == v32.predict(obs, mask).tobytes()
    assert fresh.state_arrays()["weights"].tobytes() == state["weights"].tobytes()
    with pytest.raises(ValueError, match="network-dtype: must be one of float64, float32, got 'float16'"):
        NetworkValue(3, (8,), dtype="float16")


def test_the_time_input_is_t_over_the_episode_cap():
    """V's prediction at step t is the network's output at [o_t, t/T], by a forward pass of its own at that input;
    a V of another scale differs, and a scale that is not a finite positive number is refused."""
    import torch
    obs, mask = _observations(3)
    value = NetworkValue(3, (8,), seed=2, time_scale=250)
    i, t = 1, 7
    x = torch.tensor([[*obs[i, t], t / 250]], dtype=torch.float64)
    with torch.no_grad():
        expected = value.mu + value.sigma * float(value.net(x)[0, 0])
    assert value.predict(obs, mask)[i, t] == pytest.approx(expected, rel=1e-12)
    other = NetworkValue(3, (8,), seed=2)  # the default t/100
    assert other.predict(obs, mask)[i, t] != pytest.approx(expected, rel=1e-6)
    for bad in (0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="time_scale: must be a finite number > 0"):
            NetworkValue(3, (8,), time_scale=bad)


def test_the_gradient_weights_each_score_by_the_advantage_of_the_V_fitted_before_the_batch():
    """Iteration 0 of a run, by hand: the batch of stream (seed, (0,)), V from the weights before the fit, the
    β-reward-to-go by an explicit loop, A = s − V (λ = 1), and g = (1/N) Σ_i Σ_t ∇log π(a_t|o_t) A_t from the dense
    per-step scores; then the fit has moved V, and the record's explained variance is that of the V used."""
    beta = 0.9
    options = dict(CARTPOLE, beta=beta, gae_lambda=1.0)
    parts = train(**options, iterations=0).parts
    source, policy, theta = parts.source, parts.policy, parts.theta0
    before = {k: v.copy() for k, v in source.reduction.value_function.state_arrays().items()}
    evidence = source.evidence(policy, theta, 0)
    batch = source.sampler.sample(policy, theta, source.episodes, StreamKey.for_iteration(options["seed"], 0))
    assert source.reduction.value_function.time_scale == source.sampler.horizon == 30  # t/T, T the episode cap
    old = NetworkValue(4, (16,), seed=0, time_scale=30)
    old.load_state_arrays(before)
    mask, r = batch.mask, batch.rewards
    V = old.predict(batch.observations, mask)
    s = np.zeros_like(r)
    for i in range(r.shape[0]):
        for t in range(int(batch.lengths[i])):
            s[i, t] = sum(beta ** (u - t) * r[i, u] for u in range(t, int(batch.lengths[i])))
    A = (s - V) * mask
    scores = policy.score(theta, batch.observations, batch.actions)
    np.testing.assert_allclose(evidence.gradient, np.einsum("itn,it->n", scores, A) / r.shape[0], rtol=1e-9,
                               atol=1e-12)
    assert evidence.figures["value_explained_variance"] == pytest.approx(explained_variance(V[mask], s[mask]))
    after = source.reduction.value_function.state_arrays()
    assert not np.array_equal(after["weights"], before["weights"])
    assert after["normalisation"][0] == pytest.approx(s[mask].mean())


def test_same_seed_same_run_and_a_resumed_run_ends_bit_identical(tmp_path):
    options = dict(CARTPOLE, iterations=3, gae_lambda=0.95)
    local = train(**options)
    assert local.theta.tobytes() == train(**options).theta.tobytes()
    assert all(h["value_loss"] is not None and "value_explained_variance" in h for h in local.history)
    out = tmp_path / "run"

    assert_resume_matches(options, local, out)  # the V of iterations 1–2 came from the file


def test_ray_workers_give_the_local_numbers_with_a_learned_value():
    pytest.importorskip("ray")
    options = dict(CARTPOLE, iterations=3)
    local = train(**options)
    assert_ray_matches(options, local)


def test_the_agent_saves_and_loads_the_learned_value(tmp_path):
    from covariant.agent import Agent
    options = {k: v for k, v in CARTPOLE.items() if k not in ("env", "policy", "seed")}
    agent = Agent("CartPole-v1", policy="mlp:8,8", seed=5, **options).learn(total_timesteps=100)
    agent.save(tmp_path / "agent")
    loaded = Agent.load(tmp_path / "agent")
    a, b = agent._parts.source.state_arrays(), loaded._parts.source.state_arrays()
    assert sorted(a) == ["value.normalisation", "value.weights"]
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)
    agent.learn(total_timesteps=100)
    loaded.learn(total_timesteps=100)
    assert agent.theta.tobytes() == loaded.theta.tobytes()


def test_a_learned_value_explains_pendulums_returns_after_a_few_iterations():
    """Pendulum-v1 with a 64-64 V (seed 0, 6 iterations of 10 episodes): the V used at the last iteration, fitted on
    the five batches before it, explains at least half of the λ-returns' variance (it is 0.87 here; a V that did not
    learn would be near 0)."""
    run = train(env="Pendulum-v1", policy="mlp:32,32", episodes=10, num_envs=5, iterations=6, seed=0,
                baseline="value", value_function="mlp:64,64", gae_lambda=0.95, beta=0.99, damping=0.1,
                metric_scale="step", step="backtracking:0.1")
    assert abs(run.history[0]["value_explained_variance"]) < 0.2
    assert run.history[-1]["value_explained_variance"] >= 0.5


@pytest.mark.parametrize("extra,message", [
    (["--value-function", "mlp:8"], "value-function: 'mlp:8' is the model of baseline 'value'; the baseline is 'mean'"),
    (["--baseline", "value", "--value-function", "mlp:0"], "value-function: expected mlp:H1,H2,..."),
    (["--baseline", "value", "--value-function", "tree"], "value-function: unknown 'tree'"),
    (["--baseline", "value", "--value-function", "mlp:8", "--value-lr", "0"], "value-lr"),
    # a network-V option with no network V is refused by name, not ignored
    (["--baseline", "value", "--value-lr", "3e-4"],
     "value-lr: sets the network V of value-function mlp:…, and value-function is 'linear'"),
    (["--value-targets", "raw"], "value-targets: sets the network V of value-function mlp:…"),
    (["--baseline", "value", "--value-adam", "keep"], "value-adam: sets the network V"),
    (["--baseline", "value", "--value-epochs", "3"], "value-epochs: sets the network V"),
    (["--value-minibatch", "64"], "value-minibatch: sets the network V"),
    (["--baseline", "value", "--value-inputs", "normalised"], "value-inputs: sets the network V"),
    (["--baseline", "value", "--value-function", "mlp:8", "--value-inputs", "whitened"], "value-inputs"),
])
def test_cli_errors(tmp_path, capsys, extra, message):
    rc = main(["train", "--env", "CartPole-v1", *extra, "--iterations", "1", "--episodes", "2",
               "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_network_value_settings_at_their_defaults_pass_with_a_linear_v(tmp_path):
    """A run's saved settings carry every option, the network V's at their defaults among them: with a linear V
    they are accepted back (only a value away from the default is refused)."""
    rc = main(["train", "--env", "CartPole-v1", "--baseline", "value", "--value-lr", "1e-3", "--value-adam", "reset",
               "--iterations", "1", "--episodes", "2", "--out", str(tmp_path / "x")])
    assert rc == 0
    rc = main(["train", "--config", str(tmp_path / "x" / "config.toml"), "--out", str(tmp_path / "y")])
    assert rc == 0


def test_parse_value_function():
    assert parse_value_function("linear") == ("linear", ())
    assert parse_value_function("mlp:64,32") == ("mlp", (64, 32))
    for bad, message in [("mlp:64,x", "expected mlp:H1,H2"), ("mlp:0", "expected mlp:H1,H2"), ("mlp", "expected"),
                         ("linear:3", "unknown 'linear:3'"), ("cnn:3", "unknown 'cnn:3' \\(choose linear")]:
        with pytest.raises(ValueError, match=f"^value-function: {message}"):
            parse_value_function(bad)
    # the policy's spec is read by the same grammar, its errors naming its own option
    from covariant.policies.neural import parse_policy_spec
    assert parse_policy_spec("mlp:64,32") == ("mlp", (64, 32))
    with pytest.raises(ValueError, match="^policy: unknown 'cnn:3' for an environment"):
        parse_policy_spec("cnn:3")


# ---- TRPO's critic: raw targets and one Adam for the run ------------------------------------------------------------

def _fit_by_hand(value, batches, seeds):
    """An independent fit of ``value``'s network to raw targets: one torch Adam over the flat weights for all the
    batches, each step on the mean squared error of a minibatch (autograd), the orders drawn as the fit draws them."""
    import torch

    params = list(value.net.parameters())
    flat = torch.cat([p.detach().reshape(-1) for p in params]).clone().requires_grad_(True)
    optimizer = torch.optim.Adam([flat], lr=value.learning_rate)
    sizes = [p.numel() for p in params]

    def forward(x):
        named = {name: piece.view(p.shape) for (name, p), piece in
                 zip(value.net.named_parameters(), torch.split(flat, sizes))}
        return torch.func.functional_call(value.net, named, (x,))[:, 0]

    for (obs, targets, mask), seed in zip(batches, seeds):
        rng = np.random.default_rng(seed)
        x = torch.from_numpy(value._inputs(obs, mask))
        y = torch.from_numpy(targets[mask])
        for _ in range(value.epochs):
            order = torch.from_numpy(rng.permutation(y.numel()))
            xs, ys = x[order], y[order]
            for start in range(0, y.numel(), value.minibatch):
                optimizer.zero_grad()
                loss = ((forward(xs[start:start + value.minibatch]) - ys[start:start + value.minibatch]) ** 2).mean()
                loss.backward()
                optimizer.step()
    return flat.detach().numpy()


def _raw_batches(n):
    out = []
    for k in range(n):
        obs, mask = _observations(300 + k, N=12)
        out.append((obs, _known_value(obs, mask) / 1000.0, mask))
    return out


def test_keep_is_one_adam_over_every_fit_and_raw_fits_the_targets_as_they_are():
    """Three fits with ``targets = raw`` and ``adam = keep`` give the weights of one Adam stepped through all their
    minibatches (autograd, built here), to rounding; (μ, σ) stay (0, 1). With ``adam = reset`` the later fits
    differ from it: each restarts Adam's moments."""
    batches, seeds = _raw_batches(3), (11, 12, 13)
    kept = NetworkValue(3, (16,), epochs=2, learning_rate=1e-2, minibatch=32, seed=3, targets="raw", adam="keep")
    reset = NetworkValue(3, (16,), epochs=2, learning_rate=1e-2, minibatch=32, seed=3, targets="raw")
    expected = _fit_by_hand(NetworkValue(3, (16,), epochs=2, learning_rate=1e-2, minibatch=32, seed=3), batches, seeds)
    for (obs, targets, mask), seed in zip(batches, seeds):
        for value in (kept, reset):
            value.fit(obs, targets, mask, np.random.default_rng(seed))
    assert (kept.mu, kept.sigma) == (0.0, 1.0)
    np.testing.assert_allclose(kept.state_arrays()["weights"], expected, rtol=1e-9, atol=1e-12)
    assert np.abs(reset.state_arrays()["weights"] - expected).max() > 1e-4
    minibatches = sum(2 * -(-int(mask.sum()) // 32) for _, _, mask in batches)  # 2 passes of ⌈n/32⌉ each
    assert kept.state_arrays()["adam_steps"][0] == minibatches


def test_kept_moments_round_trip_through_the_state_arrays_and_refuse_what_does_not_fit():
    batches = _raw_batches(2)
    make = lambda: NetworkValue(3, (16,), epochs=2, learning_rate=1e-2, minibatch=32, seed=3, adam="keep")  # noqa: E731
    whole, first = make(), make()
    assert set(whole.state_arrays()) == {"weights", "normalisation", "adam_moments", "adam_steps"}
    for value in (whole, first):
        value.fit(*batches[0], rng=np.random.default_rng(1))
    second = make()
    second.load_state_arrays(first.state_arrays())
    for value in (whole, second):
        value.fit(*batches[1], rng=np.random.default_rng(2))
    assert whole.state_arrays()["weights"].tobytes() == second.state_arrays()["weights"].tobytes()
    state = whole.state_arrays()
    for name, bad, message in (("adam_moments", state["adam_moments"][:, :3], "adam_moments"),
                               ("adam_steps", np.array([1.5]), "adam_steps"),
                               ("adam_moments", -np.abs(state["adam_moments"]) - 1, "adam_moments")):
        with pytest.raises(ValueError, match=message):
            make().load_state_arrays({**state, name: bad})
    with pytest.raises(ValueError, match="adam_moments"):
        make().load_state_arrays({k: v for k, v in state.items() if not k.startswith("adam")})
    for option, message in (({"targets": "scaled"}, "value-targets"), ({"adam": "always"}, "value-adam")):
        with pytest.raises(ValueError, match=message):
            NetworkValue(3, (16,), **option)


def test_a_run_with_trpos_critic_resumes_bit_identical(tmp_path):
    options = dict(CARTPOLE, iterations=3, gae_lambda=0.95, value_targets="raw", value_adam="keep")
    local = train(**options)
    assert not np.array_equal(local.theta, train(**dict(CARTPOLE, iterations=3, gae_lambda=0.95)).theta)
    out = tmp_path / "run"

    assert_resume_matches(options, local, out)


# --- value-inputs normalised --------------------------------------------------------------------------------------

def test_merged_moments_are_the_moments_of_all_the_rows():
    """Batch by batch (Chan et al.'s pairwise update) the count, mean and variance of every row so far, as numpy
    computes them on the rows together; an empty batch changes nothing."""
    rng = np.random.default_rng(0)
    batches = [rng.normal(5.0, 3.0, (n, 4)) * [1.0, 100.0, 1e-3, 1.0] for n in (7, 1, 300, 0, 42)]
    state = (0, np.zeros(4), np.zeros(4))
    for rows in batches:
        state = merge_moments(*state, rows)
    everything = np.concatenate(batches)
    assert state[0] == everything.shape[0]
    np.testing.assert_allclose(state[1], everything.mean(axis=0), rtol=1e-13)
    np.testing.assert_allclose(state[2] / state[0], everything.var(axis=0), rtol=1e-11)


def test_input_rescale_keeps_the_first_layers_output_and_leaves_the_time_column():
    rng = np.random.default_rng(1)
    W, b = rng.standard_normal((6, 4)), rng.standard_normal(6)  # 3 observation entries and t/T
    old = (rng.standard_normal(3), rng.uniform(0.5, 2.0, 3))
    new = (rng.standard_normal(3) * 10, rng.uniform(5.0, 50.0, 3))
    x, t = rng.standard_normal((20, 3)) * 30, rng.uniform(0, 1, (20, 1))
    W2, b2 = input_rescale(W, b, old, new)
    before = np.hstack([(x - old[0]) / old[1], t]) @ W.T + b
    after = np.hstack([(x - new[0]) / new[1], t]) @ W2.T + b2
    np.testing.assert_allclose(after, before, rtol=1e-12, atol=1e-10)
    np.testing.assert_array_equal(W2[:, 3], W[:, 3])


def _scaled(obs, mask, scale, shift):
    return (obs * scale + shift) * mask[:, :, None]


def test_normalised_inputs_make_the_fit_invariant_to_an_affine_change_of_the_observations():
    """With ``inputs = "normalised"`` V fitted on the observations and on the same observations scaled entry by entry
    (by 1e-2 to 1e3) and shifted predicts the same values (the networks see the same standardised inputs, to
    rounding and the variance floor 1e-8); with raw inputs it does not. The known V is learned as well as with raw unit-scale inputs."""
    scale, shift = np.array([1e3, 1e-2, 20.0]), np.array([-50.0, 0.01, 7.0])
    make = lambda inputs: NetworkValue(3, (32, 32), epochs=10, learning_rate=3e-3, minibatch=64, seed=1,  # noqa: E731
                                       inputs=inputs)
    plain, moved, raw_moved = make("normalised"), make("normalised"), make("raw")
    for k in range(12):
        obs, mask = _observations(100 + k)
        target = _known_value(obs, mask)
        plain.fit(obs, target, mask, np.random.default_rng(k))
        moved.fit(_scaled(obs, mask, scale, shift), target, mask, np.random.default_rng(k))
        raw_moved.fit(_scaled(obs, mask, scale, shift), target, mask, np.random.default_rng(k))
    obs, mask = _observations(7)
    V, V_moved = plain.predict(obs, mask), moved.predict(_scaled(obs, mask, scale, shift), mask)
    np.testing.assert_allclose(V_moved, V, rtol=1e-3)
    assert explained_variance(V[mask], _known_value(obs, mask)[mask]) >= 0.8
    V_raw = raw_moved.predict(_scaled(obs, mask, scale, shift), mask)
    assert explained_variance(V_raw[mask], _known_value(obs, mask)[mask]) < \
        explained_variance(V_moved[mask], _known_value(obs, mask)[mask]) - 0.1


def test_the_input_moments_update_keeps_v_and_round_trips_through_the_state_arrays():
    """A fit of no epochs after the first changes only the input moments and (μ, σ): V's predictions stay as they
    were (the first layer rescaled with the moments, PopArt's last one with μ, σ); the state arrays carry the
    moments, a fresh V loaded from them predicts the same to the bit, and malformed moments are refused by name."""
    obs, mask = _observations(3)
    value = NetworkValue(3, (8,), seed=2, inputs="normalised", time_scale=25.0)
    value.fit(obs, _known_value(obs, mask), mask, np.random.default_rng(0))
    later = _scaled(*_observations(4), np.array([3.0, 0.5, 2.0]), np.array([1.0, -1.0, 0.0]))
    _, later_mask = _observations(4)
    before = value.predict(obs, mask)
    value.epochs = 0
    value.fit(later, 5.0 * _known_value(later, later_mask), later_mask, np.random.default_rng(1))
    assert value.state_arrays()["input_moments"][0] == mask.sum() + later_mask.sum()
    np.testing.assert_allclose(value.predict(obs, mask), before, rtol=1e-10, atol=1e-8)
    fresh = NetworkValue(3, (8,), seed=9, inputs="normalised", time_scale=25.0)
    fresh.load_state_arrays(value.state_arrays())
    assert fresh.predict(obs, mask).tobytes() == value.predict(obs, mask).tobytes()
    state = value.state_arrays()
    for bad in (state["input_moments"][:4], np.r_[1.5, state["input_moments"][1:]],
                np.r_[state["input_moments"][:4], -np.ones(3)]):
        with pytest.raises(ValueError, match="value input_moments"):
            fresh.load_state_arrays({**state, "input_moments": bad})
    assert set(NetworkValue(3, (8,)).state_arrays()) == {"weights", "normalisation"}  # raw: no moments kept
    with pytest.raises(ValueError, match="value-inputs: must be one of raw, normalised"):
        NetworkValue(3, (8,), inputs="whitened")


def test_a_run_with_normalised_value_inputs_resumes_bit_identical(tmp_path):
    options = dict(CARTPOLE, iterations=3, gae_lambda=0.95, value_inputs="normalised")
    local = train(**options)
    assert not np.array_equal(local.theta, train(**dict(CARTPOLE, iterations=3, gae_lambda=0.95)).theta)
    out = tmp_path / "run"

    assert_resume_matches(options, local, out)
