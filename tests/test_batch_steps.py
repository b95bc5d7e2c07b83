"""A batch measured in env-steps (``batch-steps``) and centred advantages (``centre-advantages``): the batch is the
shortest prefix of the keyed episodes with enough steps, the same for any number of copies and on Ray workers, its
discarded steps counted; the centred gradient against the explicit sum over the steps; one-line errors."""

import json

import numpy as np
import pytest

from covariant.cli import main
from covariant.loop import steps_prefix
from covariant.samplers.streams import StreamKey
from covariant.training import train
from history_records import assert_ray_matches, assert_resume_matches, comparable

pytest.importorskip("torch")

CARTPOLE = dict(env="CartPole-v1", policy="mlp:8,8", seed=4, baseline="value", value_function="mlp:16",
                gae_lambda=0.95, damping=0.1, step="backtracking:0.1", metric_scale="step")


def test_steps_prefix_is_the_fewest_paths_in_order():
    lengths = np.array([5, 3, 9, 1, 4])
    assert steps_prefix(lengths, 8) == 2  # 5 + 3 reaches 8
    assert steps_prefix(lengths, 9) == 3
    assert steps_prefix(lengths, 18) == 4
    assert steps_prefix(lengths, 23) is None  # 22 steps are not enough yet
    assert steps_prefix(lengths, 2) == 2  # at least two paths even when the first has enough steps
    assert steps_prefix(lengths[:1], 2) is None
    assert steps_prefix(np.zeros(0, dtype=np.int64), 1) is None


@pytest.mark.parametrize("num_envs", [1, 3])
def test_the_batch_is_the_prefix_of_the_keyed_episodes_with_enough_steps(num_envs):
    """Iteration 0 by hand: 60 episodes of the stream (seed, (0,)) sampled at once; the batch is their shortest
    prefix with ≥ 150 steps, whatever the copies, and the loop counts the steps sampled beyond it."""
    options = dict(CARTPOLE, batch_steps=150, num_envs=num_envs)
    run = train(**options, iterations=0)
    source, policy, theta = run.parts.source, run.parts.policy, run.parts.theta0
    evidence = source.evidence(policy, theta, 0)
    many = source.sampler.sample(policy, theta, 60, StreamKey.for_iteration(options["seed"], 0))
    cumulative = np.cumsum(many.lengths)
    keep = int(np.argmax(cumulative >= 150)) + 1
    assert evidence.n_paths == keep and evidence.n_steps == cumulative[keep - 1]
    assert evidence.figures["discarded_steps"] == evidence.discarded_steps >= 0
    expect = train(**{**CARTPOLE, "episodes": keep, "num_envs": num_envs}, iterations=0).parts
    fixed = expect.source.evidence(expect.policy, expect.theta0, 0)
    np.testing.assert_array_equal(evidence.gradient, fixed.gradient)  # the same paths, the same estimate


def test_a_run_is_the_same_for_any_number_of_copies_and_counts_every_sampled_step():
    runs = [train(**CARTPOLE, batch_steps=200, num_envs=n, iterations=4) for n in (1, 4)]
    assert runs[0].theta.tobytes() == runs[1].theta.tobytes()
    assert comparable(runs[0].history) == comparable(runs[1].history)
    history = runs[0].history
    assert all(h["steps"] >= 200 and h["episodes"] >= 2 for h in history)
    assert history[-1]["total_steps"] == sum(h["steps"] + h["discarded_steps"] for h in history)


def test_a_resumed_run_ends_bit_identical(tmp_path):
    """The pieces' sizes, and so the discarded steps, depend on the iteration's own paths: a resumed run has the
    same batches, the same counts and the same numbers."""
    options = dict(CARTPOLE, batch_steps=200, num_envs=2, iterations=4)
    local = train(**options)

    assert_resume_matches(options, local, tmp_path / "run")


def test_ray_workers_give_the_local_numbers_for_a_batch_in_steps():
    pytest.importorskip("ray")
    options = dict(CARTPOLE, batch_steps=200, num_envs=2, iterations=3)
    local = train(**options)
    assert_ray_matches(options, local)


def test_centred_advantages_by_hand():
    """g = (1/N) Σ_i Σ_t ∇log π(a_t|o_t) (A_t − Ā), Ā the mean advantage over the visited steps, from the dense
    per-step scores; V and its targets (V + A) are those of the uncentred estimate."""
    from covariant.estimators import estimate

    parts = train(**CARTPOLE, episodes=6, num_envs=3, iterations=0).parts
    policy, theta, source = parts.policy, parts.theta0, parts.source
    batch = source.sampler.sample(policy, theta, 6, StreamKey.for_iteration(4, 0))
    centred_parts = train(**CARTPOLE, episodes=6, num_envs=3, iterations=0, centre_advantages=True).parts
    plain, centred = (estimate(policy, theta, batch, p.source.reduction) for p in (parts, centred_parts))
    mask = batch.mask
    A = plain.step_weights
    assert abs(A[mask].mean()) > 1e-3  # the untrained V leaves a mean to remove
    expected = (A - A[mask].mean()) * mask
    np.testing.assert_allclose(centred.step_weights, expected, rtol=1e-12, atol=1e-12)
    scores = policy.score(theta, batch.observations, batch.actions)
    np.testing.assert_allclose(centred.gradient.gradient, np.einsum("itn,it->n", scores, expected) / 6,
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(centred.values, plain.values)
    np.testing.assert_array_equal(centred.value_targets, plain.value_targets)
    np.testing.assert_allclose(plain.value_targets, plain.values + A, rtol=0, atol=0)


@pytest.mark.parametrize("extra,message", [
    (["--centre-advantages"], "centre_advantages: centres the advantages of the learned V; needs baseline 'value'"),
    (["--batch-steps", "1"], "batch-steps"),
    (["--batch-steps", "100", "--gather", "statistics"], "gather: a batch measured in steps (batch-steps) keeps"),
])
def test_cli_errors(tmp_path, capsys, extra, message):
    rc = main(["train", "--env", "CartPole-v1", *extra, "--iterations", "1", "--episodes", "2",
               "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_model_problems_have_no_batch_steps(tmp_path, capsys):
    rc = main(["train", "two-state", "--batch-steps", "100", "--iterations", "1", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "batch-steps" in err and len(err.strip().splitlines()) == 1


def test_cli_summary_names_the_batch_in_steps(tmp_path, capsys):
    """The closing line says what a batch was: ``batches of ≥ N steps``, not the unused episode count."""
    rc = main(["train", "--env", "CartPole-v1", "--batch-steps", "60", "--iterations", "2", "--out",
               str(tmp_path / "x")])
    out = capsys.readouterr().out
    assert rc == 0 and "2 iterations × batches of ≥ 60 steps" in out and "episodes (" not in out
    steps = [json.loads(line)["steps"] for line in (tmp_path / "x" / "history.jsonl").read_text().splitlines()]
    assert len(steps) == 2 and min(steps) >= 60


def test_cli_says_why_steps_were_refused(tmp_path, capsys):
    """A CG limit below what the solve needs refuses every step (an unconverged solve is not applied): the closing
    lines say so, with the reason and the options that give the solver room."""
    rc = main(["train", "--env", "CartPole-v1", "--policy", "mlp:8", "--episodes", "2", "--iterations", "2",
               "--solver", "cg", "--max-iter", "1", "--out", str(tmp_path / "x")])
    out = " ".join(capsys.readouterr().out.split())
    assert rc == 0 and "0 steps accepted" in out
    assert "2 of 2 steps refused: solver cg: CG did not converge in 1 iterations" in out and "--max-iter" in out
    rc = main(["train", "--env", "CartPole-v1", "--policy", "mlp:8", "--episodes", "2", "--iterations", "2",
               "--out", str(tmp_path / "y")])
    assert rc == 0 and "refused" not in capsys.readouterr().out


# ---- batch-end cut: exactly batch-steps env-steps, the last episode cut (TRPO's fixed rollouts) ---------------------

CUT = dict(CARTPOLE, truncation="bootstrap", rollout="gymnasium", batch_end="cut", horizon=100)


def test_first_steps_cuts_the_path_that_reaches_the_count():
    """By hand on a batch of three paths (lengths 3, 4, 2): the first 5 steps are path 0 whole and path 1's first
    2, which is not terminated and ends at its observation 2 (the one its step 1 led to); padding is zero."""
    from covariant.batch import StepBatch

    obs = np.arange(3 * 4 * 2, dtype=float).reshape(3, 4, 2) + 1.0
    lengths = np.array([3, 4, 2])
    mask = np.arange(4)[None, :] < lengths[:, None]
    obs[~mask] = 0.0
    batch = StepBatch(observations=obs, actions=np.ones((3, 4, 1)) * mask[..., None], rewards=mask * 1.0,
                      lengths=lengths, terminated=np.array([True, True, False]),
                      final_observations=np.full((3, 2), -1.0))
    cut = batch.first_steps(5)
    assert cut.n_steps == 5 and cut.lengths.tolist() == [3, 2] and cut.terminated.tolist() == [True, False]
    np.testing.assert_array_equal(cut.final_observations, [[-1.0, -1.0], obs[1, 2]])
    np.testing.assert_array_equal(cut.observations[1, :2], obs[1, :2])
    assert cut.horizon == 3 and not cut.observations[1, 2:].any() and not cut.rewards[1, 2:].any()
    exact = batch.first_steps(7)  # path 1 ends exactly at the count: whole, still terminated
    assert exact.lengths.tolist() == [3, 4] and exact.terminated.tolist() == [True, True]
    np.testing.assert_array_equal(exact.final_observations, [[-1.0, -1.0], [-1.0, -1.0]])
    for bad in (0, 10):
        with pytest.raises(ValueError, match="n_steps"):
            batch.first_steps(bad)


def test_a_path_stopped_at_max_length_is_the_first_steps_of_the_whole_one():
    """The sampler's ``max_length`` keeps each episode's first steps: the same observations, actions and rewards as
    the whole episode's, not terminated, ending at the observation after its last step; the compiled CartPole
    rollout gives the same through its parent."""
    from covariant.samplers.cartpole import CartPoleSampler

    run = train(**{**CUT, "batch_steps": 600}, iterations=0)
    sampler, policy, theta = run.parts.source.sampler, run.parts.policy, run.parts.theta0
    key = StreamKey.for_iteration(4, 0)
    whole = sampler.sample(policy, theta, 6, key)
    stopped = sampler.sample(policy, theta, 6, key, max_length=9)
    assert np.all(stopped.lengths == np.minimum(whole.lengths, 9))
    long = whole.lengths > 9
    assert long.any() and not stopped.terminated[long].any()
    np.testing.assert_array_equal(stopped.final_observations[long], whole.observations[long, 9])
    np.testing.assert_array_equal(stopped.observations, whole.observations[:, :9])
    np.testing.assert_array_equal(stopped.rewards, whole.rewards[:, :9])
    linear = train(env="CartPole-v1", seed=4, iterations=0).parts
    compiled = linear.source.sampler
    assert isinstance(compiled, CartPoleSampler) and compiled.compiled_for(linear.policy)
    full = compiled.sample(linear.policy, linear.theta0 + 0.1, 5, key)
    short = compiled.sample(linear.policy, linear.theta0 + 0.1, 5, key, max_length=7)
    assert np.all(short.lengths == np.minimum(full.lengths, 7))
    np.testing.assert_array_equal(short.actions, full.actions[:, :7])


@pytest.mark.parametrize("num_envs", [1, 3])
def test_a_cut_batch_is_the_first_steps_of_the_keyed_episodes(num_envs):
    """Iteration 0 by hand: 60 episodes of the stream sampled at once and cut to their first 300 steps give the
    batch's gradient, whatever the copies; J is the mean return of its whole episodes; no step is discarded."""
    from covariant.estimators import estimate

    options = dict(CUT, batch_steps=300, num_envs=num_envs)
    run = train(**options, iterations=0)
    source, policy, theta = run.parts.source, run.parts.policy, run.parts.theta0
    many = source.sampler.sample(policy, theta, 60, StreamKey.for_iteration(options["seed"], 0))
    expected = many.first_steps(300)
    est = estimate(policy, theta, expected, source.reduction)  # with V as it is before the batch's fit
    evidence = source.evidence(policy, theta, 0)
    assert evidence.n_steps == 300 and evidence.n_paths == expected.n_paths
    assert expected.lengths[-1] < many.lengths[expected.n_paths - 1]  # this seed's batch does cut a path
    assert evidence.figures["complete_episodes"] == expected.n_paths - 1 and evidence.discarded_steps == 0
    np.testing.assert_array_equal(evidence.gradient, est.gradient.gradient)
    assert evidence.J == pytest.approx(float(many.returns()[:expected.n_paths - 1].mean()), rel=1e-12)


def test_the_cut_path_continues_by_v_at_the_observation_it_is_cut_at():
    """The cut path's last λ-return target is r + β·V(o_cut) where the same path ended there would give r alone: the
    difference is β·V at its final observation, whatever λ."""
    from dataclasses import replace

    from covariant.estimators import estimate

    run = train(**{**CUT, "batch_steps": 300, "beta": 0.99}, iterations=0)
    source, policy, theta = run.parts.source, run.parts.policy, run.parts.theta0
    batch = source.sampler.sample(policy, theta, 60, StreamKey.for_iteration(4, 0)).first_steps(300)
    last, kept = batch.n_paths - 1, int(batch.lengths[-1])
    ended = replace(batch, terminated=np.concatenate([batch.terminated[:-1], [True]]))
    cut_est, ended_est = (estimate(policy, theta, b, source.reduction) for b in (batch, ended))
    V = source.reduction.value_function
    v_cut = float(V.predict_rows(batch.final_observations[-1:], batch.lengths[-1:])[0])
    difference = cut_est.value_targets[last, kept - 1] - ended_est.value_targets[last, kept - 1]
    assert abs(v_cut) > 1e-6 and difference == pytest.approx(0.99 * v_cut, rel=1e-9)


def test_a_cut_run_is_the_same_for_any_number_of_copies_resumed_and_on_ray(tmp_path):
    options = dict(CUT, batch_steps=250, iterations=4)
    runs = [train(**options, num_envs=n) for n in (1, 4)]
    assert runs[0].theta.tobytes() == runs[1].theta.tobytes()
    assert comparable(runs[0].history) == comparable(runs[1].history)
    history = runs[0].history
    assert all(h["steps"] == 250 for h in history)
    assert history[-1]["total_steps"] == sum(h["steps"] + h["discarded_steps"] for h in history)

    assert_resume_matches(dict(options, num_envs=2), runs[0], tmp_path / "run")
    assert_ray_matches(dict(options, num_envs=2), runs[0])


@pytest.mark.parametrize("extra,message", [
    (["--batch-end", "cut"], "batch-end: cut ends a batch measured in steps; give batch-steps"),
    (["--batch-end", "cut", "--batch-steps", "800", "--baseline", "value", "--value-function", "mlp:8"],
     "batch-end: cut continues the cut path by V at the observation it is cut at; needs truncation 'bootstrap'"),
    (["--batch-end", "cut", "--batch-steps", "500", "--baseline", "value", "--value-function", "mlp:8",
      "--truncation", "bootstrap", "--rollout", "gymnasium"],
     "batch-end: cut needs batch-steps (500) above the horizon (500)"),
])
def test_batch_cut_errors(tmp_path, capsys, extra, message):
    rc = main(["train", "--env", "CartPole-v1", *extra, "--iterations", "1", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_cli_summary_names_the_cut_batch(tmp_path, capsys):
    rc = main(["train", "--env", "CartPole-v1", "--policy", "mlp:8", "--baseline", "value", "--value-function",
               "mlp:8", "--truncation", "bootstrap", "--rollout", "gymnasium", "--batch-steps", "600", "--batch-end",
               "cut",
               "--iterations", "2", "--out", str(tmp_path / "x")])
    out = " ".join(capsys.readouterr().out.split())
    assert rc == 0 and "2 iterations × batches of 600 steps (the last episode cut) (1200 steps)" in out
    rows = [json.loads(line) for line in (tmp_path / "x" / "history.jsonl").read_text().splitlines()]
    assert [r["steps"] for r in rows] == [600, 600] and all(r["complete_episodes"] < r["episodes"] for r in rows)


def test_a_checkpoint_with_the_old_batch_cut_switch_resumes_as_batch_end_cut(tmp_path):
    """A checkpoint written before batch-end replaced batch-cut and batch-continue (0.1.0's settings: the two
    switches, no batch-end) is read as batch-end cut and resumes to the unbroken run, bit for bit; a config file
    that names a switch is refused with its replacement, and a manifest with both switches on by name."""
    from covariant.checkpoint import MANIFEST, _manifest_digest, checkpoint_dir, load_checkpoint
    from covariant.config import renamed_settings, resolve
    from covariant.training import resume
    from history_records import Crash, crash_at

    options = dict(CUT, batch_steps=160, iterations=3)
    reference = train(**options)
    out = tmp_path / "run"
    with pytest.raises(Crash):
        train(**options, out=str(out), checkpoint_every=1, callbacks=[crash_at(1)])
    path = checkpoint_dir(out) / MANIFEST
    manifest = json.loads(path.read_text())
    settings = manifest["settings"]
    assert settings.pop("batch-end") == "cut"
    manifest["settings"] = dict(settings, **{"batch-cut": True, "batch-continue": False})
    manifest["manifest_sha256"] = _manifest_digest(manifest)
    path.write_text(json.dumps(manifest))
    assert load_checkpoint(out).settings["batch-end"] == "cut"
    resumed, _ = resume(out)
    assert resumed.theta.tobytes() == reference.theta.tobytes()
    assert comparable(resumed.history) == comparable(reference.history)
    with pytest.raises(ValueError, match=r"config: 'batch-cut' was replaced by batch-end = \"cut\""):
        resolve("env", {"batch-cut": True}, {})
    with pytest.raises(ValueError, match="batch-continue: set beside batch-end = 'cut'"):
        renamed_settings({"batch-cut": True, "batch-continue": True})
    assert renamed_settings({"batch-cut": False, "batch-continue": False, "seed": 1}) == {"seed": 1}
