"""The deep-RL benchmark's bookkeeping (benchmarks/bench_deeprl.py): the final return of a learning curve, the
per-task summary, and one run of ours through the same child-process path the benchmark uses."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_deeprl  # noqa: E402


def test_final_return_is_the_episode_weighted_mean_of_the_last_tenth():
    # budget 1000: points ending after 900 count; (950: 3 episodes of mean 10) and (1010: 1 of 30) → (30 + 30) / 4
    curve = [[300, 1.0, 5], [600, 2.0, 5], [900, 100.0, 2], [950, 10.0, 3], [1010, 30.0, 1]]
    assert bench_deeprl.final_return(curve, 1000) == pytest.approx(15.0)


def test_final_return_falls_back_to_the_last_point_with_episodes():
    curve = [[400, 5.0, 2], [800, -3.0, 4], [1000, None, 0]]
    assert bench_deeprl.final_return(curve, 1000) == -3.0
    assert bench_deeprl.final_return([[1000, None, 0]], 1000) is None


def test_summary_ratios_are_per_seed_against_trpo():
    runs = [{"task": "T", "learner": "sb3-trpo", "seed": s, "budget": 10, "final_return": 1.0, "seconds": w}
            for s, w in ((0, 10.0), (1, 20.0), (2, 40.0))]
    runs += [{"task": "T", "learner": "covariant-mlp", "seed": s, "budget": 10, "final_return": f, "seconds": w}
             for s, f, w in ((0, 3.0, 5.0), (1, None, 2.0), (2, 1.0, 40.0))]
    rows = bench_deeprl.summarize(runs, ["T"], ["covariant-mlp", "sb3-trpo"])
    ours, trpo = rows
    assert (ours["final_median"], ours["final_min"], ours["final_max"]) == (2.0, 1.0, 3.0)
    assert ours["wall_over_trpo"] == pytest.approx(0.5)  # ratios 0.5, 0.1, 1.0
    assert trpo["wall_over_trpo"] is None and trpo["wall_median"] == 20.0


def test_wall_ratios_pair_runs_of_the_same_machine_only():
    """A wall ratio pairs ours and TRPO's runs of one seed on one machine (``cpu`` and ``cpu_signature``); runs of
    two machines, or of one model name and two signatures, are not paired, and a record's runs take its machine, a
    gathered record's its sources' when they agree."""
    runs = [{"task": "T", "learner": "sb3-trpo", "seed": s, "budget": 10, "final_return": 1.0, "seconds": 10.0,
             "cpu": "A"} for s in (0, 1)]
    runs += [{"task": "T", "learner": "covariant-mlp", "seed": s, "budget": 10, "final_return": 1.0, "seconds": w,
              "cpu": c} for s, w, c in ((0, 3.0, "A"), (1, 1.0, "B"))]
    assert bench_deeprl.summarize(runs, ["T"], ["covariant-mlp"])[0]["wall_over_trpo"] == pytest.approx(0.3)
    assert bench_deeprl.summarize(runs[1:], ["T"], ["covariant-mlp"])[0]["wall_over_trpo"] is None
    signed = [{**r, "cpu_signature": "family 26"} if r["learner"] == "covariant-mlp" else r for r in runs]
    assert bench_deeprl.summarize(signed, ["T"], ["covariant-mlp"])[0]["wall_over_trpo"] is None  # one name, two CPUs
    both = [{**r, "cpu_signature": "family 26"} for r in runs]
    assert bench_deeprl.summarize(both, ["T"], ["covariant-mlp"])[0]["wall_over_trpo"] == pytest.approx(0.3)
    assert bench_deeprl.source_cpu({"cpu": "A"}) == "A"
    assert bench_deeprl.source_cpu({"cpu": "G", "sources": [{"cpu": "A"}, {"cpu": "A", "sources": [{"cpu": "A"}]}]}) \
        == "A"
    assert bench_deeprl.source_cpu({"cpu": "G", "sources": [{"cpu": "A"}, {"cpu": "B"}]}) is None


def test_the_networks_solve_and_inputs_are_the_tasks_own_unless_given():
    """MuJoCo's recipe takes TRPO's truncated CG (15 iterations, the iterate the direction) in the coordinates of
    normalised inputs; classic control keeps covariant's defaults, kept out of the settings (the records' runs before
    them still match a rerun's); the command line overrides either, and the linear policies never take them."""
    parse = bench_deeprl.parser().parse_args
    mujoco = bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", parse([]))
    assert (mujoco["max_iter"], mujoco["cg_truncated"], mujoco["policy_inputs"]) == (15, True, "normalised")
    exact = bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", parse(["--cg-truncated", "no",
                                                                           "--policy-inputs", "raw"]))
    assert exact == {k: v for k, v in mujoco.items() if k not in ("max_iter", "cg_truncated", "policy_inputs")}
    longer = bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", parse(["--max-iter", "30"]))
    assert longer == {**mujoco, "max_iter": 30}
    classic = bench_deeprl.ours_settings("covariant-mlp", "Pendulum-v1", parse([]))
    assert not {"max_iter", "cg_truncated", "policy_inputs"} & set(classic)
    given = bench_deeprl.ours_settings("covariant-mlp", "Pendulum-v1", parse(["--max-iter", "15", "--cg-truncated"]))
    assert given == {**classic, "max_iter": 15, "cg_truncated": True}
    with pytest.raises(SystemExit, match="--cg-truncated: Pendulum-v1 has no CG iteration limit"):
        bench_deeprl.ours_settings("covariant-mlp", "Pendulum-v1", parse(["--cg-truncated"]))
    linear = bench_deeprl.ours_settings("covariant-linear", "Hopper-v5", parse(["--max-iter", "15", "--cg-truncated"]))
    assert not {"max_iter", "cg_truncated", "policy_inputs"} & set(linear)


def test_a_truncated_solve_a_task_cannot_take_is_refused_before_any_run(tmp_path):
    """``--cg-truncated`` with no ``--max-iter`` on a task without its own limit stops the invocation before its
    first run (Hopper-v5 first would otherwise train for minutes), with no record written."""
    out = tmp_path / "r.json"
    with pytest.raises(SystemExit, match="--cg-truncated: Pendulum-v1 has no CG iteration limit"):
        bench_deeprl.main(["--tasks", "Hopper-v5", "Pendulum-v1", "--learners", "covariant-mlp", "--cg-truncated",
                           "--out", str(out), "--figures", str(tmp_path / "fig")])
    assert not out.exists()


def test_the_networks_probe_options_are_kept_out_of_the_settings_unless_given():
    """``--relative-damping`` and ``--mlp-features`` reach covariant-mlp's settings only when given, and never the
    linear policies' (whose features are the learner's own: raw observations, or the RBF map)."""
    parse = bench_deeprl.parser().parse_args
    argv = ["--relative-damping", "0.05", "--mlp-features", "identity:std", "--policy-inputs", "raw"]
    default = bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", parse([]))
    assert "relative_damping" not in default and "features" not in default
    given = bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", parse(argv))
    assert given == {**{k: v for k, v in default.items() if k != "policy_inputs"}, "relative_damping": 0.05,
                     "features": "identity:std"}
    assert bench_deeprl.ours_settings("covariant-rbf", "Swimmer-v5", parse(argv)) == \
        bench_deeprl.ours_settings("covariant-rbf", "Swimmer-v5", parse([]))


def test_one_run_of_ours_logs_its_curve_from_the_real_environment():
    args = bench_deeprl.parser().parse_args(["--learners", "covariant-linear", "--episodes", "4"])
    row = bench_deeprl.run_one("covariant-linear", "CartPole-v1", 0, 300, args)
    steps = [p[0] for p in row["curve"]]
    assert steps == sorted(steps) and steps[-1] == row["train_steps"] >= 300 > steps[-2]
    # CartPole pays 1 per step and each update plays 4 whole episodes: the mean return is the mean length
    lengths = [b - a for a, b in zip([0, *steps], steps)]
    assert [p[1] for p in row["curve"]] == pytest.approx([n / 4 for n in lengths])
    assert all(p[2] == 4 for p in row["curve"]) and row["final_return"] is not None


@pytest.mark.parametrize("learner", ["covariant-mlp", "covariant-linear"])
def test_the_log_std_trace_is_the_policys_own_log_sigma(learner):
    """run_ours' trace of mean log σ against the policy's own log σ at the θ of the same run, rebuilt from its
    settings (the network's ``head.log_std``, the linear policy's ``log_std``): 3 updates of 2000 Pendulum steps."""
    from covariant.problems import build_run
    from covariant.training import train

    args = bench_deeprl.parser().parse_args([])
    run = bench_deeprl.run_ours(learner, "Pendulum-v1", 0, 6000, args)
    assert [s for s, _ in run["log_std"]] == [p[0] for p in run["curve"]] == [2000, 4000, 6000]
    options = {**bench_deeprl.ours_settings(learner, "Pendulum-v1", args), "iterations": 3}
    result = train(seed=0, **options)
    policy = build_run(result.settings).policy
    own = policy.named_arrays(result.theta)["head.log_std"] if learner == "covariant-mlp" \
        else policy.log_std(result.theta)
    assert run["log_std"][-1][1] == pytest.approx(float(np.mean(own)), abs=1e-12)
    assert run["log_std"][0][1] != run["log_std"][-1][1]  # σ is learned
    # the explained-variance trace is each batch's record of the V fitted before it (the first: V's initial weights)
    expected = [[h["total_steps"], h["value_explained_variance"]] for h in result.history
                if h.get("value_explained_variance") is not None]
    assert run["explained_variance"] == expected and [s for s, _ in expected] == [2000, 4000, 6000]
    assert run["kl"] == [[h["total_steps"], h["kl"]] for h in result.history if h["accepted"]] and run["kl"]


def test_options_that_default_to_covariants_own_stay_out_of_the_settings_unless_given():
    """``--network-dtype`` and ``--value-lr`` reach ours' settings only when given, so the records' settings of runs
    made before them still match a rerun's (bench_deeprl's --from refuses rows of mixed settings)."""
    default = bench_deeprl.ours_settings("covariant-mlp", "Walker2d-v5", bench_deeprl.parser().parse_args([]))
    assert "network_dtype" not in default and "value_lr" not in default
    given = bench_deeprl.ours_settings("covariant-mlp", "Walker2d-v5", bench_deeprl.parser().parse_args(
        ["--network-dtype", "float32", "--value-lr", "3e-4"]))
    assert given == {**default, "network_dtype": "float32", "value_lr": 3e-4}


def test_the_step_is_the_tasks_own_unless_the_command_line_gives_one():
    default = bench_deeprl.parser().parse_args([])
    assert bench_deeprl.task_step("CartPole-v1", default) == (bench_deeprl.DEFAULT_STEP, None)
    assert bench_deeprl.task_damping("CartPole-v1", default) == 0.1
    # MuJoCo: sb3 TRPO's target KL 0.01 and damping 0.1 per action dimension (Walker2d: d = 6)
    length, bound = bench_deeprl.task_step("Walker2d-v5", default)
    assert bound == pytest.approx(0.06) and 0.5 * length ** 2 == pytest.approx(bound)
    assert bench_deeprl.task_damping("Walker2d-v5", default) == pytest.approx(0.6)
    options = bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", default)  # d = 2
    assert options["step"] == f"backtracking:{0.2 ** 1:.15g}" and options["max_kl"] == pytest.approx(0.02)
    assert options["damping"] == pytest.approx(0.2) and "episodes" not in options
    assert options["batch_steps"] == 2000 and options["centre_advantages"] and options["num_envs"] == 2
    assert options["shrink"] == 0.8 and bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", default)["shrink"]
    assert options["truncation"] == "bootstrap"  # sb3's rollout adds γ·V(final observation) at a time limit
    classic = bench_deeprl.ours_settings("covariant-mlp", "Pendulum-v1", default)
    assert classic["episodes"] == 10 and not {"batch_steps", "centre_advantages", "shrink", "max_kl",
                                              "truncation"} & set(classic)
    ended = bench_deeprl.parser().parse_args(["--truncation", "end"])
    assert "truncation" not in bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", ended)
    off = bench_deeprl.parser().parse_args(["--batch-steps", "0", "--centre-advantages", "no", "--episodes", "3"])
    plain = bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", off)
    assert plain["episodes"] == 3 and plain["num_envs"] == 3 and not {"batch_steps", "centre_advantages"} & set(plain)
    given = bench_deeprl.parser().parse_args(["--step", "0.05", "--damping", "0.3"])
    assert bench_deeprl.task_step("HalfCheetah-v5", given) == (0.05, None)
    assert bench_deeprl.task_damping("HalfCheetah-v5", given) == 0.3
    assert not {"max_kl", "shrink"} & set(bench_deeprl.ours_settings("covariant-mlp", "HalfCheetah-v5", given))


def test_the_action_dimensions_are_the_environments_own():
    """ACTION_DIMS (which scales TRPO's per-dimension KL into ours' units) against the environments' action spaces."""
    gymnasium = pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    for task, d in bench_deeprl.ACTION_DIMS.items():
        env = gymnasium.make(task)
        try:
            assert env.action_space.shape == (d,), task
        finally:
            env.close()


def test_the_env_floor_counts_every_step_and_reads_trpos_walls(tmp_path):
    """bench_env_floor.py: random-action steps of CartPole (whose random episodes last about 20 steps) reset at each
    episode's end; TRPO's wall times come from the deep-RL record's TRPO rows."""
    import bench_env_floor
    seconds, resets = bench_env_floor.time_steps("CartPole-v1", 400, seed=0)
    assert seconds > 0 and 400 // 60 <= resets <= 400 // 8
    record = tmp_path / "deeprl.json"
    record.write_text(json.dumps({"meta": {"commit": "abc"}, "rows": [
        {"task": "T", "learner": "sb3-trpo", "runs": [{"seconds": 3.0}, {"seconds": 5.0}]},
        {"task": "T", "learner": "covariant-mlp", "runs": [{"seconds": 1.0}]}]}))
    assert bench_env_floor.trpo_walls(record) == ({"T": [3.0, 5.0]}, "abc")
    assert bench_env_floor.trpo_walls(tmp_path / "none.json") == ({}, None)


def test_gathering_pieces_refuses_mixed_settings_unless_the_superseded_runs_are_skipped(tmp_path):
    def piece(name, seed, settings):
        path = tmp_path / name
        run = {"task": "CartPole-v1", "learner": "covariant-rbf", "seed": seed, "settings": settings}
        path.write_text(json.dumps({"meta": {"final_return": "x"}, "rows": [{"runs": [run]}]}))
        return str(path)

    old, new, again = piece("old.json", 0, {"rbf": "a"}), piece("new.json", 1, {"rbf": "b"}), piece("b.json", 1, {})
    runs = [{"task": "CartPole-v1", "learner": "covariant-rbf", "seed": s, "settings": {"rbf": v}}
            for s, v in ((0, "a"), (1, "b"))]
    with pytest.raises(ValueError, match="different settings"):
        bench_deeprl.check_gathered(runs)
    with pytest.raises(ValueError, match="seed 1"):
        bench_deeprl.check_gathered([runs[1], runs[1]])
    bench_deeprl.check_gathered(runs[1:])
    assert bench_deeprl.parse_skip([f"{old}:CartPole-v1:covariant-rbf"], [old, new]) == {
        old: {("CartPole-v1", "covariant-rbf", None)}}
    some = bench_deeprl.parse_skip([f"{old}:CartPole-v1:covariant-rbf:0,3"], [old, new])
    assert some == {old: {("CartPole-v1", "covariant-rbf", 0), ("CartPole-v1", "covariant-rbf", 3)}}
    assert [bench_deeprl.skipped({"task": "CartPole-v1", "learner": "covariant-rbf", "seed": s}, some[old])
            for s in range(4)] == [True, False, False, True]
    for bad in (f"{again}:CartPole-v1:covariant-rbf", f"{old}:Nope-v0:covariant-rbf", "covariant-rbf",
                f"{old}:CartPole-v1:covariant-rbf:0,x"):
        with pytest.raises(ValueError, match="--skip"):
            bench_deeprl.parse_skip([bad], [old, new])
    pieces = []  # a record of seeds 0-2 whose seed 1 another piece's run supersedes: only that seed is left out
    for name, seeds, value in (("three.json", (0, 1, 2), 1.0), ("again.json", (1,), 2.0)):
        runs = [{"task": "Swimmer-v5", "learner": "covariant-mlp", "seed": seed, "budget": 10, "final_return": value,
                 "seconds": 1.0, "curve": [[10, value, 1]], "settings": {}} for seed in seeds]
        pieces.append(tmp_path / name)
        pieces[-1].write_text(json.dumps({"meta": {"final_return": "x"}, "rows": [{"runs": runs}]}))
    out = tmp_path / "gathered.json"
    bench_deeprl.main(["--from", *map(str, pieces), "--skip", f"{pieces[0]}:Swimmer-v5:covariant-mlp:1",
                       "--out", str(out), "--figures", str(tmp_path / "fig")])
    gathered = json.loads(out.read_text())
    assert sorted((r["seed"], r["final_return"]) for r in gathered["rows"][0]["runs"]) == [(0, 1.0), (1, 2.0),
                                                                                         (2, 1.0)]
    assert gathered["meta"]["sources"][0]["left_out"] == ["Swimmer-v5:covariant-mlp:1"]


def test_runs_recorded_with_the_old_batch_switches_gather_with_batch_end(tmp_path):
    """A run recorded before batch-end replaced batch_cut and batch_continue gathers with a run of the same
    configuration after it (its settings read under the new option); a false switch is dropped."""
    assert bench_deeprl.current_settings({"batch_continue": True, "tol": 1e-10}) == {"batch_end": "continue",
                                                                                   "tol": 1e-10}
    assert bench_deeprl.current_settings({"batch_cut": False, "tol": 1}) == {"tol": 1}
    assert bench_deeprl.current_settings(None) is None
    paths = []
    for seed, settings in ((0, {"batch_continue": True, "tol": 1e-10}), (1, {"batch_end": "continue", "tol": 1e-10})):
        run = {"task": "Swimmer-v5", "learner": "covariant-mlp", "seed": seed, "budget": 10, "final_return": 1.0,
               "seconds": 1.0, "curve": [[10, 1.0, 1]], "settings": settings}
        paths.append(tmp_path / f"p{seed}.json")
        paths[-1].write_text(json.dumps({"meta": {"final_return": "x"}, "rows": [{"runs": [run]}]}))
    out = tmp_path / "all.json"
    bench_deeprl.main(["--from", *map(str, paths), "--out", str(out), "--figures", str(tmp_path / "fig")])
    runs = json.loads(out.read_text())["rows"][0]["runs"]
    assert [r["settings"] for r in runs] == [{"batch_end": "continue", "tol": 1e-10}] * 2


@pytest.mark.parametrize("argv", [
    [],
    ["--batch-steps", "2048", "--batch-end", "cut", "--network-dtype", "float32", "--value-lr", "3e-4",
     "--value-targets", "raw", "--value-adam", "keep", "--damped-length", "--max-iter", "15", "--cg-truncated",
     "--relative-damping", "0.05", "--mlp-features", "identity:std", "--policy-inputs", "normalised"],
    ["--step", "0.05", "--damping", "0.3", "--episodes", "4", "--centre-advantages", "no", "--truncation", "end",
     "--tol", "0.01", "--gae-lambda", "0.9", "--beta", "0.98", "--rbf", "64:2"],
    ["--cg-truncated", "no", "--policy-inputs", "raw"],
    ["--max-iter", "40"],
    ["--batch-steps", "2048", "--batch-end", "continue", "--float32-cg", "--reverse-kl"],
])
def test_a_child_run_gets_every_setting_of_the_parent(argv):
    """The options passed to a child process (``--one``) rebuild the parent's settings for every learner and task:
    an option the parent reads but does not pass on would silently run the child with its default."""
    parent = bench_deeprl.parser().parse_args(argv)
    child = bench_deeprl.parser().parse_args(bench_deeprl.ours_child_options(parent))
    for learner in ("covariant-mlp", "covariant-linear", "covariant-rbf"):
        for task in ("Walker2d-v5", "Pendulum-v1"):
            assert bench_deeprl.ours_settings(learner, task, child) == bench_deeprl.ours_settings(learner, task, parent)


def test_batch_end_is_kept_out_of_the_settings_unless_given():
    default = bench_deeprl.parser().parse_args([])
    assert "batch_end" not in bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", default)
    cut = bench_deeprl.parser().parse_args(["--batch-steps", "2048", "--batch-end", "cut"])
    options = bench_deeprl.ours_settings("covariant-mlp", "Hopper-v5", cut)
    assert options["batch_end"] == "cut" and options["batch_steps"] == 2048
    alone = bench_deeprl.parser().parse_args(["--batch-end", "cut"])  # classic control's batches are episodes
    assert "batch_end" not in bench_deeprl.ours_settings("covariant-mlp", "Pendulum-v1", alone)
    assert bench_deeprl.ours_settings("covariant-mlp", "Walker2d-v5", alone)["batch_end"] == "cut"
    given = bench_deeprl.parser().parse_args(["--batch-steps", "2048", "--batch-end", "continue"])
    options = bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", given)
    assert options["batch_end"] == "continue" and options["batch_steps"] == 2048 and options["num_envs"] == 2
    parent = bench_deeprl.parser().parse_args(["--float32-cg", "--batch-end", "continue"])
    child = bench_deeprl.parser().parse_args(bench_deeprl.ours_child_options(parent))
    assert child.float32_cg and child.batch_end == "continue"


def test_a_stopped_invocation_keeps_its_finished_runs(tmp_path, monkeypatch):
    """The record is rewritten after every run (meta ``complete`` false), so an invocation stopped after its first
    run keeps that run, whole (written beside and renamed), and ``--from`` gathers it; the end rewrites it complete."""
    argv = ["--tasks", "CartPole-v1", "--learners", "covariant-linear", "--seed-list", "0", "1", "--budget", "200",
            "--episodes", "4", "--out", str(tmp_path / "r.json"), "--figures", str(tmp_path / "fig")]
    real, calls = bench_deeprl.run_one, []

    def stopped_at_the_second(*args):
        if calls:
            raise KeyboardInterrupt
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(bench_deeprl, "run_one", stopped_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        bench_deeprl.main(argv)
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["meta"]["complete"] is False and data["meta"]["seeds"] == [0, 1]
    [row] = data["rows"]
    assert row["seeds"] == 1 and [r["seed"] for r in row["runs"]] == [0]
    assert not (tmp_path / "r.json.partial").exists()
    bench_deeprl.main(["--from", str(tmp_path / "r.json"), "--out", str(tmp_path / "g.json"),
                       "--figures", str(tmp_path / "fig")])
    gathered = json.loads((tmp_path / "g.json").read_text())
    assert gathered["rows"][0]["runs"][0]["final_return"] == row["runs"][0]["final_return"]
    monkeypatch.setattr(bench_deeprl, "run_one", real)
    bench_deeprl.main(argv)
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["meta"]["complete"] is True and [r["seed"] for r in data["rows"][0]["runs"]] == [0, 1]
    assert data["rows"][0]["runs"][0]["curve"] == row["runs"][0]["curve"]  # the same seed, the same run


def test_trpos_discount_is_passed_only_when_given():
    """The peer's command carries ``--gamma`` only with ``--trpo-gamma``: without it TRPO runs at its own default, as
    every earlier record's runs did; ours' β is not TRPO's γ unless both are given."""
    default = bench_deeprl.parser().parse_args(["--beta", "0.999"])
    command = bench_deeprl.peer_command("sb3-trpo", "Hopper-v5", 3, 1000, default)
    assert "--gamma" not in command
    assert command[command.index("--seed") + 1] == "3" and command[command.index("--budget") + 1] == "1000"
    given = bench_deeprl.parser().parse_args(["--trpo-gamma", "0.999"])
    command = bench_deeprl.peer_command("sb3-trpo", "Hopper-v5", 3, 1000, given)
    assert command[command.index("--gamma") + 1] == "0.999"
    assert "--gamma" not in bench_deeprl.peer_command("tianshou-npg", "Hopper-v5", 3, 1000, given)
    with pytest.raises(ValueError, match="learner: 'covariant-mlp' is not a peer"):
        bench_deeprl.peer_command("covariant-mlp", "Hopper-v5", 3, 1000, given)
    with pytest.raises(SystemExit, match="--trpo-gamma: sb3-trpo is not among --learners"):
        bench_deeprl.main(["--learners", "covariant-mlp", "--trpo-gamma", "0.999"])


def test_the_evaluation_plays_the_mean_policy_from_the_same_start_states():
    """``mean_policy_returns`` against gymnasium stepped by hand: CartPole's always-right policy earns 1 per step
    until the pole falls, so each return is that episode's length from ``reset(seed=EVAL_SEED + i)``; and a Box
    action past the bounds plays as the bound (Pendulum: 50 and 2, its bound, give the same returns)."""
    import gymnasium

    env = gymnasium.make("CartPole-v1")
    lengths = []
    for i in range(3):
        env.reset(seed=bench_deeprl.EVAL_SEED + i)
        n, over = 0, False
        while not over:
            _, _, terminated, truncated, _ = env.step(1)
            n, over = n + 1, terminated or truncated
        lengths.append(float(n))
    assert bench_deeprl.mean_policy_returns("CartPole-v1", lambda obs: 1, 3) == lengths
    assert len(set(lengths)) > 1  # the start states differ from episode to episode
    far = bench_deeprl.mean_policy_returns("Pendulum-v1", lambda obs: np.array([50.0]), 2)
    assert far == bench_deeprl.mean_policy_returns("Pendulum-v1", lambda obs: np.array([2.0]), 2)
    assert far != bench_deeprl.mean_policy_returns("Pendulum-v1", lambda obs: np.array([1.0]), 2)


def test_evaluate_reaches_ours_child_and_both_peers_runners():
    args = bench_deeprl.parser().parse_args(["--learners", "covariant-linear", "--episodes", "4", "--evaluate", "2"])
    child = bench_deeprl.parser().parse_args(bench_deeprl.ours_child_options(args))
    assert child.evaluate == 2
    row = bench_deeprl.run_one("covariant-linear", "CartPole-v1", 0, 300, args)
    assert len(row["eval_returns"]) == 2 and row["eval_return"] == pytest.approx(np.mean(row["eval_returns"]))
    assert all(1 <= r <= 500 for r in row["eval_returns"])  # CartPole's returns are episode lengths
    summary = bench_deeprl.summarize([row], ["CartPole-v1"], ["covariant-linear"])[0]
    assert summary["eval_median"] == row["eval_return"]
    plain = bench_deeprl.parser().parse_args([])
    for peer in ("sb3-trpo", "tianshou-npg"):
        command = bench_deeprl.peer_command(peer, "Hopper-v5", 3, 1000, args)
        assert command[command.index("--evaluate") + 1] == "2"
        assert command[command.index("--eval-seed") + 1] == str(bench_deeprl.EVAL_SEED)
        assert "--evaluate" not in bench_deeprl.peer_command(peer, "Hopper-v5", 3, 1000, plain)
    assert "eval_median" not in bench_deeprl.summarize([{**row, "eval_return": None}], ["CartPole-v1"],
                                                       ["covariant-linear"])[0]
    with pytest.raises(SystemExit, match="--evaluate: expected"):
        bench_deeprl.main(["--learners", "covariant-mlp", "--evaluate", "-1"])


def test_float32_cg_probe_solves_in_float32(monkeypatch):
    # --float32-cg replaces covariant's CG by float32 recurrences: on a well-conditioned 6×6 system, n iterations
    # reach the float64 solution to float32's precision, not to float64's, and report the iterate as truncated
    import covariant.solvers as solvers
    from covariant.metric import DenseMetric

    monkeypatch.setattr(solvers, "solve_cg", solvers.solve_cg)  # restored after the test
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    G, g = a @ a.T + 6.0 * np.eye(6), rng.normal(size=6)
    exact = np.linalg.solve(G + 0.5 * np.eye(6), g)
    bench_deeprl.use_float32_cg()
    got = solvers.solve(DenseMetric(G), g, "cg", damping=0.5, max_iter=6)
    err = np.linalg.norm(got.x - exact) / np.linalg.norm(exact)
    assert 1e-12 < err < 1e-5  # float32 rounding, but the solution
    assert got.iterations == 6 and got.truncated


def test_reverse_kl_probe_measures_new_against_old(monkeypatch):
    # --reverse-kl: the step check's KL of a Gaussian network becomes KL(π_new ‖ π_old), which differs from
    # covariant's KL(π_old ‖ π_new) at third order (here a step that halves σ) and agrees for a step of θ = 0
    import covariant.estimators as estimators
    from covariant.policies.neural import make_mlp_policy

    monkeypatch.setattr(estimators, "_kl_and_log_ratio", estimators._kl_and_log_ratio)  # restored after the test
    policy, _ = make_mlp_policy(3, False, 1, (4,))
    theta = policy.initial_theta()
    new = theta.copy()
    new[-1] -= np.log(2.0)  # log σ: σ halved
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2, 5, 3))
    batch = type("B", (), {"observations": obs, "actions": rng.normal(size=(2, 5, 1)),
                           "mask": np.ones((2, 5), dtype=bool)})()
    forward, _ = estimators._kl_and_log_ratio(policy, theta, new, batch)
    bench_deeprl.use_reverse_kl()
    reverse, ratio = estimators._kl_and_log_ratio(policy, theta, new, batch)
    x = np.log(2.0)  # KL(old ‖ new) = −x + e^{2x}/2 − 1/2, KL(new ‖ old) = x + e^{−2x}/2 − 1/2 for log(σ_old/σ_new) = x
    np.testing.assert_allclose(forward, -x + np.exp(2 * x) / 2 - 0.5, rtol=1e-10)
    np.testing.assert_allclose(reverse, x + np.exp(-2 * x) / 2 - 0.5, rtol=1e-10)
    expected = policy.log_prob(new, obs, batch.actions) - policy.log_prob(theta, obs, batch.actions)
    np.testing.assert_allclose(ratio, expected, rtol=1e-12)
    same, _ = estimators._kl_and_log_ratio(policy, theta, theta, batch)
    assert np.all(same == 0.0)


def test_value_adam_eps_probe_sets_adams_floor(monkeypatch):
    # --value-adam-eps: Adam's first step is lr·g/(|g| + ε) (both moments bias-corrected to g and g²); with
    # g = 1e-5 it is lr/2 at ε = 1e-5 and lr·(1 − 1e-3) at torch's 1e-8
    import torch

    monkeypatch.setattr(torch.optim, "Adam", torch.optim.Adam)  # restored after the test

    def first_step(g: float) -> float:
        p = torch.zeros(1, dtype=torch.float64, requires_grad=True)
        optimizer = torch.optim.Adam([p], lr=1.0)
        p.grad = torch.full((1,), g, dtype=torch.float64)
        optimizer.step()
        return -float(p.detach()[0])

    assert first_step(1e-5) == pytest.approx(1e-5 / (1e-5 + 1e-8), rel=1e-9)
    bench_deeprl.use_value_adam_eps(1e-5)
    assert first_step(1e-5) == pytest.approx(0.5, rel=1e-9)
    assert torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1.0, eps=1e-3).defaults["eps"] == 1e-3


def test_num_envs_and_value_adam_eps_reach_the_child_and_are_checked():
    parent = bench_deeprl.parser().parse_args(["--num-envs", "1", "--value-adam-eps", "1e-5", "--batch-steps", "2048"])
    assert bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", parent)["num_envs"] == 1
    child = bench_deeprl.parser().parse_args(bench_deeprl.ours_child_options(parent))
    assert child.num_envs == 1 and child.value_adam_eps == 1e-5
    default = bench_deeprl.parser().parse_args([])
    assert bench_deeprl.ours_settings("covariant-mlp", "Swimmer-v5", default)["num_envs"] == 2
    with pytest.raises(SystemExit, match="--num-envs: expected"):
        bench_deeprl.main(["--learners", "covariant-mlp", "--num-envs", "0"])
    with pytest.raises(SystemExit, match="--value-adam-eps: expected"):
        bench_deeprl.main(["--learners", "covariant-mlp", "--value-adam-eps", "nan"])
