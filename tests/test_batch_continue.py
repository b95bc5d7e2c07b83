"""Batches whose episodes run on into the next (``batch-end continue``, TRPO's and PPO's rollouts): each copy steps one
unbroken stream of episodes, replayed here by hand in a Gymnasium environment from the keyed stream's uniforms; J is
the mean whole return of the episodes that end in a batch; the same seed gives the same run; one-line errors."""

import json

import gymnasium
import numpy as np
import pytest

from covariant.cli import main
from covariant.samplers.streams import StreamKey
from covariant.training import train
from history_records import comparable

pytest.importorskip("torch")

T, S, E = 100, 120, 2
CONTINUE = dict(env="CartPole-v1", policy="mlp:8,8", seed=4, baseline="value", value_function="mlp:16",
                gae_lambda=0.95, damping=0.1, step="backtracking:0.1", metric_scale="step", truncation="bootstrap",
                rollout="gymnasium", horizon=T, batch_steps=S * E, batch_end="continue", num_envs=E)


def _uniforms(k: int) -> np.ndarray:
    """Iteration k's stream as the sampler lays it out: per copy 1 + S·(m + 1) doubles, m = 1 (Discrete)."""
    L = 1 + S * 2
    return np.random.Generator(StreamKey.for_iteration(CONTINUE["seed"], k).bit_generator()).random(E * L) \
        .reshape(E, L)


def test_each_copy_steps_one_unbroken_stream_of_episodes():
    """Three batches at three θ, replayed copy by copy in a fresh CartPole: the reset seeds and action uniforms are
    the stream's, every observation, action and reward is the replay's, an episode that ends closes its piece
    (terminated or not, its final observation the one it led to), the batch's end cuts the running one, and the
    next batch goes on from there; the whole returns of the episodes that ended are the batches'."""
    run = train(**CONTINUE, iterations=0)
    sampler, policy, theta0 = run.parts.source.sampler, run.parts.policy, run.parts.theta0
    features = run.parts.extra["features"]
    thetas = [theta0 + 0.3 * k for k in range(3)]
    batches = [sampler.sample_continuing(policy, thetas[k], S, StreamKey.for_iteration(4, k)) for k in range(3)]
    ended: list[list[tuple[int, int, float]]] = [[] for _ in batches]  # (batch step, copy, whole return)
    cuts = 0
    for e in range(E):
        env = gymnasium.make("CartPole-v1", max_episode_steps=T)
        so_far = 0.0
        for k, continued in enumerate(batches):
            u, b = _uniforms(k)[e], continued.batch
            if k == 0:
                obs, _ = env.reset(seed=int(u[0] * 2.0**53))
            starts = np.cumsum(b.lengths) - b.lengths
            mine = np.flatnonzero((starts >= e * S) & (starts < (e + 1) * S))
            assert b.lengths[mine].sum() == S and b.n_steps == S * E
            for i in mine:
                for j in range(int(b.lengths[i])):
                    at = int(starts[i]) - e * S + j  # the copy's step in this batch
                    row = features(np.asarray(obs, dtype=np.float64)[None])[0]
                    np.testing.assert_array_equal(b.observations[i, j], row)
                    action = policy.actions_from_uniforms(thetas[k], row[None], u[1 + 2 * at:2 + 2 * at][None])[0]
                    assert b.actions[i, j] == action
                    obs, reward, term, trunc, _ = env.step(int(action))
                    assert b.rewards[i, j] == reward
                    so_far += reward
                    last = j == b.lengths[i] - 1
                    if term or trunc:
                        assert last and bool(b.terminated[i]) == term
                        np.testing.assert_array_equal(b.final_observations[i], features(obs[None])[0])
                        ended[k].append((at + 1, e, so_far))
                        so_far = 0.0
                        obs, _ = env.reset(seed=int(u[2 + 2 * at] * 2.0**53))
                    elif last:  # cut by the batch's end: it runs on in the next batch
                        assert at == S - 1 and not b.terminated[i]
                        np.testing.assert_array_equal(b.final_observations[i], features(obs[None])[0])
                        cuts += 1
    assert cuts == E * len(batches)
    for k, continued in enumerate(batches):
        steps, copies, returns = zip(*sorted(ended[k]))  # in the order they ended: by step, then copy
        assert continued.episode_returns.tolist() == list(returns) and ended[k]
        assert continued.episode_steps.tolist() == list(steps) and continued.episode_copies.tolist() == list(copies)
        assert continued.batch.summary["truncated_episodes"] == int((continued.episode_lengths == T).sum())
    assert any((c.episode_returns > c.batch.rewards.sum(axis=1).max()).any() for c in batches[1:])  # spans batches


def test_shares_of_the_copies_merge_into_the_whole_batch():
    """What a Ray worker steps (``share``: a sampler of its own for copies [a, b), reading their blocks of the stream
    from ``first_copy``), merged in copy order, is the batch of one sampler stepping every copy, batch after batch."""
    from covariant.samplers.gym import ContinuedBatch

    run = train(**dict(CONTINUE, num_envs=3, batch_steps=S * 3), iterations=0)
    whole, policy, theta0 = run.parts.source.sampler, run.parts.policy, run.parts.theta0
    shares = [(whole.share(1), 0), (whole.share(2), 1)]
    try:
        for k in range(3):
            theta, key = theta0 + 0.3 * k, StreamKey.for_iteration(4, k)
            want = whole.sample_continuing(policy, theta, S, key)
            got = ContinuedBatch.merge([share.sample_continuing(policy, theta, S, key, first_copy=first)
                                        for share, first in shares])
            for name in ("observations", "actions", "rewards", "lengths", "terminated", "final_observations"):
                assert getattr(got.batch, name).tobytes() == getattr(want.batch, name).tobytes(), name
            assert got.batch.summary == want.batch.summary
            for name in ("episode_returns", "episode_lengths", "episode_steps", "episode_copies"):
                assert getattr(got, name).tobytes() == getattr(want, name).tobytes(), name
            assert sorted(set(got.episode_copies.tolist())) == [0, 1, 2]  # every copy ended an episode
    finally:
        for share, _ in shares:
            share.close()


def test_the_loop_reports_the_whole_returns_and_a_run_repeats_to_the_bit():
    options = dict(CONTINUE, iterations=3)
    runs = [train(**options) for _ in range(2)]
    assert runs[0].theta.tobytes() == runs[1].theta.tobytes()
    assert comparable(runs[0].history) == comparable(runs[1].history)
    reference = train(**CONTINUE, iterations=0).parts  # the same streams at the same θ: the loop's batches
    sampler = reference.source.sampler
    theta = reference.theta0
    for k, h in enumerate(runs[0].history):
        assert h["steps"] == S * E and h["discarded_steps"] == 0
        if k == 0:
            first = sampler.sample_continuing(reference.policy, theta, S, StreamKey.for_iteration(4, 0))
            assert h["J"] == pytest.approx(float(first.episode_returns.mean()), rel=1e-12)
            assert h["complete_episodes"] == first.episode_returns.size
            assert h["mean_length"] == pytest.approx(float(first.episode_lengths.mean()))
    assert runs[0].history[-1]["total_steps"] == 3 * S * E


@pytest.mark.parametrize("extra,message", [
    (["--batch-end", "continue"], "batch-end: continue runs episodes on across batches of a number of steps; give "
     "batch-steps"),
    (["--batch-end", "continue", "--batch-steps", "1200", "--truncation", "end"], "needs truncation 'bootstrap'"),
    (["--batch-end", "continue", "--batch-steps", "1201"], "batch-steps (1201) a multiple of num-envs (2)"),
    (["--batch-end", "continue", "--batch-steps", "600"], "batch-steps / num-envs (300) to reach the horizon (500)"),
    (["--batch-end", "continue", "--batch-steps", "1200", "--metric", "algorithm1"], "metric algorithm1"),
    (["--batch-end", "onward", "--batch-steps", "1200"], "'onward'"),
    (["--batch-continue", "--batch-steps", "1200"], "--batch-continue: replaced by --batch-end continue"),
])
def test_batch_continue_errors(tmp_path, capsys, extra, message):
    base = ["--policy", "mlp:8", "--baseline", "value", "--value-function", "mlp:8", "--truncation", "bootstrap",
            "--num-envs", "2"]
    rc = main(["train", "--env", "CartPole-v1", *base, *extra, "--iterations", "1", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_cli_trains_and_refuses_to_resume(tmp_path, capsys):
    args = ["train", "--env", "CartPole-v1", "--policy", "mlp:8", "--baseline", "value", "--value-function", "mlp:8",
            "--truncation", "bootstrap", "--num-envs", "2", "--batch-steps", "1000", "--batch-end", "continue",
            "--iterations", "2", "--checkpoint-every", "1", "--out", str(tmp_path / "x")]
    assert main(args) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "2 iterations × batches of 1000 steps (episodes run on) (2000 steps)" in out
    rows = [json.loads(line) for line in (tmp_path / "x" / "history.jsonl").read_text().splitlines()]
    assert [r["steps"] for r in rows] == [1000, 1000] and all(r["complete_episodes"] >= 2 for r in rows)
    before = sorted(p.name for p in (tmp_path / "x").rglob("*"))
    rc = main(["train", "--resume", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "resume: the run's episodes ran on across batches" in err and "Traceback" not in err
    assert sorted(p.name for p in (tmp_path / "x").rglob("*")) == before
