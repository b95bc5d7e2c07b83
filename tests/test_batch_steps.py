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

pytest.importorskip("torch")

CARTPOLE = dict(env="CartPole-v1", policy="mlp:8,8", seed=4, baseline="value", value_function="mlp:16",
                gae_lambda=0.95, damping=0.1, step="backtracking:0.1", metric_scale="step")


def comparable(history):
    return [{k: v for k, v in h.items() if not k.startswith("wall_time")} for h in history]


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
    from covariant.training import resume

    options = dict(CARTPOLE, batch_steps=200, num_envs=2, iterations=4)
    local = train(**options)

    class Crash(Exception):
        pass

    def crash(state):
        if state.iteration == 1:
            raise Crash

    with pytest.raises(Crash):
        train(**options, out=str(tmp_path / "run"), checkpoint_every=1, callbacks=[crash])
    resumed, _ = resume(tmp_path / "run")
    assert resumed.theta.tobytes() == local.theta.tobytes()
    assert comparable(resumed.history) == comparable(local.history)


def test_ray_workers_give_the_local_numbers_for_a_batch_in_steps():
    ray = pytest.importorskip("ray")
    options = dict(CARTPOLE, batch_steps=200, num_envs=2, iterations=3)
    local = train(**options)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        remote = train(**options, backend="ray", workers=2)
    finally:
        ray.shutdown()
    assert remote.theta.tobytes() == local.theta.tobytes()
    assert comparable(remote.history) == comparable(local.history)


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
