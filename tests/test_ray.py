"""The Ray sampler backend on a real local cluster: it wraps any sampler (finite model, Gymnasium environment,
Tetris) and gives the same numbers for 1, 2, N workers and the local sampler, also when a worker process is
killed mid-iteration; training on Ray equals local training bit for bit."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from covariant.batch import PathSums  # noqa: E402
from covariant.cli import main  # noqa: E402
from covariant.estimators import EstimatorSettings, Reduction  # noqa: E402
from covariant.models import random_model  # noqa: E402
from covariant.objectives import Discounted, make_objective  # noqa: E402
from covariant.policies import TabularSoftmaxPolicy  # noqa: E402
from covariant.samplers import FiniteModelSampler, StreamKey  # noqa: E402
from covariant.samplers.distributed import RaySampler, split_paths  # noqa: E402
from covariant.training import train  # noqa: E402
from history_records import comparable  # noqa: E402

FIELDS = ("states", "observations", "actions", "rewards", "lengths", "terminated")
SUM_FIELDS = ("values", "lengths", "terminated", "signal_scores", "unit_scores", "baseline_total", "baseline_count",
              "scores", "returns", "metric_scores", "fisher", "metric_weight", "critic_scores", "critic_returns",
              "first_observations", "lstdq_matrix", "lstdq_vector", "lstdq_rows")


@pytest.fixture(scope="module")
def cluster():
    """One local two-CPU cluster for the module (starting Ray costs seconds)."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


def setup(seed, pomdp):
    rng = np.random.default_rng(seed)
    model = random_model(6, 3, rng, n_observations=4 if pomdp else None)
    policy = TabularSoftmaxPolicy(model.n_observations, 3)
    return model, policy, rng.standard_normal(policy.n_params)


def assert_same_batch(a, b, fields=FIELDS):
    for name in fields:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.summary == b.summary


def assert_same_sums(a, b):
    for name in SUM_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.summary == b.summary


def test_split_paths_covers_every_path_once():
    for n, k in [(1, 1), (1, 4), (10, 3), (101, 7), (8, 8)]:
        parts = split_paths(n, k)
        assert parts[0][0] == 0 and parts[-1][1] == n and all(b > a for a, b in parts)
        assert all(parts[i][1] == parts[i + 1][0] for i in range(len(parts) - 1))


# ---------------------------------------------------------------------------------------------------------------
# The same numbers for any split
# ---------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kernel", ["numpy", "numba"])
@pytest.mark.parametrize("pomdp", [False, True])
def test_bit_identical_for_1_2_and_n_workers_and_local(cluster, kernel, pomdp):
    model, policy, theta = setup(1 if pomdp else 2, pomdp)
    key = StreamKey.for_iteration(17, 3)
    for cont in (None, 0.9):
        local = FiniteModelSampler(model, 40, cont, "numpy").sample(policy, theta, 53, key)
        for workers in (1, 2, 7):
            remote = RaySampler(FiniteModelSampler(model, 40, cont, kernel), workers=workers).sample(
                policy, theta, 53, key)
            assert_same_batch(local, remote)


@pytest.mark.parametrize("discount", [None, 0.9])
def test_path_sums_identical_for_any_split_and_equal_to_the_batch(cluster, discount):
    """Workers reduce their paths to per-path sums: the same bytes for 1, 2 and 5 workers and in this process,
    and the sums the estimators read equal their definitions on the whole batch."""
    model, policy, theta = setup(3, False)
    key = StreamKey.for_iteration(5, 2)
    # γ = 0.9 truncated at the horizon (sums weighted by γᵗ), or γ = 0.95 carried by the 1 − γ termination
    objective = Discounted(0.9, "horizon") if discount else Discounted(0.95, "geometric")
    reduction = Reduction(objective, EstimatorSettings(baseline="constant"), critic="enac",
                          start_features="start-state")
    inner = FiniteModelSampler(model, 30, objective.continuation(), "numba")
    local = inner.sample_sums(policy, theta, 41, key, reduction)
    for workers in (1, 2, 5):
        assert_same_sums(local, RaySampler(inner, workers=workers).sample_sums(policy, theta, 41, key, reduction))
    batch = FiniteModelSampler(model, 30, objective.continuation()).sample(policy, theta, 41, key)
    assert batch.terminated.any() == (discount is None)
    c = (discount or 1.0) ** np.arange(batch.horizon)[None, :] * batch.mask
    psi = policy.score(theta, batch.observations, batch.actions)
    np.testing.assert_allclose(local.critic_scores, np.einsum("it,itn->in", c, psi), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(local.critic_returns, batch.returns(discount), rtol=1e-12, atol=1e-12)
    assert local.lengths.tolist() == batch.lengths.tolist()
    assert local.first_observations.tolist() == batch.observations[:, 0].tolist()


@pytest.mark.parametrize("estimator, baseline", [("reinforce", "none"), ("reinforce", "constant"),
                                                 ("gpomdp", "none"), ("gpomdp", "constant")])
def test_estimates_from_worker_sums_equal_those_from_the_whole_batch(cluster, estimator, baseline):
    """The gradient from per-path sums gathered from two workers is the whole batch's, baseline or none."""
    from covariant.estimators import estimate

    model, policy, theta = setup(5, True)
    reduction = Reduction(make_objective("finite", 12), EstimatorSettings(estimator, baseline))
    inner = FiniteModelSampler(model, 12)
    key = StreamKey.for_iteration(2, 7)
    whole = estimate(policy, theta, inner.sample(policy, theta, 37, key), reduction).gradient
    sums = estimate(policy, theta, RaySampler(inner, workers=2).sample_sums(policy, theta, 37, key, reduction),
                    reduction).gradient
    np.testing.assert_allclose(sums.gradient, whole.gradient, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sums.stderr, whole.stderr, rtol=1e-10, atol=1e-12)
    assert sums.baseline_value == pytest.approx(whole.baseline_value, rel=1e-12)
    assert (sums.baseline_value == 0) == (baseline == "none")


def test_worker_killed_mid_iteration_is_replaced_with_identical_numbers(cluster):
    model, policy, theta = setup(3, True)
    key = StreamKey.for_iteration(5, 0)
    N, T = 1200, 1200  # each of the two tasks runs for a few tenths of a second
    inner = FiniteModelSampler(model, T)
    sampler = RaySampler(inner, workers=2)
    sampler.sample(policy, theta, 2, key)  # workers up
    killed = []

    def killer():
        deadline = time.time() + 30
        while time.time() < deadline and not killed:
            pids = _our_busy_workers()
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.002)

    thread = threading.Thread(target=killer)
    thread.start()
    remote = sampler.sample(policy, theta, N, key)
    thread.join()
    assert killed, "no sampling worker was caught running"
    with pytest.raises(OSError):
        os.kill(killed[0], 0)  # that process is gone
    assert_same_batch(inner.sample(policy, theta, N, key), remote)


def _our_busy_workers():
    """PIDs of this test's Ray worker processes that are running a sampling task (descendants of this process)."""
    found = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/cmdline", "rb") as f:
                if not f.read().startswith(b"ray::_RangeWorker.run_range"):
                    continue
        except OSError:
            continue
        pid = int(name)
        while pid > 1:  # keep only our own cluster's workers (the machine is shared)
            try:
                with open(f"/proc/{pid}/stat") as f:
                    pid = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                break
            if pid == os.getpid():
                found.append(int(name))
                break
    return found


def test_tetris_sums_and_trials_identical_on_any_split(cluster):
    from covariant.samplers.tetris import TetrisSampler
    from covariant.tetris.policy import GibbsPolicy

    inner = TetrisSampler("dellacherie", "6x8", max_pieces=20)
    policy = GibbsPolicy(inner.n_params)
    theta = np.array([-0.3, 0.6, -0.2, -0.25, -0.5, -0.15])
    reduction = Reduction(make_objective("finite", 20, episodic=True),
                          EstimatorSettings("gpomdp", "constant", "per-step", 0.9, "step"))
    key = StreamKey.for_iteration(3, 1)
    whole = inner.sample_sums(policy, theta, 17, key, reduction)
    joined = PathSums.concatenate([inner.sample_sums(policy, theta, 8, key, reduction),
                                   inner.sample_sums(policy, theta, 9, key, reduction, first_path=8)])
    assert_same_sums(whole, joined)
    assert whole.values.sum() > 0 and whole.summary["truncated_games"] > 0
    trials = theta + 0.05 * np.random.default_rng(2).normal(size=(3, 6))
    local_trials = inner.trial_sums(policy, theta, trials, 17, key, reduction)
    for workers in (1, 2):
        sampler = RaySampler(inner, workers=workers)
        assert_same_sums(whole, sampler.sample_sums(policy, theta, 17, key, reduction))
        remote = sampler.trial_sums(policy, theta, trials, 17, key, reduction)
        for name in ("kl", "signal", "unit"):
            assert getattr(remote, name).tobytes() == getattr(local_trials, name).tobytes(), name
    with pytest.raises(ValueError, match="gather: Tetris games are reduced"):
        RaySampler(inner, workers=2).sample(policy, theta, 4, key)


def test_gymnasium_episodes_identical_on_any_split(cluster):
    from covariant.gym.features import make_features
    from covariant.policies import LinearSoftmaxFeaturePolicy
    from covariant.samplers.gym import VectorEnvSampler

    features = make_features("identity", 4, np.random.default_rng(0))
    inner = VectorEnvSampler("CartPole-v1", features, num_envs=3, horizon=60)
    policy = LinearSoftmaxFeaturePolicy(features.n_features, 2)
    theta = np.random.default_rng(1).normal(scale=0.5, size=policy.n_params)
    key = StreamKey.for_iteration(8, 2)
    try:
        local = inner.sample(policy, theta, 11, key)
        assert local.lengths.min() < local.lengths.max()  # episodes of different lengths, some cut at 60
        for workers in (1, 2):
            remote = RaySampler(inner, workers=workers).sample(policy, theta, 11, key)
            assert_same_batch(local, remote, FIELDS[1:])
            assert remote.states is None
    finally:
        inner.close()


def _continuing_setup():
    from covariant.gym.features import make_features
    from covariant.policies import LinearSoftmaxFeaturePolicy
    from covariant.samplers.gym import VectorEnvSampler

    features = make_features("identity", 4, np.random.default_rng(0))
    policy = LinearSoftmaxFeaturePolicy(features.n_features, 2)
    thetas = [np.random.default_rng(k).normal(scale=0.5, size=policy.n_params) for k in range(3)]
    return (lambda: VectorEnvSampler("CartPole-v1", features, num_envs=3, horizon=60)), policy, thetas


def _assert_same_continued(a, b):
    assert_same_batch(a.batch, b.batch, FIELDS[1:] + ("final_observations",))
    assert a.batch.summary == b.batch.summary
    for name in ("episode_returns", "episode_lengths", "episode_steps", "episode_copies"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name


def test_continuing_episodes_identical_on_any_split_and_refused_after_a_restart(cluster):
    """batch-end continue on Ray: each worker keeps its share of the copies' environments between batches, and
    three batches at three θ are the local sampler's, to the bit, for 1, 2 and 3 workers. A worker killed between
    batches comes back without its episodes: the next batch is refused by name, not begun afresh."""
    make, policy, thetas = _continuing_setup()
    local = make()
    try:
        reference = [local.sample_continuing(policy, t, 70, StreamKey.for_iteration(2, k))
                     for k, t in enumerate(thetas)]
    finally:
        local.close()
    assert any(c.episode_returns.size for c in reference)
    for workers in (1, 2, 3):
        sampler = RaySampler(make(), workers=workers)
        try:
            for k, t in enumerate(thetas):
                _assert_same_continued(reference[k], sampler.sample_continuing(policy, t, 70,
                                                                               StreamKey.for_iteration(2, k)))
        finally:
            sampler.close()
    sampler = RaySampler(make(), workers=2)
    sampler.sample_continuing(policy, thetas[0], 70, StreamKey.for_iteration(2, 0))
    ray.kill(sampler._used[1], no_restart=False)  # its process ends; Ray starts a new one
    with pytest.raises(ValueError, match=r"the Ray worker of copies 1–2 has lost the episodes they ran on"):
        sampler.sample_continuing(policy, thetas[1], 70, StreamKey.for_iteration(2, 1))
    sampler.close()  # after close the episodes begin afresh, as the local sampler's do
    again = sampler.sample_continuing(policy, thetas[0], 70, StreamKey.for_iteration(2, 0))
    _assert_same_continued(reference[0], again)
    sampler.close()


def test_a_sampler_without_continuing_episodes_is_refused_alike_on_ray_and_in_the_loop(cluster):
    """A finite model's sampler has no environments to run on: ``RaySampler.sample_continuing`` called from the
    library and the loop's up-front check (``SampledSource``) refuse it in the same line, naming the wrapped
    sampler."""
    from covariant.loop import SampledSource

    model, policy, theta = setup(0, False)
    objective = make_objective("finite", horizon=20)
    reduction = Reduction(objective, EstimatorSettings(baseline="value", truncation="bootstrap"))
    message = ("batch-end: continue needs environments that run on between batches; the sampler "
               "FiniteModelSampler has none")
    sampler = RaySampler(FiniteModelSampler(model, 20, objective.continuation()), workers=2)
    try:
        with pytest.raises(ValueError) as direct:
            sampler.sample_continuing(policy, theta, 40, StreamKey.for_iteration(0, 0))
        with pytest.raises(ValueError) as loop:
            SampledSource(sampler, reduction, 2, 0, batch_steps=40, batch_end="continue")
    finally:
        sampler.close()
    assert str(direct.value) == str(loop.value) == message


def test_a_continuing_run_on_ray_equals_the_local_run_and_resumes(cluster, tmp_path):
    """Its checkpoints gather the workers' running episodes in copy order; crashed after iteration 1 and resumed
    on two workers, the run is still the local one to the bit."""
    pytest.importorskip("torch")
    from history_records import assert_resume_matches
    options = dict(env="CartPole-v1", policy="mlp:8", seed=4, baseline="value", value_function="mlp:8",
                   gae_lambda=0.95, damping=0.1, step="backtracking:0.1", metric_scale="step", truncation="bootstrap",
                   horizon=60, batch_steps=210, batch_end="continue", num_envs=3, iterations=3)
    local = train(**options)
    remote = train(**options, backend="ray", workers=2)
    assert remote.theta.tobytes() == local.theta.tobytes()
    assert comparable(remote.history) == comparable(local.history)
    assert_resume_matches(dict(options, backend="ray", workers=2), local, tmp_path / "run")


# ---------------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------------

TRAINING = {
    "model": dict(model="two-state", objective="average", horizon=200, episodes=20, step="metric-length:0.1",
                  kernel="numba"),
    "env": dict(env="CartPole-v1", horizon=40, episodes=6, num_envs=2, step="backtracking:0.1", eval_episodes=2,
                eval_every=2),
    "tetris": dict(problem="tetris", features="dellacherie", board="6x8", episodes=10, step="metric-length:0.1",
                   eval_episodes=2, eval_every=2),
}


@pytest.mark.parametrize("problem", sorted(TRAINING))
def test_training_on_ray_equals_local_training(cluster, problem):
    options = dict(TRAINING[problem], iterations=4, seed=3)
    local = train(**options)
    assert sum(h["accepted"] for h in local.history) >= 2
    for workers in (1, 2) if problem == "model" else (2,):
        remote = train(**options, backend="ray", workers=workers)
        assert remote.theta.tobytes() == local.theta.tobytes()
        assert comparable(remote.history) == comparable(local.history)
        assert [{k: v for k, v in e.items() if k != "seconds"} for e in remote.evaluations] == \
            [{k: v for k, v in e.items() if k != "seconds"} for e in local.evaluations]


@pytest.mark.parametrize("method, extra", [("vanilla", {}), ("natural", {}),
                                           ("enac", {"metric": "algorithm1"})])
def test_statistics_gather_training_on_ray_equals_local(cluster, tmp_path, method, extra):
    """Trained from per-path sums gathered from 1 or 2 workers (the constant baseline): the same bytes as from
    the sums made in this process."""
    path = tmp_path / "m.json"
    path.write_text(json.dumps(random_model(5, 3, np.random.default_rng(4)).to_mapping()))
    base = dict(model=str(path), method=method, gather="statistics", baseline="constant", objective="average",
                horizon=50, iterations=4, episodes=30, seed=2, step="metric-length:0.1", **extra)
    local = train(**base)
    assert all(h["accepted"] for h in local.history)
    for workers in (1, 2):
        remote = train(**base, backend="ray", workers=workers)
        assert remote.theta.tobytes() == local.theta.tobytes()
        assert comparable(remote.history) == comparable(local.history)


def _history(out):
    return comparable(json.loads(line) for line in (out / "history.jsonl").read_text().splitlines())


def test_cli_ray_backend_matches_local(cluster, tmp_path, capsys):
    common = ["train", "two-state", "--iterations", "4", "--episodes", "10", "--horizon", "100", "--json"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2"]) == 0
    capsys.readouterr()
    theta = [json.loads((tmp_path / run / "theta.json").read_text()) for run in ("local", "ray")]
    assert theta[0].pop("run_id") != theta[1].pop("run_id")  # two runs, two ids; everything else the same
    history = [_history(tmp_path / run) for run in ("local", "ray")]
    assert theta[0] == theta[1] and history[0] == history[1] and len(history[0]) == 4


def test_unreachable_cluster_address_is_one_line_error(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "covariant.cli", "train", "two-state", "--out", str(tmp_path),
                           "--iterations", "1", "--backend", "ray", "--ray-address", "127.0.0.1:1"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "ray-address: nothing answers at 127.0.0.1:1" in done.stderr


def test_ray_sampler_refuses_what_it_cannot_split(cluster):
    model, policy, theta = setup(4, False)
    inner = FiniteModelSampler(model, 4)
    sampler = RaySampler(inner, workers=2)
    with pytest.raises(ValueError, match="rng: the ray backend needs a StreamKey"):
        sampler.sample(policy, theta, 4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="episodes"):
        sampler.sample(policy, theta, 0, StreamKey(0))
    part = sampler.sample(policy, theta, 3, StreamKey(0), first_path=2)  # a later range: what the sampler gives it
    alone = inner.sample(policy, theta, 3, StreamKey(0), first_path=2)
    assert np.array_equal(part.actions, alone.actions) and np.array_equal(part.lengths, alone.lengths)
    with pytest.raises(ValueError, match="workers"):
        RaySampler(inner, workers=0)
    with pytest.raises(ValueError, match="max_retries"):
        RaySampler(inner, max_retries=-1)
    with pytest.raises(ValueError, match="policy: acts on"):
        sampler.sample(TabularSoftmaxPolicy(2, 3), np.zeros(6), 4, StreamKey(0))
    with pytest.raises(ValueError, match="^baseline: 'mean' is taken per time step"):  # needs every path at once
        sampler.sample_sums(policy, theta, 4, StreamKey(0), Reduction(make_objective("finite", 4)))
    with pytest.raises(ValueError, match="the Ray sampling tasks failed .*MemoryError"):  # a task that cannot run
        RaySampler(FiniteModelSampler(model, 10**13), workers=1, max_retries=0).sample(policy, theta, 4,
                                                                                        StreamKey(0))


def test_joins_an_existing_cluster_with_ray_address(tmp_path):
    """A separate head node (`ray start --head`, its own process group) joined by the CLI with --ray-address; the
    run equals the local one."""
    import contextlib
    import shutil
    import socket
    import subprocess
    import sys
    import tempfile

    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}  # a throw-away head: no token to hand around
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    # its own temp dir: the `ray_current_cluster` file a head leaves must never make other processes' plain
    # ray.init() join this (soon dead) head; a short path, as Ray's socket paths must fit in 107 bytes
    temp_dir = tempfile.mkdtemp(prefix="cvray", dir="/tmp")
    head = subprocess.Popen([ray_cli, "start", "--head", "--block", "--port", str(port), "--num-cpus", "2",
                             "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", temp_dir],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.2)
        common = ["train", "two-state", "--iterations", "3", "--episodes", "8", "--horizon", "40", "--json"]
        done = subprocess.run([sys.executable, "-m", "covariant.cli", *common, "--out", str(tmp_path / "ray"),
                               "--backend", "ray", "--workers", "2", "--ray-address", f"127.0.0.1:{port}"],
                              env=env, capture_output=True, text=True, timeout=120, check=False)
        assert done.returncode == 0, done.stderr[-2000:]
    finally:
        with contextlib.suppress(ProcessLookupError):  # the head's own group: it and what it started, nothing else
            os.killpg(head.pid, signal.SIGKILL)
        head.wait()
        shutil.rmtree(temp_dir, ignore_errors=True)
    local = subprocess.run([sys.executable, "-m", "covariant.cli", *common, "--out", str(tmp_path / "local")],
                           capture_output=True, text=True, timeout=120, check=False)
    assert local.returncode == 0, local.stderr
    ray_theta, local_theta = (json.loads((tmp_path / run / "theta.json").read_text()) for run in ("ray", "local"))
    assert ray_theta.pop("run_id") != local_theta.pop("run_id")  # two runs, two ids; everything else the same
    assert ray_theta == local_theta
    history = [_history(tmp_path / run) for run in ("local", "ray")]
    assert history[0] == history[1] and len(history[0]) == 3


def test_policy_and_theta_are_put_once_not_once_per_call(cluster, monkeypatch):
    """An iteration calls the sampler several times (the batch, then the replayed step trials of backtracking): the
    policy (here a network) goes to the object store once per sampler, θ once per distinct θ — counted on the real
    ``ray.put`` — and the numbers are the local ones."""
    pytest.importorskip("torch")
    from covariant.policies.neural import TorchPolicy
    options = dict(env="CartPole-v1", policy="mlp:8", horizon=30, episodes=6, num_envs=2, seed=5, iterations=3,
                   metric="algorithm1", gather="statistics", baseline="constant", step="backtracking:0.1")
    local = train(**options)
    puts, calls, real_put, real_map = [], [], ray.put, RaySampler._map
    monkeypatch.setattr(ray, "put", lambda value, **kw: puts.append(value) or real_put(value, **kw))
    monkeypatch.setattr(RaySampler, "_map", lambda self, *a, **kw: calls.append(a[0]) or real_map(self, *a, **kw))
    remote = train(**options, backend="ray", workers=2)
    assert remote.theta.tobytes() == local.theta.tobytes()
    assert comparable(remote.history) == comparable(local.history)
    policies = [p for p in puts if isinstance(p, TorchPolicy)]
    thetas = [p.tobytes() for p in puts if isinstance(p, np.ndarray)]
    assert len(policies) == 1
    assert calls.count("trial_sums") >= 3 and len(calls) == 3 + calls.count("trial_sums")
    assert len(thetas) == len(set(thetas)) == 1 + sum(h["accepted"] for h in local.history[:-1])
