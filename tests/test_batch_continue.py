"""Batches whose episodes run on into the next (``batch-end continue``, TRPO's and PPO's rollouts): each copy steps one
unbroken stream of episodes, replayed here by hand in a Gymnasium environment from the keyed stream's uniforms; J is
the mean whole return of the episodes that end in a batch; the same seed gives the same run; one-line errors."""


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


def test_a_resumed_mujoco_run_steps_the_carried_episodes_on(tmp_path):
    """The same for a Gaussian network on Swimmer-v5, whose episodes are carried as MuJoCo states."""
    pytest.importorskip("mujoco")
    from history_records import assert_resume_matches
    options = dict(CONTINUE, env="Swimmer-v5", horizon=60, batch_steps=240, iterations=3)
    assert_resume_matches(options, train(**options), tmp_path / "run")


def test_evaluations_do_not_touch_the_carried_episodes():
    """Evaluations play on copies of their own: a continuing run that evaluates after every iteration trains as the
    one that never evaluates, to the bit (played on the batches' copies, they reset the episodes carried on), and
    its evaluations are those of a run without continuing batches (keyed episodes)."""
    options = dict(CONTINUE, iterations=3)
    plain = train(**options)
    evaluated = train(**options, eval_episodes=3, eval_every=1)
    drop = ("eval_return", "eval_stderr", "eval_seconds")
    assert comparable([{k: v for k, v in r.items() if k not in drop} for r in evaluated.history]) == \
        comparable(plain.history)
    assert evaluated.theta.tobytes() == plain.theta.tobytes()
    assert all(r["eval_return"] is not None for r in evaluated.history)


def test_a_resumed_run_steps_the_carried_episodes_on(tmp_path):
    """Crashed after iteration 1 and resumed from its checkpoint, a continuing run is the unbroken one: θ and every
    record to the bit (the third batch steps on the episodes the second cut)."""
    from history_records import assert_resume_matches
    options = dict(CONTINUE, iterations=3)
    assert_resume_matches(options, train(**options), tmp_path / "run")


def test_a_checkpoint_without_the_running_episodes_is_refused(tmp_path, capsys, monkeypatch):
    """A continuing run's checkpoint as they were written before its episodes were saved (2026-12-25, here by a
    source that leaves them out): refused in one line, exit 2, the folder untouched."""
    from covariant.loop import CONTINUING, SampledSource
    saving = SampledSource.state_arrays
    monkeypatch.setattr(SampledSource, "state_arrays",
                        lambda self: {k: v for k, v in saving(self).items() if not k.startswith(CONTINUING)})
    args = ["train", "--env", "CartPole-v1", "--policy", "mlp:8", "--baseline", "value", "--value-function", "mlp:8",
            "--truncation", "bootstrap", "--num-envs", "2", "--batch-steps", "1000", "--batch-end", "continue",
            "--iterations", "2", "--checkpoint-every", "1", "--out", str(tmp_path / "x")]
    assert main(args) == 0
    monkeypatch.setattr(SampledSource, "state_arrays", saving)
    capsys.readouterr()
    before = {p: p.read_bytes() for p in sorted((tmp_path / "x").rglob("*")) if p.is_file()}
    rc = main(["train", "--resume", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "checkpoint: it holds no episodes running on across batches" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert {p: p.read_bytes() for p in sorted((tmp_path / "x").rglob("*")) if p.is_file()} == before


def _carried_twice(env_id, horizon, policy_seed=0):
    """Two continuing batches of a 2-copy sampler, and the second again from a new sampler given the first's
    carried episodes (``carry_state`` → ``restore_carry``)."""
    from covariant.gym.features import IdentityFeatures
    from covariant.policies.neural import make_mlp_policy
    from covariant.samplers.gym import VectorEnvSampler
    space = gymnasium.make(env_id)
    discrete = isinstance(space.action_space, gymnasium.spaces.Discrete)
    n = int(space.action_space.n) if discrete else space.action_space.shape[0]
    k = space.observation_space.shape[0]
    policy, theta = make_mlp_policy(k, discrete, n, (8,), seed=policy_seed)
    with VectorEnvSampler(env_id, IdentityFeatures(k), num_envs=2, horizon=horizon) as first, \
            VectorEnvSampler(env_id, IdentityFeatures(k), num_envs=2, horizon=horizon) as second:
        first.sample_continuing(policy, theta, 2 * horizon, StreamKey.for_iteration(3, 0))
        saved = first.carry_state()
        expected = first.sample_continuing(policy, theta, 2 * horizon, StreamKey.for_iteration(3, 1))
        second.restore_carry(saved)
        got = second.sample_continuing(policy, theta, 2 * horizon, StreamKey.for_iteration(3, 1))
    return saved, expected, got


def _assert_same(expected, got):
    for name in ("observations", "actions", "rewards", "lengths", "terminated", "final_observations"):
        assert getattr(got.batch, name).tobytes() == getattr(expected.batch, name).tobytes(), name
    for name in ("episode_returns", "episode_lengths", "episode_steps", "episode_copies"):
        assert getattr(got, name).tobytes() == getattr(expected, name).tobytes(), name


@pytest.mark.parametrize("env_id,horizon", [("CartPole-v1", 120), ("Pendulum-v1", 80), ("Acrobot-v1", 100),
                                            ("MountainCarContinuous-v0", 100)])
def test_carried_classic_control_episodes_step_on_from_a_new_sampler(env_id, horizon):
    """A classic-control environment's ``state`` and the time limit's count put into a new sampler's copies: its
    next batch is the saving sampler's, to the bit."""
    saved, expected, got = _carried_twice(env_id, horizon)
    assert saved["environments"].shape[0] == 2 and np.all(saved["elapsed"] < horizon)
    _assert_same(expected, got)


@pytest.mark.parametrize("env_id", ["Swimmer-v5", "Ant-v5"])
def test_carried_mujoco_episodes_step_on_from_a_new_sampler(env_id):
    """MuJoCo's integration state and the model-sized arrays of its data: bit-identical onward steps, Ant included,
    whose step reads its body's position (a derived array, not in the integration state) before it simulates."""
    pytest.importorskip("mujoco")
    saved, expected, got = _carried_twice(env_id, 60)
    _assert_same(expected, got)


def test_carried_episodes_that_do_not_fit_are_refused():
    from covariant.gym.features import IdentityFeatures
    from covariant.samplers.gym import VectorEnvSampler
    saved, _, _ = _carried_twice("CartPole-v1", 120)
    with VectorEnvSampler("CartPole-v1", IdentityFeatures(4), num_envs=3, horizon=120) as three:
        with pytest.raises(ValueError, match=r"checkpoint: continuing episodes' environments has shape \(2, 4\), and "
                                             r"this run has 3 copies"):
            three.restore_carry(saved)
    with VectorEnvSampler("CartPole-v1", IdentityFeatures(4), num_envs=2, horizon=120) as two:
        with pytest.raises(ValueError, match="the continuing episodes lack returns"):
            two.restore_carry({k: v for k, v in saved.items() if k != "returns"})
        with pytest.raises(ValueError, match=r"elapsed steps must be whole numbers in \[0, 120\)"):
            two.restore_carry({**saved, "elapsed": np.array([3.5, 1.0])})
        with pytest.raises(ValueError, match="a saved state of 3 numbers is not one of 'CartPole-v1''s"):
            two.restore_carry({**saved, "environments": np.zeros((2, 3))})


def test_a_continuing_run_that_cannot_save_its_episodes_is_refused_before_it_starts(tmp_path, capsys):
    """A native vector env (covariant/LQR-v0) keeps its copies' states to itself: checkpointing a continuing run
    on it is refused up front, in one line, with nothing written; without checkpoints it runs."""
    base = ["train", "--env", "covariant/LQR-v0", "--policy", "mlp:8", "--baseline", "value", "--value-function",
            "mlp:8", "--truncation", "bootstrap", "--num-envs", "2", "--horizon", "50", "--batch-steps", "200",
            "--batch-end", "continue", "--iterations", "1"]
    rc = main([*base, "--checkpoint-every", "1", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "checkpoint: 'covariant/LQR-v0' is not a Gymnasium MuJoCo or classic-control environment" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
    assert main([*base, "--out", str(tmp_path / "y")]) == 0
