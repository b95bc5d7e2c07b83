"""Tests for covariant.solvers: every method against numpy's pseudo-inverse / solve, honest failure reports."""

from __future__ import annotations

import numpy as np
import pytest

from covariant.metric import (BlockDiagonalMetric, DenseMetric, KroneckerBlockMetric, Metric, RowsMetric,
                             ScoreMatrixMetric)
from covariant.solvers import SOLVER_METHODS, SolveResult, choose_method, solve


def psd(rng: np.random.Generator, n: int, rank: int | None = None) -> np.ndarray:
    """A well-conditioned PSD matrix of the given rank (full rank by default): non-zero eigenvalues in [1, 3]."""
    rank = n if rank is None else rank
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    evals = np.zeros(n)
    evals[:rank] = rng.uniform(1.0, 3.0, rank)
    return (Q * evals) @ Q.T


def reference(G: np.ndarray, g: np.ndarray, damping: float) -> np.ndarray:
    if damping > 0:
        return np.linalg.solve(G + damping * np.eye(len(g)), g)
    return np.linalg.pinv(G, rcond=1e-10, hermitian=True) @ g


def independent_residual(G: np.ndarray, x: np.ndarray, g: np.ndarray, damping: float) -> float:
    return float(np.linalg.norm(G @ x + damping * x - g) / np.linalg.norm(g))


def make_metrics():
    """(id, metric, dense G, is_full_rank) for every representation, singular and not."""
    rng = np.random.default_rng(7)
    out = [
        ("dense-full", DenseMetric(psd(rng, 12)), True),
        ("dense-singular", DenseMetric(psd(rng, 12, rank=7)), False),
        ("block-full", BlockDiagonalMetric(np.stack([psd(rng, 3) for _ in range(4)])), True),
        ("block-singular", BlockDiagonalMetric(np.stack([psd(rng, 3, rank=r) for r in (3, 2, 1, 3)])), False),
        # N < n: rank N, singular. Scores with orthonormal-ish rows keep the spectrum well conditioned.
        ("score-wide", ScoreMatrixMetric(rng.standard_normal((6, 40)), scale=0.5), False),
        # N > n: full rank with overwhelming probability.
        ("score-tall", ScoreMatrixMetric(rng.standard_normal((60, 8)), scale=2.0), True),
    ]
    return [(name, m, m.to_dense(), full) for name, m, full in out]


METRICS = make_metrics()
IDS = [name for name, *_ in METRICS]


def methods_for(metric, damping: float, full_rank: bool) -> list[str]:
    methods = ["auto", "pinv", "cg"]
    if damping > 0 or full_rank:
        methods.append("cholesky")
    if isinstance(metric, ScoreMatrixMetric):
        methods.append("woodbury")
    return methods


@pytest.mark.parametrize("damping", [0.0, 1e-2, 0.5])
@pytest.mark.parametrize("name, metric, G, full_rank", METRICS, ids=IDS)
def test_all_methods_agree_with_numpy(name, metric, G, full_rank, damping):
    rng = np.random.default_rng(11)
    n = metric.dim
    if full_rank or damping > 0:
        g = rng.standard_normal(n)
    else:
        g = G @ rng.standard_normal(n)  # consistent singular system, so CG can reach the min-norm solution
    want = reference(G, g, damping)
    for method in methods_for(metric, damping, full_rank):
        result = solve(metric, g, method=method, damping=damping, tol=1e-12)
        assert isinstance(result, SolveResult)
        assert result.method in SOLVER_METHODS and result.method != "auto"
        assert result.converged, (method, result.message)
        assert result.message == ""
        np.testing.assert_allclose(result.x, want, rtol=1e-7, atol=1e-9 * np.linalg.norm(want), err_msg=method)
        assert result.residual == pytest.approx(independent_residual(G, result.x, g, damping), rel=1e-6, abs=1e-13)
        assert result.residual < 1e-9
        if result.method == "cg":
            assert isinstance(result.iterations, int) and result.iterations >= 1
        else:
            assert result.iterations is None


@pytest.mark.parametrize("name, metric, G, full_rank", [m for m in METRICS if not m[3]], ids=[m[0] for m in
                                                                                             METRICS if not m[3]])
def test_minimum_norm_on_inconsistent_singular_system(name, metric, G, full_rank):
    """Exact methods give G⁺g for g outside the range; the residual then is the least-squares residual."""
    g = np.random.default_rng(3).standard_normal(metric.dim)
    want = reference(G, g, 0.0)
    for method in ["pinv", "auto"] + (["woodbury"] if isinstance(metric, ScoreMatrixMetric) else []):
        result = solve(metric, g, method=method)
        assert result.converged and result.message == ""
        np.testing.assert_allclose(result.x, want, rtol=1e-8, atol=1e-10)
        expected = independent_residual(G, want, g, 0.0)
        assert expected > 0.1
        assert result.residual == pytest.approx(expected, rel=1e-8)


def test_cg_reports_non_convergence_honestly():
    rng = np.random.default_rng(5)
    n = 60
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    G = (Q * np.logspace(0, 5, n)) @ Q.T  # condition 1e5
    g = rng.standard_normal(n)
    result = solve(DenseMetric(G), g, method="cg", max_iter=3)
    assert result.method == "cg"
    assert result.converged is False
    assert result.iterations == 3
    assert "did not converge in 3 iterations" in result.message
    assert "relative residual" in result.message
    assert result.residual > 1e-3
    assert result.residual == pytest.approx(independent_residual(G, result.x, g, 0.0), rel=1e-8)
    assert np.all(np.isfinite(result.x))
    # …and with room to work it does converge, to np.linalg.solve's answer
    full = solve(DenseMetric(G), g, method="cg", tol=1e-9, max_iter=5000)
    assert full.converged, full.message
    np.testing.assert_allclose(full.x, np.linalg.solve(G, g), rtol=1e-5)


def test_truncated_cg_is_the_krylov_minimiser():
    """CG stopped at K iterations (``truncated``) gives the minimiser of ½xᵀ(G + δI)x − gᵀx over the Krylov space
    span{g, Ag, …, A^(K−1)g}, A = G + δI (Hestenes & Stiefel) — computed here from an orthonormal basis of that space,
    independently of CG's recurrences."""
    rng = np.random.default_rng(11)
    n, damping = 40, 0.3
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    G = (Q * np.logspace(-2, 3, n)) @ Q.T
    g = rng.standard_normal(n)
    A = G + damping * np.eye(n)
    for K in (1, 3, 6):
        result = solve(DenseMetric(G), g, method="cg", damping=damping, max_iter=K)
        assert result.truncated and not result.converged and result.iterations == K
        krylov = np.column_stack([np.linalg.matrix_power(A, j) @ g for j in range(K)])
        V, _ = np.linalg.qr(krylov)
        expected = V @ np.linalg.solve(V.T @ A @ V, V.T @ g)
        np.testing.assert_allclose(result.x, expected, rtol=1e-7, atol=1e-10)
    done = solve(DenseMetric(G), g, method="cg", damping=damping, tol=1e-10, max_iter=5000)
    assert done.converged and not done.truncated
    assert not solve(DenseMetric(G), g, method="pinv", damping=damping).truncated


def test_cg_converges_to_min_norm_on_consistent_singular_system():
    rng = np.random.default_rng(9)
    S = rng.standard_normal((10, 50))
    metric = ScoreMatrixMetric(S)
    G = metric.to_dense()
    g = G @ rng.standard_normal(50)
    result = solve(metric, g, method="cg", tol=1e-12)
    assert result.converged, result.message
    assert result.iterations <= 50
    np.testing.assert_allclose(result.x, np.linalg.pinv(G, rcond=1e-10, hermitian=True) @ g, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("metric", [DenseMetric([[1.0, 1.0], [1.0, 1.0]]),
                                    DenseMetric(psd(np.random.default_rng(1), 10, rank=4)),
                                    BlockDiagonalMetric([[[1.0, 0.0], [0.0, 2.0]], [[1.0, 1.0], [1.0, 1.0]]]),
                                    ScoreMatrixMetric(np.random.default_rng(2).standard_normal((3, 9)))],
                         ids=["dense-exact", "dense-roundoff", "block", "score"])
def test_cholesky_on_singular_metric_reports_failure(metric):
    g = np.ones(metric.dim)
    result = solve(metric, g, method="cholesky", damping=0.0)
    assert result.method == "cholesky"
    assert result.converged is False
    assert "not positive definite" in result.message and "increase damping" in result.message
    assert np.all(result.x == 0.0)
    assert not np.any(np.isnan(result.x))
    assert result.residual == pytest.approx(1.0)
    # a little damping fixes it
    assert solve(metric, g, method="cholesky", damping=1e-3).converged


def test_cholesky_indefinite_with_damping():
    metric = DenseMetric(np.diag([1.0, -1.0, 2.0]))  # not a valid metric, but must not raise
    result = solve(metric, np.ones(3), method="cholesky", damping=0.5)
    assert not result.converged and "increase damping" in result.message and np.all(result.x == 0)


def test_zero_gradient():
    metric = DenseMetric(psd(np.random.default_rng(0), 5))
    for method in ("pinv", "cholesky", "cg"):
        result = solve(metric, np.zeros(5), method=method)
        assert result.converged and result.residual == 0.0 and np.all(result.x == 0)


def test_auto_rule():
    rng = np.random.default_rng(0)
    assert choose_method(BlockDiagonalMetric(np.stack([np.eye(2)] * 3))) == "pinv"
    assert choose_method(DenseMetric(np.eye(4))) == "pinv"
    assert choose_method(ScoreMatrixMetric(rng.standard_normal((3, 10)))) == "woodbury"
    assert choose_method(ScoreMatrixMetric(rng.standard_normal((10, 10)))) == "woodbury"
    assert choose_method(ScoreMatrixMetric(rng.standard_normal((11, 10)))) == "pinv"
    assert choose_method(ScoreMatrixMetric(np.zeros((2, 4001)) + 1.0)) == "woodbury"
    assert choose_method(ScoreMatrixMetric(np.ones((4002, 4001)))) == "cg"


class _Rows(RowsMetric):
    """A matrix-free c·ZᵀZ/N that gives its rows on demand (as a network's path metric does)."""

    matrix_free = True

    def __init__(self, Z):
        self._explicit = ScoreMatrixMetric(Z)
        self.n_samples = Z.shape[0]

    @property
    def dim(self):
        return self._explicit.dim

    def matvec(self, v):
        return self._explicit.matvec(v)

    def to_dense(self):
        raise AssertionError("a matrix-free metric is never made dense here")

    def solve(self, g, damping=0.0, rtol=1e-12):
        return self._explicit.solve(g, damping, rtol)

    def scaled(self, factor):
        raise NotImplementedError

    def score_matrix(self):
        return self._explicit


class _LooksLikeRows(Metric):
    """A matrix-free Metric with a ``score_matrix`` attribute, but not a RowsMetric."""

    matrix_free = True

    def __init__(self, Z):
        self._rows = _Rows(Z)
        self.n_samples = Z.shape[0]
        self.score_matrix = self._rows.score_matrix

    @property
    def dim(self):
        return self._rows.dim

    def matvec(self, v):
        return self._rows.matvec(v)

    def to_dense(self):
        return self._rows._explicit.to_dense()

    def solve(self, g, damping=0.0, rtol=1e-12):
        return self._rows.solve(g, damping, rtol)

    def scaled(self, factor):
        raise NotImplementedError


def test_a_rows_metric_is_solved_in_its_dual_and_attribute_names_do_not_dispatch():
    """A :class:`RowsMetric` (matrix-free, rows on demand) goes to the Woodbury dual solve, which equals the dense
    pseudo-inverse; a matrix-free metric that merely has a ``score_matrix`` attribute goes to CG."""
    rng = np.random.default_rng(3)
    Z, g = rng.standard_normal((4, 9)), rng.standard_normal(9)
    rows = _Rows(Z)
    assert choose_method(rows) == "woodbury" and choose_method(_LooksLikeRows(Z)) == "cg"
    result = solve(rows, g, damping=0.1)
    np.testing.assert_allclose(result.x, np.linalg.solve(Z.T @ Z / 4 + 0.1 * np.eye(9), g), rtol=1e-10)
    exact = solve(rows, g)
    np.testing.assert_allclose(exact.x, np.linalg.pinv(Z.T @ Z / 4, rcond=1e-12, hermitian=True) @ g, atol=1e-10)


def test_input_validation():
    metric = DenseMetric(np.eye(3))
    g = np.ones(3)
    with pytest.raises(ValueError, match="method") as info:
        solve(metric, g, method="lu")
    for name in SOLVER_METHODS:
        assert name in str(info.value)
    for bad in (-1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="damping"):
            solve(metric, g, damping=bad)
    for bad in (0.0, -1e-3, np.nan):
        with pytest.raises(ValueError, match="tol"):
            solve(metric, g, tol=bad)
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match="max_iter"):
            solve(metric, g, method="cg", max_iter=bad)
    with pytest.raises(ValueError, match="gradient"):
        solve(metric, np.ones(4))
    with pytest.raises(ValueError, match="gradient"):
        solve(metric, np.ones((3, 1)))
    with pytest.raises(ValueError, match="gradient"):
        solve(metric, np.array([1.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="woodbury"):
        solve(metric, g, method="woodbury")
    with pytest.raises(TypeError, match="metric"):
        solve(np.eye(3), g)


def test_result_is_frozen():
    result = solve(DenseMetric(np.eye(2)), np.ones(2))
    with pytest.raises(AttributeError):
        result.method = "cg"  # type: ignore[misc]


def test_largest_eigenvalue_by_lanczos_matches_the_dense_one():
    from covariant.solvers import largest_eigenvalue
    rng = np.random.default_rng(7)
    for n, rows in ((2, 5), (30, 50), (40, 10)):  # dense for tiny n; full rank; rank-deficient
        A = rng.standard_normal((rows, n))
        exact = np.linalg.eigvalsh(A.T @ A)[-1]
        assert largest_eigenvalue(DenseMetric(A.T @ A), start=rng.standard_normal(n)) == pytest.approx(exact, rel=1e-6)
    assert largest_eigenvalue(DenseMetric(np.zeros((6, 6)))) == 0.0
    null_start = np.eye(6)[0]  # G·start = 0: restarted from ones
    assert largest_eigenvalue(DenseMetric(np.diag([0.0, 0, 0, 0, 0, 3])), start=null_start) == pytest.approx(3.0)


# --- the Kronecker-block metric of a linear Gaussian policy ------------------------------------------------------

def _kronecker_case(k=7, m=3, rank=4, tail=2, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((k, rank))
    C = A @ A.T  # rank-deficient: the pseudo-inverse's zero threshold matters
    c, t = rng.uniform(0.2, 5.0, m), rng.uniform(0.5, 3.0, tail)
    dense = np.zeros((m * k + tail, m * k + tail))
    dense[:m * k, :m * k] = np.kron(np.diag(c), C)
    dense[m * k:, m * k:] = np.diag(t)
    return KroneckerBlockMetric(C, c, t), dense, rng


def test_kronecker_block_metric_is_the_kronecker_product_it_names():
    metric, dense, rng = _kronecker_case()
    np.testing.assert_array_equal(metric.to_dense(), dense)
    v = rng.standard_normal(metric.dim)
    np.testing.assert_allclose(metric.matvec(v), dense @ v, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(metric.scaled(2.5).to_dense(), 2.5 * dense, rtol=1e-15)
    assert metric.dim == 23 and choose_method(metric) == "pinv"


@pytest.mark.parametrize("damping", [0.0, 0.3])
def test_kronecker_block_solve_is_the_dense_pseudo_inverse(damping):
    """One eigen-solve of C gives what the dense eigen-solve of the whole matrix gives: the minimum-norm solution
    (C rank-deficient) or the damped one, to 1e-10; and it agrees with numpy's pinv independently."""
    metric, dense, rng = _kronecker_case()
    g = rng.standard_normal(metric.dim)
    ours = metric.solve(g, damping=damping)
    np.testing.assert_allclose(ours, DenseMetric(dense).solve(g, damping=damping), rtol=1e-10, atol=1e-12)
    reference = np.linalg.pinv(dense + damping * np.eye(metric.dim), rcond=1e-12, hermitian=True) @ g
    np.testing.assert_allclose(ours, reference, rtol=1e-9, atol=1e-11)
    result = solve(metric, g, damping=damping)
    assert result.method == "pinv" and result.converged
    np.testing.assert_allclose(result.x, ours, rtol=1e-15, atol=0)


def test_kronecker_block_metric_without_a_tail_and_bad_input():
    metric, dense, rng = _kronecker_case(tail=0)
    g = rng.standard_normal(metric.dim)
    np.testing.assert_allclose(metric.solve(g), DenseMetric(dense).solve(g), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="must be >= 0"):
        KroneckerBlockMetric(np.eye(2), [1.0, -1.0])
    with pytest.raises(ValueError, match="square"):
        KroneckerBlockMetric(np.ones((2, 3)), [1.0])
    with pytest.raises(ValueError, match="non-finite"):
        KroneckerBlockMetric(np.eye(2), [1.0], [np.nan])
    with pytest.raises(ValueError, match=r"gradient: expected shape \(21,\)"):
        metric.solve(np.ones(3))
