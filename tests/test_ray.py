"""The Ray sampler backend on a real local cluster: the same numbers for 1, 2, N workers and the local backend,
also when a worker process is killed mid-iteration."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from covariant.algorithms.train import TrainConfig, train
from covariant.cli import main
from covariant.models import random_model, two_state_mdp
from covariant.policies import TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler, StreamKey
from covariant.samplers.distributed import RaySampler, split_paths

FIELDS = ("states", "observations", "actions", "rewards", "lengths", "terminated")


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


def assert_same_batch(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name


def test_split_paths_covers_every_path_once():
    for n, k in [(1, 1), (1, 4), (10, 3), (101, 7), (8, 8)]:
        parts = split_paths(n, k)
        assert parts[0][0] == 0 and parts[-1][1] == n and all(b > a for a, b in parts)
        assert all(parts[i][1] == parts[i + 1][0] for i in range(len(parts) - 1))


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
@pytest.mark.parametrize("pomdp", [False, True])
def test_bit_identical_for_1_2_and_n_workers_and_local(cluster, kernel, pomdp):
    model, policy, theta = setup(1 if pomdp else 2, pomdp)
    key = StreamKey.for_iteration(17, 3)
    for cont in (None, 0.9):
        local = FiniteModelSampler(model, "numpy").sample(policy, theta, 53, 40, key, continue_prob=cont)
        for workers in (1, 2, 7):
            remote = RaySampler(model, kernel=kernel, workers=workers).sample(policy, theta, 53, 40, key,
                                                                             continue_prob=cont)
            assert_same_batch(local, remote)


@pytest.mark.parametrize("discount", [None, 0.9])
def test_path_statistics_identical_for_any_split_and_equal_to_the_batch(cluster, discount):
    """Workers reduce their paths to per-path sums: the same bytes for 1, 2 and 5 workers and in this process,
    the same numbers as the sums over the whole batch, and the same eNAC fit."""
    from covariant.critics import enac_fit, enac_from_statistics, path_statistics
    from covariant.objectives import Objective
    from covariant.samplers.distributed import sample_statistics

    model, policy, theta = setup(3, False)
    key = StreamKey.for_iteration(5, 2)
    cont = 0.95 if discount is None else None
    local = sample_statistics(model, policy, theta, 41, 30, key, continue_prob=cont, discount=discount)
    for workers in (1, 2, 5):
        remote = RaySampler(model, kernel="numba", workers=workers).sample_statistics(
            policy, theta, 41, 30, key, continue_prob=cont, discount=discount)
        for name in ("score_sums", "returns", "first_observations", "lengths", "terminated"):
            x, y = getattr(local, name), getattr(remote, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    batch = FiniteModelSampler(model).sample(policy, theta, 41, 30, key, continue_prob=cont)
    np.testing.assert_allclose(local.score_sums, path_statistics(policy, theta, batch, discount).score_sums,
                               rtol=0, atol=0)
    np.testing.assert_allclose(local.returns, batch.returns(discount), rtol=1e-12, atol=1e-12)
    # γ = 0.9 truncated at the horizon (sums weighted by γᵗ), or γ = 0.95 carried by the 1 − γ termination
    objective, termination = (Objective.discounted(0.9), "horizon") if discount else (Objective.discounted(0.95),
                                                                                      "geometric")
    np.testing.assert_array_equal(enac_from_statistics(local, model.n_observations, objective).natural,
                                  enac_fit(policy, theta, batch, objective, termination).natural)


def _our_busy_workers():
    """PIDs of this test's Ray worker processes that are running a sampling task (descendants of this process)."""
    found = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/cmdline", "rb") as f:
                if not f.read().startswith(b"ray::_sample_range"):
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


def test_worker_killed_mid_iteration_is_replaced_with_identical_numbers(cluster):
    model, policy, theta = setup(3, True)
    key = StreamKey.for_iteration(5, 0)
    N, T = 1200, 1200  # each of the two tasks runs for a few tenths of a second
    sampler = RaySampler(model, workers=2)
    sampler.sample(policy, theta, 2, 2, key)  # workers up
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
    remote = sampler.sample(policy, theta, N, T, key)
    thread.join()
    assert killed, "no sampling worker was caught running"
    with pytest.raises(OSError):
        os.kill(killed[0], 0)  # that process is gone
    assert_same_batch(FiniteModelSampler(model).sample(policy, theta, N, T, key), remote)


def comparable(history):
    return [{k: v for k, v in h.items() if k != "wall_time"} for h in history]


def test_training_on_ray_equals_local_training(cluster):
    model = two_state_mdp()
    policy = TabularSoftmaxPolicy(2, 2)
    base = {"objective": "average", "horizon": 200, "iterations": 6, "episodes": 20, "seed": 3,
            "step_rule": "metric-length"}
    local = train(model, policy, np.zeros(4), TrainConfig(**base))
    for workers in (1, 2):
        remote = train(model, policy, np.zeros(4), TrainConfig(**base, backend="ray", workers=workers,
                                                               kernel="numba"))
        assert remote.theta.tobytes() == local.theta.tobytes()
        assert comparable(remote.history) == comparable(local.history)


def test_statistics_gather_training_on_ray_equals_local(cluster):
    """eNAC trained from per-path statistics gathered from 1 or 2 workers: the same bytes as in this process."""
    model = random_model(5, 3, np.random.default_rng(4))
    policy = TabularSoftmaxPolicy(5, 3)
    base = {"method": "enac", "gather": "statistics", "metric": "algorithm1", "objective": "average",
            "horizon": 50, "iterations": 4, "episodes": 30, "seed": 2, "step_rule": "metric-length"}
    local = train(model, policy, np.zeros(15), TrainConfig(**base))
    for workers in (1, 2):
        remote = train(model, policy, np.zeros(15), TrainConfig(**base, backend="ray", workers=workers))
        assert remote.theta.tobytes() == local.theta.tobytes()
        assert comparable(remote.history) == comparable(local.history)


def test_cli_ray_backend_matches_local(cluster, tmp_path, capsys):
    common = ["train", "two-state", "--iterations", "4", "--episodes", "10", "--horizon", "100", "--json"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2"]) == 0
    capsys.readouterr()
    theta = [json.loads((tmp_path / run / "theta.json").read_text()) for run in ("local", "ray")]
    history = [[{k: v for k, v in json.loads(line).items() if k != "wall_time"}
                for line in (tmp_path / run / "history.jsonl").read_text().splitlines()] for run in ("local", "ray")]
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
    sampler = RaySampler(model, workers=2)
    with pytest.raises(ValueError, match="rng: the ray backend needs a StreamKey"):
        sampler.sample(policy, theta, 4, 4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="episodes"):
        sampler.sample(policy, theta, 0, 4, StreamKey(0))
    with pytest.raises(ValueError, match="workers"):
        RaySampler(model, workers=0)
    with pytest.raises(ValueError, match="kernel"):
        RaySampler(model, kernel="cuda")
    with pytest.raises(ValueError, match="policy: acts on"):
        sampler.sample(TabularSoftmaxPolicy(2, 3), np.zeros(6), 4, 4, StreamKey(0))
    with pytest.raises(ValueError, match="the Ray sampling tasks failed .*MemoryError"):  # a task that cannot run
        RaySampler(model, workers=1, max_retries=0).sample(policy, theta, 4, 10**13, StreamKey(0))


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
    for name in ("theta.json",):
        assert (tmp_path / "ray" / name).read_text() == (tmp_path / "local" / name).read_text()
    history = [[{k: v for k, v in json.loads(line).items() if k != "wall_time"}
                for line in (tmp_path / run / "history.jsonl").read_text().splitlines()] for run in ("local", "ray")]
    assert history[0] == history[1] and len(history[0]) == 3
