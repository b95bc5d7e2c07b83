"""From resolved settings (:mod:`covariant.config`) to the parts of a run of the one loop (:func:`covariant.loop.run`).

:func:`build_run` makes, for a finite model, a Gymnasium environment or Tetris, the same things: the policy and
θ₀, the sampler (wrapped for Ray when asked), the estimators' :class:`~covariant.estimators.Reduction`, the update
(direction ∘ step rule), the exact value of an iterate where one is known, the evaluation callback, and a
fingerprint of the problem so that a checkpoint is resumed only on the problem it was made for. Problem-specific
code stays in its package (models, :mod:`covariant.samplers.gym`, :mod:`covariant.samplers.tetris`); nothing here
loops.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from covariant.config import option_default, parse_policy_spec, parse_step
from covariant.estimators import EstimatorSettings, Reduction
from covariant.io import read_json
from covariant.loop import LoopState, SampledSource
from covariant.objectives import Objective, make_objective
from covariant.samplers.streams import EVALUATION, FEATURES, NETWORK, OBSERVATION_PILOT, VALUE_NETWORK, StreamKey
from covariant.updates import Update, make_direction, make_step_rule

__all__ = ["PILOT_STEPS", "RunParts", "build_run", "parse_theta", "problem_label"]

PILOT_STEPS = 2000
"""Env-steps of random-action pilot episodes that measure the observation moments of ``fourier:COUNT:BANDWIDTH:std``
and ``identity:std`` features (:func:`covariant.samplers.gym.observation_moments`), once before the run; they are not
training data and do not count in ``total_steps``."""


@dataclass
class RunParts:
    """What :func:`covariant.loop.run` needs, and what the outputs describe."""

    problem: str
    policy: Any
    theta0: NDArray[np.float64]
    source: SampledSource
    update: Update
    objective: Objective
    iterations: int
    seed: int
    fingerprint: str
    label: str
    exact_value: Callable[[NDArray[np.float64]], float | None] | None = None
    callbacks: list[Callable[[LoopState], None]] = field(default_factory=list)
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def close(self) -> None:
        """Release the sampler's environments (and the evaluations' own, where they have them)."""
        self.source.sampler.close()
        evaluator = self.extra.get("evaluation_sampler")
        if evaluator is not None:
            evaluator.close()


def problem_label(settings: dict[str, Any]) -> str:
    """A short name of what is trained (for titles and progress)."""
    if settings["problem"] in ("model", "env"):
        return str(settings[settings["problem"]])
    return f"tetris {settings['features']} {settings['board']}"


def _fingerprint(*parts: Any) -> str:
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part, dtype=np.float64)
            h.update(str(a.shape).encode() + a.tobytes())
        else:
            h.update(json.dumps(part, sort_keys=True, default=repr).encode())
    return h.hexdigest()


def _exists(path: Path, file: bool = False) -> bool:
    """Whether ``path`` exists (is a file, with ``file``); False for text that cannot name a file at all (too long
    for the file system, or with a NUL): ``theta`` may be a long list of numbers."""
    try:
        return path.is_file() if file else path.exists()
    except (OSError, ValueError):
        return False


def parse_theta(value: Any, n_params: int, what: str, names: dict[str, Path] | None = None) -> NDArray[np.float64]:
    """θ₀ from settings: a list, ``v1,v2,…``, a JSON file with ``theta`` or ``weights``, or a committed name."""
    if isinstance(value, list):
        theta = np.asarray(value, dtype=np.float64)
    else:
        text, path = str(value), Path(str(value))
        if names is not None and not _exists(path) and text in names:
            path = names[text]
        if path.suffix == ".json" or _exists(path):
            doc = read_json(path, "theta", text)
            values = doc.get("theta", doc.get("weights")) if isinstance(doc, dict) else None
            if not isinstance(values, list):
                raise ValueError(f"theta: '{text}' has no 'theta' or 'weights' list")
            theta = np.asarray(values, dtype=np.float64)
        else:
            try:
                theta = np.array([float(p.strip()) for p in text.split(",")])
            except ValueError:
                raise ValueError(f"theta: expected comma-separated numbers like 0.5,-1,2 or a file, got '{text}'") \
                    from None
    if theta.shape != (n_params,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"theta: expected {n_params} finite values ({what}), got {theta.size}")
    return theta


def _source(sampler: Any, settings: dict[str, Any], reduction: Reduction,
            input_moments: tuple[int, NDArray[np.float64], NDArray[np.float64]] | None = None) -> SampledSource:
    """The loop's source: ``sampler``, wrapped for Ray when asked (``input_moments``: policy-inputs normalised)."""
    if settings["backend"] == "ray":
        from covariant.samplers.distributed import RaySampler

        sampler = RaySampler(sampler, workers=settings["workers"], address=settings["ray-address"])
    source = SampledSource(sampler, reduction, settings["episodes"], settings["seed"], settings["gather"],
                           batch_steps=settings.get("batch-steps"), batch_end=settings.get("batch-end", "whole"),
                           input_moments=input_moments)
    if source.batch_end == "continue" and settings.get("checkpoint-every") and settings.get("out"):
        getattr(sampler, "inner", sampler).check_carry_state()  # its checkpoints will save the running episodes
    return source


def _check_normalised_inputs(settings: dict[str, Any], kind: str) -> None:
    """Refuse ``policy-inputs normalised`` where it cannot apply, naming the setting that stops it."""
    if kind != "mlp":
        raise ValueError(f"policy-inputs: 'normalised' standardises an mlp policy's first layer; the policy is "
                         f"'{settings['policy']}'")
    if settings["features"] != "identity" or settings["bias"]:
        given = f"'{settings['features']}'" + (" with bias" if settings["bias"] else "")
        raise ValueError(f"policy-inputs: 'normalised' standardises the observations themselves; needs features "
                         f"'identity' without bias, got {given}")
    if settings["method"] not in ("natural", "vanilla"):
        raise ValueError(f"policy-inputs: 'normalised' takes the step in the standardised coordinates; method "
                         f"'{settings['method']}' gives its direction in the policy's own")
    if settings["gather"] == "statistics":
        raise ValueError("policy-inputs: 'normalised' reads each batch's observations; use gather 'paths' or 'auto'")


def _or_none(value: Callable[[NDArray[np.float64]], float]) -> Callable[[NDArray[np.float64]], float | None]:
    """``value``, with None where it raises ValueError (where J is undefined)."""
    def guarded(theta: NDArray[np.float64]) -> float | None:
        try:
            return value(theta)
        except ValueError:
            return None

    return guarded


def _evaluated(parts: RunParts, settings: dict[str, Any],
               play: Callable[[NDArray[np.float64], StreamKey], dict[str, Any]]) -> RunParts:
    """``parts`` with a callback that evaluates θ after the step every ``eval-every`` iterations and after the last,
    from the stream (seed, (k, EVALUATION)), records it, and stops the run once ``target-return`` is reached."""
    target, every = settings["target-return"], settings["eval-every"]

    def evaluate(state: LoopState) -> None:
        if not settings["eval-episodes"] or not ((every and (state.iteration + 1) % every == 0) or state.finished):
            return
        t0 = time.perf_counter()
        ev = play(state.theta, StreamKey(state.stream_seed, (state.iteration, EVALUATION)))
        ev.update(iteration=state.iteration, train_steps=state.total_steps, seconds=time.perf_counter() - t0)
        parts.evaluations.append(ev)
        state.record.update(eval_return=ev["mean_return"], eval_stderr=ev["stderr"], eval_seconds=ev["seconds"])
        if target is not None and ev["mean_return"] >= target:
            state.stop = True
            state.record["target_reached"] = True

    parts.callbacks.append(evaluate)
    return parts


def _common(settings: dict[str, Any]) -> tuple[Objective, Reduction, Update]:
    """The objective, the estimators' reduction and the update (direction ∘ step rule) of any problem."""
    problem, method = settings["problem"], settings["method"]
    if problem != "model" and (method == "nac" or settings["enac-start-features"] != "constant"):
        raise ValueError(f"method: {'environments have' if problem == 'env' else 'Tetris has'} no finite observations "
                         "for a state-value critic; use 'enac' with constant start features")
    if settings.get("cg-truncated") and (method != "natural" or settings["solver"] not in ("auto", "cg")):
        raise ValueError("cg-truncated: takes CG's iterate at max-iter for the natural direction; needs method "
                         f"natural and solver auto or cg, got method {method!r} and solver {settings['solver']!r}")
    if problem != "model" and settings["target-return"] is not None and not settings["eval-episodes"]:
        raise ValueError("target-return: needs evaluations; set eval-episodes >= 1")
    if problem == "tetris":
        if settings["objective"] != "finite":
            raise ValueError("objective: Tetris is episodic (rows cleared per game); use 'finite'")
        objective = make_objective("finite", settings["max-pieces"] or None, episodic=True)
    else:
        objective = make_objective(settings["objective"], settings.get("horizon"), settings["discount"],
                                   settings["termination"], episodic=problem == "env")
    if settings["baseline"] == "value" and problem != "env":
        raise ValueError("baseline: 'value' fits V on feature observations; it is for environments")
    estimator = EstimatorSettings(settings["estimator"], settings["baseline"], settings["metric"], settings["beta"],
                                  settings["metric-scale"], settings["gae-lambda"],
                                  bool(settings.get("centre-advantages", False)),
                                  settings.get("truncation") or "end")
    reduction = Reduction(objective, estimator, critic=method if method in ("enac", "nac") else None,
                          start_features=settings["enac-start-features"], critic_lambda=settings["critic-lambda"])
    if method == "nac":
        objective.bellman_factor()  # refuses the finite horizon with the reason
    rule, size = parse_step(settings["step"])
    default_rule, default_size = parse_step(option_default("step", problem))
    return objective, reduction, Update(
        make_direction(method, settings["solver"], settings["damping"], cg_tolerance(settings), settings["max-iter"],
                       relative_damping(settings), bool(settings.get("cg-truncated", False))),
        make_step_rule(rule or default_rule, size or default_size, settings["max-kl"],  # type: ignore
                       settings["max-backtracks"], settings["shrink"]),
        damped_length=bool(settings.get("damped-length", False)))


def _model_run(settings: dict[str, Any]) -> RunParts:
    from covariant.exact.finite import objective_value
    from covariant.models import load_model
    from covariant.policies.memory import finite_policy
    from covariant.samplers.finite import FiniteModelSampler
    model, policy = finite_policy(settings["policy"], load_model(settings["model"]), settings["scale"])
    objective, reduction, update = _common(settings)
    horizon = settings["horizon"] or objective.sampling_horizon()
    sampler = FiniteModelSampler(model, horizon, objective.continuation(), settings["kernel"])
    theta0 = np.zeros(policy.n_params) if settings["theta"] is None else parse_theta(
        settings["theta"], policy.n_params, f"{settings['policy']} on {model.n_observations} observations × "
        f"{model.n_actions} actions")
    # None e.g. for the average reward once the chain splits into several recurrent classes
    exact = _or_none(lambda theta: objective_value(model, policy, theta, objective))
    return RunParts("model", policy, theta0, _source(sampler, settings, reduction), update, objective,
                    settings["iterations"], settings["seed"],
                    _fingerprint(model.transitions, model.rewards, model.start, model.observation_matrix),
                    model.name, exact_value=None if settings["no-exact"] else exact)


def _env_run(settings: dict[str, Any]) -> RunParts:
    from covariant.gym.features import features_need_scales, make_features
    from covariant.policies.gaussian import LinearGaussianPolicy
    from covariant.policies.softmax import LinearSoftmaxFeaturePolicy
    from covariant.samplers.gym import make_env_sampler, make_vector_env, observation_moments
    env_id, kwargs = settings["env"], dict(settings["env-kwargs"] or {})
    if settings["objective"] == "average":
        raise ValueError("objective: environments are episodic here; use 'finite' or 'discounted'")
    if settings["objective"] == "discounted" and settings["termination"] == "geometric":
        # the sampler runs each episode to its end; it cannot stop paths with probability 1 − γ
        raise ValueError("termination: environments end episodes themselves; use 'horizon'")
    from covariant.value import parse_value_function
    if settings["network-dtype"] != "float64" and str(settings.get("policy") or "linear") == "linear" \
            and parse_value_function(settings["value-function"])[0] == "linear":
        raise ValueError(f"network-dtype: '{settings['network-dtype']}' sets the type of an mlp policy or value "
                         "function; this run has neither (policy linear, value-function "
                         f"{settings['value-function']})")
    probe = make_vector_env(env_id, 1, None, kwargs)
    try:
        space = probe.single_observation_space
        if getattr(space, "shape", None) is None or len(space.shape) != 1:
            raise ValueError(f"env: '{env_id}' has observation space {space}; a 1-D Box is needed")
        obs_dim = int(space.shape[0])
    finally:
        probe.close()
    feature_rng = np.random.Generator(StreamKey(settings["seed"], (FEATURES,)).bit_generator())
    pilot = StreamKey(settings["seed"], (OBSERVATION_PILOT,))
    centres, scales = (observation_moments(env_id, kwargs, PILOT_STEPS, pilot)
                       if features_need_scales(settings["features"]) else (None, None))
    features = make_features(settings["features"], obs_dim, feature_rng, bias=settings["bias"], scales=scales,
                             centres=centres)
    sampler = make_env_sampler(env_id, features, settings["num-envs"], settings["horizon"], kwargs,
                               rollout=settings["rollout"])
    if settings["objective"] == "finite" and settings["horizon"] is None:
        settings = {**settings, "horizon": sampler.horizon}
    objective, reduction, update = _common(settings)
    k, learn = features.n_features, not settings["fixed-std"]
    reduction = _with_value_function(reduction, settings, k, sampler.horizon)
    kind, hidden = _policy_kind(settings)
    normalised = settings["policy-inputs"] == "normalised"
    if normalised:
        _check_normalised_inputs(settings, kind)
    if kind == "mlp":
        policy, theta0 = _mlp_policy(settings, sampler, k, hidden)
    elif sampler.discrete:
        policy = LinearSoftmaxFeaturePolicy(k, sampler.n_actions, scale=settings["scale"])
    else:
        policy = LinearGaussianPolicy(k, sampler.n_actions, mean_scale=settings["mean-scale"],
                                      log_std_scale=settings["log-std-scale"], learn_std=learn,
                                      fixed_log_std=settings["init-log-std"])
    if kind == "linear":
        theta0 = np.zeros(policy.n_params)
        if learn and not sampler.discrete:
            theta0[policy.n_mean_params:] = settings["init-log-std"] / settings["log-std-scale"]
    if settings["truncation"] == "bootstrap" and getattr(sampler, "compiled_for", lambda _: False)(policy):
        raise ValueError(f"truncation: 'bootstrap' reads V at each cut path's final observation, which the compiled "
                         f"{env_id} rollout does not keep; use rollout 'gymnasium'")
    if kind == "mlp" and _is_saved_policy(settings["theta"]):
        theta0 = _saved_theta(settings["theta"], policy)
    elif settings["theta"] is not None:
        theta0 = parse_theta(settings["theta"], policy.n_params, f"the {type(policy).__name__}")

    # Evaluations step copies of their own where the batches' copies carry episodes on (batch-end continue): played
    # on those, an evaluation would reset the episodes the next batch steps on. Keyed, their episodes are the same.
    continuing = settings.get("batch-end") == "continue" and hasattr(sampler, "share")
    evaluator = sampler.share(sampler.num_envs) if continuing else sampler

    def play(theta: NDArray[np.float64], key: StreamKey) -> dict[str, Any]:
        batch = evaluator.sample(policy, theta, settings["eval-episodes"], key, greedy=settings["eval-greedy"])
        returns = batch.returns()
        return {"mean_return": float(returns.mean()),
                "stderr": float(returns.std(ddof=1) / math.sqrt(returns.size)) if returns.size > 1 else None,
                "min_return": float(returns.min()), "episodes": int(returns.size), "steps": batch.n_steps}

    moments = None
    if normalised:  # the pilot's moments (count, mean, sum of squared deviations) start the running ones
        mean, std = observation_moments(env_id, kwargs, PILOT_STEPS, pilot)
        moments = (PILOT_STEPS, mean, std ** 2 * PILOT_STEPS)
    source = _source(sampler, settings, reduction, moments)
    if normalised and settings["theta"] is None:  # the initialization's weights are meant for inputs of unit scale
        theta0 = policy.input_coordinates(*source.input_scale()).forward(theta0)
    exact = None if settings["no-exact"] else _lqr_value(env_id, kwargs, features, policy, objective)
    own = {"evaluation_sampler": evaluator} if evaluator is not sampler else {}  # closed with the parts
    parts = RunParts("env", policy, theta0, source, update, objective, settings["iterations"], settings["seed"],
                     _fingerprint(env_id, kwargs, settings["features"], settings["bias"], settings["seed"],
                                  *([] if kind == "linear" else [settings["policy"], settings["activation"]])), env_id,
                     exact_value=exact, extra={"features": features, **own})
    return _evaluated(parts, settings, play)


def _with_value_function(reduction: Reduction, settings: dict[str, Any], n_features: int,
                         horizon: int) -> Reduction:
    """``reduction`` with the learned V of ``value-function`` (:mod:`covariant.value`) when it names a network, its
    weights initialised from the stream (seed, (VALUE_NETWORK,)) and its time input t/``horizon`` (the episode cap;
    none with ``truncation = bootstrap``); unchanged for the linear V."""
    from covariant.value import parse_value_function
    spec = settings["value-function"]
    kind, hidden = parse_value_function(spec)
    if kind == "linear" and settings["truncation"] == "bootstrap" and settings["baseline"] == "value":
        raise ValueError("truncation: 'bootstrap' reads a learned V at the final observations; the linear V is "
                         "fitted on each batch's own paths only; use value-function mlp:…")
    if kind == "linear":
        _refuse_network_value_settings(settings, "value-function is 'linear'")
        return reduction
    if settings["baseline"] != "value":
        raise ValueError(f"value-function: '{spec}' is the model of baseline 'value'; the baseline is "
                         f"'{settings['baseline']}'")
    import torch

    from covariant.value import NetworkValue
    torch.set_num_threads(settings["torch-threads"])
    seed = int(np.random.Generator(StreamKey(settings["seed"], (VALUE_NETWORK,)).bit_generator()).integers(2**63))
    # continued past the time limit (truncation bootstrap) the value is the state's alone: no time input
    time_scale = None if settings["truncation"] == "bootstrap" else horizon
    value = NetworkValue(n_features, hidden, settings["activation"], settings["value-epochs"], settings["value-lr"],
                         settings["value-minibatch"], seed=seed, time_scale=time_scale, dtype=settings["network-dtype"],
                         targets=settings["value-targets"], adam=settings["value-adam"],
                         inputs=settings["value-inputs"])
    return dataclasses.replace(reduction, value_function=value)


NETWORK_VALUE_SETTINGS = ("value-epochs", "value-lr", "value-minibatch", "value-targets", "value-adam",
                          "value-inputs")
"""The options that set the network V of ``value-function mlp:…`` and nothing else (README, "Neural-network
policies")."""


def _refuse_network_value_settings(settings: dict[str, Any], reason: str) -> None:
    """Refuse, by name, a network-V option set away from its default where no network V is fitted (``reason``
    says why): the setting would otherwise be ignored without a word. A default value passes, so a run's saved
    settings (every option written out) are accepted back."""
    for name in NETWORK_VALUE_SETTINGS:
        unset = option_default(name, "env")
        if settings.get(name, unset) != unset:
            raise ValueError(f"{name}: sets the network V of value-function mlp:…, and {reason}; "
                             "drop it or use value-function mlp:…")


def _policy_kind(settings: dict[str, Any]) -> tuple[str, tuple[int, ...]]:
    """The ``policy`` setting as (kind, hidden widths), checked before anything heavy is imported."""
    spec = str(settings.get("policy") or "linear")
    if spec == "linear":
        return "linear", ()
    kind, hidden = parse_policy_spec(spec)  # the spec alone: torch is not imported
    for name in ("scale", "mean-scale", "log-std-scale"):
        if settings[name] != 1.0:
            raise ValueError(f"{name}: scales the linear policy's parameters; '{spec}' has no such scale")
    if settings["gather"] == "statistics" and settings["metric"] == "per-step":
        raise ValueError(f"metric: the per-step metric of '{spec}' is matrix-free and needs every step; gather "
                         "'paths', or use metric 'algorithm1'")
    return kind, hidden


NETWORK_RELATIVE_DAMPING = 1e-4
"""The default ρ of a network policy's per-step metric (``relative-damping``): δ = ρ·λ_max(G) (README, "Neural-network
policies"). That metric, Σ_t w_t J_tᵀ F_head J_t, has g in its range, but its nonzero spectrum spans more than twelve
decades (a network's directions through the small output layer, near-collinear per-step Jacobians), so undamped CG
stalls at a relative residual near 1e-3 however long it runs; ρ = 1e-4 caps the condition number of G + δI at about
1e4, and CG then reaches tol 1e-10 in a few dozen products, whatever the metric's normalisation."""


CG_TOL = 1e-10
"""The default ``tol`` (CG's relative residual) when the metric's products are float64."""

FLOAT32_CG_TOL = 1e-4
"""The default ``tol`` with ``network-dtype = float32``. A float32 product carries about 7 significant digits, and the
true relative residual of CG on a network's damped metric levels off near 1e-6 (measured on Pendulum-v1 with a 64-64
network, README "Neural-network policies"), so 1e-10 is never reached and every step would be refused as unconverged;
1e-4 leaves a margin of 100 above that floor and is still ten times tighter than the MuJoCo recipe's 1e-3."""

FLOAT32_MIN_TOL = 1e-6
"""The smallest ``tol`` accepted with ``network-dtype = float32`` (:data:`FLOAT32_CG_TOL`)."""


def cg_tolerance(settings: dict[str, Any]) -> float:
    """The ``tol`` setting, or its default for the networks' dtype (:data:`CG_TOL`, :data:`FLOAT32_CG_TOL`); a
    ValueError naming ``tol`` for one below what float32 products reach (:data:`FLOAT32_MIN_TOL`)."""
    float32 = settings.get("network-dtype") == "float32"
    given = settings.get("tol")
    if given is None:
        return FLOAT32_CG_TOL if float32 else CG_TOL
    if float32 and given < FLOAT32_MIN_TOL:
        raise ValueError(f"tol: {given:g} is below what CG reaches with float32 products (about {FLOAT32_MIN_TOL:g}); "
                         f"use tol >= {FLOAT32_MIN_TOL:g}, or network-dtype float64")
    return float(given)


def relative_damping(settings: dict[str, Any]) -> float:
    """The ``relative-damping`` setting, or its default: :data:`NETWORK_RELATIVE_DAMPING` for the natural direction on
    a network policy's per-step metric with no absolute damping, else 0."""
    given = settings.get("relative-damping")
    if given is not None:
        return float(given)
    network = settings["problem"] == "env" and str(settings.get("policy") or "linear") != "linear"
    return NETWORK_RELATIVE_DAMPING if (network and settings["metric"] == "per-step"
                                        and settings["method"] == "natural" and settings["damping"] == 0) else 0.0


def _mlp_policy(settings: dict[str, Any], sampler: Any, k: int, hidden: tuple[int, ...]) -> tuple[Any, Any]:
    """An MLP policy for the sampler's action space, its weights initialized from the stream (seed, (NETWORK,))."""
    import torch

    from covariant.policies.neural import make_mlp_policy
    torch.set_num_threads(settings["torch-threads"])
    init_seed = int(np.random.Generator(StreamKey(settings["seed"], (NETWORK,)).bit_generator()).integers(2**63))
    return make_mlp_policy(k, sampler.discrete, sampler.n_actions, hidden, settings["activation"],
                           learn_std=not settings["fixed-std"], init_log_std=settings["init-log-std"], seed=init_seed,
                           dtype=settings["network-dtype"])


def _is_saved_policy(value: Any) -> bool:
    path = Path(str(value)) if isinstance(value, (str, Path)) else None
    return path is not None and (path.name == "policy.json" or _exists(path / "policy.json", file=True))


def _saved_theta(value: Any, policy: Any) -> NDArray[np.float64]:
    """θ₀ from a network saved by a run (its folder or policy.json), which must have this run's architecture."""
    from covariant.policies.neural import load_policy
    saved, theta = load_policy(value)
    # θ is kept in float64 whatever the network computes in, so a network saved in one dtype starts a run in another
    if {**saved.spec(), "dtype": policy.dtype} != policy.spec():
        raise ValueError(f"theta: '{value}' holds {saved.spec()}, this run builds {policy.spec()}")
    return theta


def _lqr_value(env_id: str, kwargs: dict[str, Any], features: Any, policy: Any,
               objective: Objective) -> Callable[[NDArray[np.float64]], float | None] | None:
    """θ ↦ exact J when the environment is an LQR with a linear Gaussian over φ(x) = x, else None."""
    from covariant.exact.lqr import kakade_lqr, lqr_value
    from covariant.gym.features import IdentityFeatures
    from covariant.policies.gaussian import LinearGaussianPolicy
    if env_id != "covariant/LQR-v0" or not isinstance(policy, LinearGaussianPolicy) \
            or not isinstance(features, IdentityFeatures) or features.bias:
        return None
    problem = kwargs.get("problem") or kakade_lqr()
    return _or_none(lambda theta: lqr_value(problem, policy, theta)) if problem.objective() == objective else None


def _tetris_run(settings: dict[str, Any]) -> RunParts:
    from covariant.samplers.tetris import TetrisSampler
    from covariant.tetris import committed_weights
    from covariant.tetris.board import parse_board_size
    from covariant.tetris.policy import GibbsPolicy
    objective, reduction, update = _common(settings)
    sampler = TetrisSampler(settings["features"], settings["board"], settings["max-pieces"])
    policy = GibbsPolicy(sampler.n_params)
    theta0 = np.zeros(policy.n_params) if settings["theta"] is None else parse_theta(
        settings["theta"], policy.n_params, f"{settings['features']} on a {sampler.board[0]}-wide board",
        committed_weights())
    eval_board = parse_board_size(settings["eval-board"] or settings["board"], "eval-board")

    def play(theta: NDArray[np.float64], key: StreamKey) -> dict[str, Any]:
        s = sampler.play(theta, settings["eval-episodes"], key, board=eval_board, greedy=settings["eval-greedy"],
                         max_pieces=settings["eval-max-pieces"])
        return {"mean_return": s["mean_lines"], "stderr": s["stderr_lines"],
                "median_return": s["median_lines"], "max_return": s["max_lines"], "episodes": s["games"],
                "pieces": s["pieces"], "truncated_games": s["truncated_games"],
                "board": f"{eval_board[0]}x{eval_board[1]}"}

    parts = RunParts("tetris", policy, theta0, _source(sampler, settings, reduction), update, objective,
                     settings["iterations"], settings["seed"],
                     _fingerprint(settings["features"], settings["board"], settings["max-pieces"]),
                     problem_label(settings))
    return _evaluated(parts, settings, play)


def build_run(settings: dict[str, Any]) -> RunParts:
    """The parts of a run from resolved settings (:func:`covariant.config.resolve`)."""
    builders = {"model": _model_run, "env": _env_run, "tetris": _tetris_run}
    return builders[settings["problem"]](settings)
