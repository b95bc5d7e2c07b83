"""Neural policies (covariant.policies.neural): scores, the exact Fisher-vector products, the path-space solve, saving.

Every product is checked against an independent computation on small float64 networks: a dense Fisher built from
per-sample gradients (torch.func.vmap of grad, exact expectations over the actions: the action set for a categorical
head, Gauss–Hermite quadrature — exact for the polynomial s sᵀ — for a Gaussian head), the KL-Hessian product by
double backpropagation, finite differences, and numpy's dense pseudo-inverse."""

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from covariant.policies.neural import (CategoricalHead, GaussianHead, GaussNewtonMetric, MLP, PathMetric,  # noqa: E402
                                       TorchPolicy, kl_hessian_operator, load_policy, load_theta,
                                       make_mlp_policy, parse_policy_spec, save_policy)
from covariant.solvers import choose_method, solve  # noqa: E402


def _module(kind, n_out, k=3):
    if kind == "mlp":
        return MLP(k, (5, 4), n_out, "tanh")
    torch.manual_seed(1)  # any torch.nn.Module: through torch.func.jvp / vjp
    return torch.nn.Sequential(torch.nn.Linear(k, 6), torch.nn.ELU(), torch.nn.Linear(6, n_out))


CASES = list(itertools.product(["mlp", "module"], ["categorical", "gaussian"]))


def _setup(kind, head_name, N=4, T=3, seed=0):
    """A small float64 policy at a random θ with paths of random features, actions drawn from it, and weights."""
    head = CategoricalHead(3) if head_name == "categorical" else GaussianHead(2, init_log_std=-0.3)
    policy = TorchPolicy(_module(kind, head.n_outputs), head, 3)
    rng = np.random.default_rng(seed)
    theta = policy.initial_theta() + 0.4 * rng.standard_normal(policy.n_params)
    x = rng.standard_normal((N, T, 3))
    a = policy.actions_from_uniforms(theta, x, rng.random((N, T, policy.uniforms_per_step)))
    w = rng.random((N, T)) + 0.1
    return policy, theta, x, a, w, rng


def _dense_fisher(policy, theta, x, w):
    """Σ_i w_i E_{a~π(·|x_i)}[s sᵀ] with s = ∇log π(a|x_i) from per-sample gradients, the expectation taken exactly."""
    F = np.zeros((policy.n_params, policy.n_params))
    if policy.discrete:
        A = policy.n_actions
        for a in range(A):
            s = policy.score(theta, x, np.full(x.shape[0], a))
            p = np.exp(policy.log_prob(theta, x, np.full(x.shape[0], a)))
            F += np.einsum("i,in,im->nm", w * p, s, s)
        return F
    nodes, weights = np.polynomial.hermite_e.hermegauss(4)  # ∫ f(z) φ(z) dz, exact for degree ≤ 7
    weights = weights / weights.sum()
    m = policy.action_dim
    mean = policy.mode(theta, x)
    sigma = np.exp(theta[policy.n_network_params:])
    for idx in itertools.product(range(len(nodes)), repeat=m):
        a = mean + sigma * nodes[list(idx)]
        s = policy.score(theta, x, a)
        F += np.prod(weights[list(idx)]) * np.einsum("i,in,im->nm", w, s, s)
    return F


@pytest.mark.parametrize("kind,head", CASES)
def test_scores_match_finite_differences_and_path_sums_match_steps(kind, head):
    policy, theta, x, a, w, rng = _setup(kind, head)
    S = policy.score(theta, x, a)
    assert S.shape == x.shape[:2] + (policy.n_params,)
    for j in rng.choice(policy.n_params, 6, replace=False):
        e = np.zeros(policy.n_params)
        e[j] = 1e-6
        fd = (policy.log_prob(theta + e, x, a) - policy.log_prob(theta - e, x, a)) / 2e-6
        np.testing.assert_allclose(S[..., j], fd, atol=1e-8)
    np.testing.assert_allclose(policy.path_score_sums(theta, x, a, w), np.einsum("it,itn->in", w, S), atol=1e-13)


@pytest.mark.parametrize("kind,head", CASES)
def test_gauss_newton_product_is_the_dense_fisher_and_the_kl_hessian(kind, head):
    """Gv = Jᵀ F_h J v equals the dense Σ w F(x) from per-sample gradients, and the double-backprop KL-Hessian product."""
    policy, theta, x, _, w, rng = _setup(kind, head)
    rows, wf = x.reshape(-1, 3), w.reshape(-1)
    G = policy.fisher_metric(theta, rows, wf)
    assert isinstance(G, GaussNewtonMetric) and choose_method(G) == "cg"
    dense = _dense_fisher(policy, theta, rows, wf)
    hvp = kl_hessian_operator(policy, theta, rows, wf)
    for _ in range(3):
        v = rng.standard_normal(policy.n_params)
        Gv = G.matvec(v)
        scale = np.abs(dense @ v).max()
        np.testing.assert_allclose(Gv, dense @ v, atol=1e-11 * scale)
        np.testing.assert_allclose(Gv, hvp(v), atol=1e-11 * scale)
    np.testing.assert_allclose(G.to_dense(), dense, atol=1e-11 * np.abs(dense).max())
    np.testing.assert_allclose(G.scaled(0.5).matvec(v), 0.5 * Gv, rtol=1e-12)
    kept = Gv.copy()  # the MLP's products reuse their hidden-layer buffers: an earlier result stays as it was
    G.matvec(rng.standard_normal(policy.n_params))
    np.testing.assert_array_equal(Gv, kept)


@pytest.mark.parametrize("kind,head", CASES)
def test_float32_products_are_the_float64_dense_fisher_to_float32_rounding(kind, head):
    """A float32 copy of the policy (``network-dtype float32``): its Gauss–Newton product, its path-metric product and
    its path score sums agree with the float64 dense Fisher / per-sample scores to float32's rounding (relative 1e-5
    of the product's scale; float32's ε is 6e-8), and come back as float64 arrays."""
    policy, theta, x, a, w, rng = _setup(kind, head)
    policy32 = TorchPolicy(policy.module, policy.head, 3, dtype="float32")
    rows, wf = x.reshape(-1, 3), w.reshape(-1)
    dense = _dense_fisher(policy, theta, rows, wf)
    G32 = policy32.fisher_metric(theta, rows, wf)
    Z = np.einsum("it,itn->in", w, policy.score(theta, x, a))
    P32 = policy32.path_metric(theta, x, a, w)
    for _ in range(3):
        v = rng.standard_normal(policy.n_params)
        Gv = G32.matvec(v)
        assert Gv.dtype == np.float64
        np.testing.assert_allclose(Gv, dense @ v, atol=1e-5 * np.abs(dense @ v).max())
        Pv = Z.T @ (Z @ v) / Z.shape[0]
        np.testing.assert_allclose(P32.matvec(v), Pv, atol=1e-5 * np.abs(Pv).max())
    Z32 = policy32.path_score_sums(theta, x, a, w)
    assert Z32.dtype == np.float64
    np.testing.assert_allclose(Z32, Z, atol=1e-5 * np.abs(Z).max())
    assert not np.array_equal(Z32, Z)  # computed in float32 indeed, not promoted


@pytest.mark.parametrize("kind,head", CASES)
def test_path_metric_product_is_algorithm1_from_per_sample_gradients(kind, head):
    """Gv = c Zᵀ(Zv)/N (one forward-mode and one backward product) equals the dense c ZᵀZ/N with Z from the
    per-step scores, and its square is the quadratic form."""
    policy, theta, x, a, w, rng = _setup(kind, head)
    P = policy.path_metric(theta, x, a, w, scale=2.5)
    Z = np.einsum("it,itn->in", w, policy.score(theta, x, a))
    dense = 2.5 * Z.T @ Z / Z.shape[0]
    v = rng.standard_normal(policy.n_params)
    np.testing.assert_allclose(P.matvec(v), dense @ v, atol=1e-12 * np.abs(dense @ v).max())
    assert P.quadratic(v) == pytest.approx(v @ dense @ v, rel=1e-11)
    assert isinstance(P, PathMetric) and P.n_samples == 4


@pytest.mark.parametrize("kind,head", CASES)
def test_woodbury_path_solve_is_the_minimum_norm_natural_gradient(kind, head):
    """N < n: the dual solve from the N×N Gram matrix equals the dense pseudo-inverse G⁺g to 1e-8, exactly in the
    row space, for a gradient that is not in it; with damping it is (G + δI)⁻¹g."""
    policy, theta, x, a, w, rng = _setup(kind, head, N=5, T=4)
    P = policy.path_metric(theta, x, a, w)
    Z = policy.path_score_sums(theta, x, a, w)
    dense = Z.T @ Z / 5
    assert P.n_samples < P.dim and choose_method(P) == "woodbury"
    g = rng.standard_normal(policy.n_params)
    result = solve(P, g)
    reference = np.linalg.pinv(dense, rcond=1e-12, hermitian=True) @ g
    assert result.method == "woodbury" and result.converged and result.iterations is None
    np.testing.assert_allclose(result.x, reference, atol=1e-8 * np.abs(reference).max())
    damped = solve(P, g, damping=0.1)
    np.testing.assert_allclose(damped.x, np.linalg.solve(dense + 0.1 * np.eye(policy.n_params), g), rtol=1e-9)


def test_cg_on_the_gauss_newton_metric_records_its_residual():
    """CG through scipy's LinearOperator on the matrix-free per-step metric: the damped solution to its tolerance,
    the residual and iterations recorded; too few iterations is reported as not converged."""
    policy, theta, x, _, w, rng = _setup("mlp", "categorical", N=6, T=5)
    G = policy.fisher_metric(theta, x.reshape(-1, 3), w.reshape(-1))
    g = rng.standard_normal(policy.n_params)
    reference = np.linalg.solve(_dense_fisher(policy, theta, x.reshape(-1, 3), w.reshape(-1))
                                + 0.05 * np.eye(policy.n_params), g)
    result = solve(G, g, damping=0.05, tol=1e-10)
    assert result.method == "cg" and result.converged and result.residual < 1e-9 and result.iterations > 1
    np.testing.assert_allclose(result.x, reference, rtol=1e-7, atol=1e-8 * np.abs(reference).max())
    short = solve(G, g, damping=0.05, max_iter=2)
    assert not short.converged and short.iterations == 2 and "did not converge" in short.message


@pytest.mark.parametrize("head", ["categorical", "gaussian"])
def test_sampling_kl_and_linearization(head):
    """Actions by inverse CDF / μ + σΦ⁻¹(u) match their distributions' moments; the KL's second-order term is
    ½ΔᵀFΔ; the layer-by-layer Jv of the MLP is the finite difference of h."""
    policy, theta, _, _, _, rng = _setup("mlp", head)
    x = np.tile(rng.standard_normal(3), (40000, 1))
    acts = policy.actions_from_uniforms(theta, x, rng.random((40000, policy.uniforms_per_step)))
    if head == "categorical":
        p = np.exp(policy.log_prob(theta, x[:3], np.arange(3)))
        assert p.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(np.bincount(acts, minlength=3) / 40000, p, atol=4 * np.sqrt(0.25 / 40000))
    else:
        sigma = np.exp(theta[policy.n_network_params:])
        np.testing.assert_allclose(acts.mean(axis=0), policy.mode(theta, x[:1])[0], atol=4 * sigma.max() / 200)
        np.testing.assert_allclose(acts.std(axis=0), sigma, rtol=0.02)
    d = rng.standard_normal(policy.n_params)
    F = _dense_fisher(policy, theta, x[:1], np.ones(1))
    for eps in (1e-3, 1e-4):
        kl = policy.kl(theta, theta + eps * d, x[:1])[0]
        assert kl == pytest.approx(0.5 * eps ** 2 * d @ F @ d, rel=30 * eps)
    lin = policy.linearize(theta, x[:2])
    fd = (policy._h(theta + 1e-6 * d, x[:2])[0] - policy._h(theta - 1e-6 * d, x[:2])[0]) / 2e-6
    np.testing.assert_allclose(lin.jvp(torch.as_tensor(d)).numpy(), fd, atol=1e-8)


@pytest.mark.parametrize("activation,dtype,head", list(itertools.product(["tanh", "relu", "sigmoid", "elu"],
                                                                         ["float64", "float32"],
                                                                         ["categorical", "gaussian-fixed",
                                                                          "gaussian"])))
def test_the_samplers_numpy_forward_is_the_torch_forward(activation, dtype, head):
    """The draws' h(θ, x) (numpy, :meth:`MLP.array_forward`) against torch's forward pass of the same module, to
    rounding; actions and modes from the bound sampler are those of h to the bit (a Gaussian head's draw reads μ and
    σ without assembling h), for batches of every shape it is given in turn; fixed σ enters h as the head says."""
    head_ = {"categorical": CategoricalHead(3), "gaussian-fixed": GaussianHead(2, learn_std=False, init_log_std=-0.7),
             "gaussian": GaussianHead(2, init_log_std=-0.4)}[head]
    policy = TorchPolicy(MLP(4, (6, 5), head_.n_outputs, activation), head_, 4, dtype=dtype)
    rng = np.random.default_rng(2)
    theta = policy.initial_theta() + 0.5 * rng.standard_normal(policy.n_params)
    x = 2.0 * rng.standard_normal((7, 3, 4))
    with torch.no_grad():
        expected = policy.head_params(policy._theta(theta), policy._rows(x)[0]).double().numpy().reshape(7, 3, -1)
    h = policy._h(theta, x)[0]
    np.testing.assert_allclose(h, expected, rtol=1e-6 if dtype == "float32" else 1e-13, atol=1e-6 if dtype ==
                               "float32" else 1e-14)
    u = rng.random((7, 3, policy.uniforms_per_step))
    draw, mode = policy.bind_sampler(theta), policy.bind_sampler(theta, greedy=True)
    for rows in (np.s_[:], np.s_[0], np.s_[2:4, 1], np.s_[:], np.s_[1:6]):  # shapes (7, 3), (3,), (2,), …
        assert draw(x[rows], u[rows]).tobytes() == policy.head.draw(h[rows], u[rows]).tobytes()
        assert mode(x[rows], u[rows]).tobytes() == policy.head.mode(h[rows]).tobytes()
    with pytest.raises(ValueError, match="observations: contain non-finite"):
        policy.bind_sampler(theta)(np.full((2, 4), np.nan), u[0, :2])


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_a_rows_draw_does_not_depend_on_the_rows_drawn_with_it(dtype):
    """A row's h(θ, x) — so its Gaussian draw — is the same bits alone, beside any other rows and at any place
    among them: a run's actions do not depend on how many copies are stepped together (docs/distributed.md). One
    BLAS product over all the rows rounds a lone row (gemv) and the odd last row unlike the others, which this fails
    on; the forward pass itself is checked against torch's above."""
    head = GaussianHead(3, init_log_std=-0.5)
    policy = TorchPolicy(MLP(11, (64, 64), head.n_outputs, "tanh"), head, 11, dtype=dtype)
    rng = np.random.default_rng(4)
    theta = policy.initial_theta() + 0.3 * rng.standard_normal(policy.n_params)
    x = rng.standard_normal((9, 11))
    u = rng.random((9, 3))
    draw = policy.bind_sampler(theta)
    alone = np.concatenate([draw(x[i:i + 1], u[i:i + 1]) for i in range(9)])
    for n in (2, 3, 4, 5, 8, 9):
        order = rng.permutation(9)[:n]
        together = draw(x[order], u[order])
        assert together.tobytes() == alone[order].tobytes(), n


@pytest.mark.parametrize("dtype,head", list(itertools.product(["float64", "float32"], ["categorical", "gaussian"])))
def test_kl_and_log_ratio_together_are_kl_and_log_prob_apart(dtype, head):
    """A step trial's KL and log-ratio from one forward pass per θ are the values :meth:`kl` and :meth:`log_prob`
    give apart, to the bit (so a run does not change with the joint form), and the log-ratio is 0 at θ' = θ."""
    head_ = CategoricalHead(3) if head == "categorical" else GaussianHead(2, init_log_std=-0.4)
    policy = TorchPolicy(MLP(4, (6, 5), head_.n_outputs), head_, 4, dtype=dtype)
    rng = np.random.default_rng(5)
    theta = policy.initial_theta() + 0.5 * rng.standard_normal(policy.n_params)
    new = theta + 0.1 * rng.standard_normal(policy.n_params)
    x = rng.standard_normal((5, 3, 4))
    a = policy.actions_from_uniforms(theta, x, rng.random((5, 3, policy.uniforms_per_step)))
    kl, ratio = policy.kl_and_log_ratio(theta, new, x, a)
    assert kl.shape == ratio.shape == (5, 3) and np.all(kl > 0)
    assert kl.tobytes() == policy.kl(theta, new, x).tobytes()
    assert ratio.tobytes() == (policy.log_prob(new, x, a) - policy.log_prob(theta, x, a)).tobytes()
    np.testing.assert_array_equal(policy.kl_and_log_ratio(theta, theta, x, a)[1], 0.0)


def test_float32_policy_agrees_with_float64():
    policy64, theta = make_mlp_policy(4, True, 2, (8, 8), seed=3)
    policy32 = TorchPolicy(policy64.module, policy64.head, 4, dtype="float32")
    x = np.random.default_rng(0).standard_normal((10, 4))
    lp64, lp32 = policy64.log_prob(theta, x, np.zeros(10, int)), policy32.log_prob(theta, x, np.zeros(10, int))
    np.testing.assert_allclose(lp32, lp64, atol=1e-5)
    assert policy64.n_params == 4 * 8 + 8 + 8 * 8 + 8 + 8 * 2 + 2


def test_bad_inputs_are_one_line_errors():
    with pytest.raises(ValueError, match=r"module: maps \(2, 3\) features to shape \(2, 4\), but the categorical head"):
        TorchPolicy(MLP(3, (4,), 4), CategoricalHead(3), 3)
    policy, theta = make_mlp_policy(3, False, 1, (4,), seed=0)
    with pytest.raises(ValueError, match="observations: contain non-finite"):
        policy.bind_sampler(theta)(np.array([[0.0, np.nan, 1.0]]), np.full((1, 1), 0.5))
    with pytest.raises(ValueError, match="activation: unknown 'swish'"):
        MLP(3, (4,), 2, "swish")
    with pytest.raises(ValueError, match="fisher|metric: a neural policy"):
        policy.fisher_rows(theta, np.zeros((1, 2, 3)), np.ones((1, 2)))
    assert parse_policy_spec("mlp:64,64") == ("mlp", (64, 64)) and parse_policy_spec("linear") == ("linear", ())
    for bad in ("mlp", "mlp:64,x", "mlp:0", "cnn:3", "linear:2"):
        with pytest.raises(ValueError, match="policy: "):
            parse_policy_spec(bad)


def test_a_users_module_that_does_not_fit_is_one_line_error():
    """A module whose input width, output shape or output type does not fit the head: a ValueError of one line naming
    the module, at construction (before any sampling); one whose actions do not fit the environment: at the
    sampler's check."""
    from covariant.gym.features import make_features
    from covariant.policies.neural import GaussianHead
    from covariant.samplers.gym import make_env_sampler

    class Pair(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(4, 2)

        def forward(self, x):
            return self.linear(x), x

    cases = [(torch.nn.Linear(5, 2), CategoricalHead(2), r"module: cannot map \(2, 4\) feature rows \(RuntimeError: "),
             (torch.nn.Linear(4, 3), GaussianHead(2), r"module: maps \(2, 4\) features to shape \(2, 3\), but the "
                                                      r"gaussian head needs \(2, 2\)"),
             (torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.Flatten(0)), CategoricalHead(3),
              r"module: maps \(2, 4\) features to shape \(12,\)"),
             (Pair(), CategoricalHead(2), "module: returns tuple, not a tensor")]
    for module, head, message in cases:
        with pytest.raises(ValueError, match=message) as caught:
            TorchPolicy(module, head, n_features=4)
        assert "\n" not in str(caught.value)
    sampler = make_env_sampler("CartPole-v1", make_features("identity", 4, np.random.default_rng(0)), 1, 5)
    try:
        with pytest.raises(ValueError, match="policy: has 3 action"):
            sampler.check_policy(TorchPolicy(torch.nn.Linear(4, 3), CategoricalHead(3), n_features=4))
    finally:
        sampler.close()


def test_save_and_load_round_trip_without_pickle(tmp_path):
    policy, theta = make_mlp_policy(4, False, 2, (6, 5), activation="relu", seed=1, init_log_std=-0.5)
    theta = theta + 0.1
    paths = save_policy(tmp_path, policy, theta)
    doc = json.loads(paths["policy"].read_text())
    assert doc["module"] == {"kind": "mlp", "hidden": [6, 5], "activation": "relu"} and doc["head"] == "gaussian"
    with np.load(paths["policy_arrays"], allow_pickle=False) as arrays:
        assert arrays["layers.0.weight"].shape == (6, 4) and arrays["head.log_std"].tolist() == [-0.4, -0.4]
    loaded, theta2 = load_policy(tmp_path)
    np.testing.assert_array_equal(theta2, theta)
    x, a = np.ones((3, 4)), np.zeros((3, 2))
    np.testing.assert_array_equal(loaded.log_prob(theta2, x, a), policy.log_prob(theta, x, a))
    blob = bytearray(paths["policy_arrays"].read_bytes())
    blob[-30] ^= 1
    paths["policy_arrays"].write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="does not match its SHA-256"):
        load_policy(tmp_path / "policy.json")


def test_load_theta_reads_theta_into_a_policy_already_built_and_checks_its_shapes(tmp_path):
    """load_theta (what Agent.load uses): the same θ as load_policy, into the given policy's layout; a policy of
    other sizes or another head is refused naming the parameter."""
    policy, theta = make_mlp_policy(4, False, 2, (6, 5), seed=1, init_log_std=-0.5)
    theta = theta + 0.25
    save_policy(tmp_path, policy, theta)
    np.testing.assert_array_equal(load_theta(tmp_path, policy), theta)
    np.testing.assert_array_equal(load_theta(tmp_path / "policy.json", policy), load_policy(tmp_path)[1])
    wider, _ = make_mlp_policy(4, False, 2, (7, 5), seed=1)
    with pytest.raises(ValueError, match=r"'layers.0.weight' has shape \(6, 4\)"):
        load_theta(tmp_path, wider)
    categorical, _ = make_mlp_policy(4, True, 2, (6, 5), seed=1)  # same layers but 2 logits and no log σ
    save_policy(tmp_path / "c", categorical, categorical.initial_theta())
    with pytest.raises(ValueError, match="'head.log_std' is not in"):
        load_theta(tmp_path / "c", policy)


def test_a_float32_policy_saves_its_dtype_and_its_float64_theta(tmp_path):
    """A float32 network keeps its dtype through save and load, and θ (float64 in the solvers) is saved unrounded."""
    policy64, theta = make_mlp_policy(4, True, 3, (6,), seed=2, dtype="float64")
    policy, same = make_mlp_policy(4, True, 3, (6,), seed=2, dtype="float32")
    np.testing.assert_array_equal(same, theta)  # the same θ₀ whatever the dtype
    theta = theta + np.random.default_rng(0).standard_normal(theta.size) * 1e-3
    assert not np.array_equal(theta.astype(np.float32).astype(np.float64), theta)
    save_policy(tmp_path, policy, theta)
    loaded, theta2 = load_policy(tmp_path)
    assert loaded.dtype == "float32" and json.loads((tmp_path / "policy.json").read_text())["dtype"] == "float32"
    assert theta2.dtype == np.float64 and theta2.tobytes() == theta.tobytes()
    x = np.random.default_rng(1).standard_normal((5, 4))
    np.testing.assert_array_equal(loaded.log_prob(theta2, x, np.arange(5) % 3), policy.log_prob(theta, x, np.arange(5) % 3))
    np.testing.assert_allclose(loaded.log_prob(theta2, x, np.arange(5) % 3),
                               policy64.log_prob(theta, x, np.arange(5) % 3), atol=1e-5)


def test_importing_covariant_does_not_import_torch():
    code = ("import sys, covariant, covariant.cli, covariant.problems, covariant.training, covariant.policies; "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
