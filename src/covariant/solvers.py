"""Linear solvers for the natural direction G x = ∇J (paper §2.4).

The direction of record is the minimum-norm G⁺∇J, or (G + εI)⁻¹∇J when the caller asks for damping ε > 0
(:mod:`covariant.metric`). :func:`solve` computes it by one of several methods and returns a :class:`SolveResult`
carrying the direction, the method actually used, and an honest relative residual ‖(G + εI)x − ∇J‖ / ‖∇J‖
computed with the metric's own ``matvec``. Methods (``SOLVER_METHODS``): ``"pinv"`` (:func:`solve_pinv`, exact,
through the metric's own :meth:`~covariant.metric.Metric.solve`), ``"cholesky"`` (:func:`solve_cholesky`, needs
G + εI positive definite; reports failure with ``converged=False`` and x = 0 rather than raising), ``"cg"``
(:func:`solve_cg`, matrix-free), ``"woodbury"`` (:func:`solve_woodbury`, the N×N dual of a
:class:`ScoreMatrixMetric`, fast when N ≪ n) and ``"auto"`` (:func:`choose_method`).

Direct methods (pinv, cholesky, woodbury) report ``iterations=None``. A direct solve is ``converged`` unless it
failed outright, or — for a damped (hence non-singular, consistent) system — its relative residual exceeds
:data:`DIRECT_RESIDUAL_LIMIT`, which flags precision lost to a damping far below the metric's scale. With damping 0
a large residual from ``"pinv"`` is not a failure: it measures how far ∇J lies outside the range of G, and x is
still the minimum-norm least-squares solution of record.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from covariant.metric import (DEFAULT_RTOL, MAX_DENSE_DIM, BlockDiagonalMetric, DenseMetric, KroneckerBlockMetric,
                              Metric, RowsMetric, ScoreMatrixMetric)

__all__ = ["AUTO_DENSE_MAX_DIM", "AUTO_WOODBURY_MAX_SAMPLES", "CG_MAX_ITER_CAP", "DEFAULT_RTOL",
           "DIRECT_RESIDUAL_LIMIT", "SOLVER_METHODS", "SolveResult", "choose_method", "default_cg_max_iter",
           "largest_eigenvalue", "relative_residual", "solve", "solve_cg", "solve_cholesky", "solve_pinv", "solve_woodbury"]

SOLVER_METHODS: tuple[str, ...] = ("auto", "pinv", "cholesky", "cg", "woodbury")
"""The accepted values of ``method``."""

AUTO_DENSE_MAX_DIM = 4000
"""``"auto"`` uses an exact dense eigen-solve only up to this many parameters (an n×n eigh is O(n³))."""

AUTO_WOODBURY_MAX_SAMPLES = 5000
"""``"auto"`` uses the N×N dual solve of a score-matrix metric only up to this many rows N."""

CG_MAX_ITER_CAP = 1000
"""Default CG iteration limit is min(10·n, CG_MAX_ITER_CAP); pass ``max_iter`` to go further."""

DIRECT_RESIDUAL_LIMIT = 1e-6
"""A damped direct solve whose relative residual exceeds this is reported as not converged."""

_CG_TOL_KEYWORD = "rtol" if "rtol" in inspect.signature(scipy.sparse.linalg.cg).parameters else "tol"
_NOT_PD = "metric + damping is not positive definite; increase damping"


@dataclass(frozen=True, eq=False)
class SolveResult:
    """The outcome of :func:`solve`.

    Attributes:
        x: the solution (zeros when a direct factorization failed; never NaN).
        method: the method actually used (``"auto"`` is resolved to a concrete method).
        residual: ‖(G + damping·I)x − g‖ / max(‖g‖, tiny), computed with the metric's ``matvec``.
        iterations: CG iterations taken; ``None`` for direct methods.
        converged: whether the method succeeded (see the module docstring for direct methods).
        message: empty when fine, otherwise what went wrong.
        damping: the δ of the system solved, (G + δI)x = g (0: the minimum-norm G⁺g).
        truncated: CG reached its iteration limit with a finite iterate (``converged`` is then False): x is the
            truncated-CG direction, the minimiser of the quadratic over the Krylov space of that many iterations.
    """

    x: NDArray[np.float64]
    method: str
    residual: float
    iterations: int | None
    converged: bool
    message: str = ""
    damping: float = 0.0
    truncated: bool = False


def relative_residual(metric: Metric, x: NDArray[np.float64], g: NDArray[np.float64], damping: float) -> float:
    """‖(G + damping·I)x − g‖ / max(‖g‖, tiny), with G applied through ``metric.matvec``."""
    r = metric.matvec(x) + damping * x - g
    return float(np.linalg.norm(r) / max(float(np.linalg.norm(g)), np.finfo(np.float64).tiny))


# --- Methods. Each returns (x, iterations, failure message or "") and leaves the residual to `solve`. ----------

_Outcome = tuple[NDArray[np.float64], int | None, str]


def solve_pinv(metric: Metric, g: NDArray[np.float64], damping: float = 0.0, rtol: float = DEFAULT_RTOL) -> _Outcome:
    """Exact natural direction G⁺g (damping 0) or (G + damping·I)⁻¹g via an eigen-solve (§2.4).

    This delegates to ``metric.solve`` (block-wise for a block-diagonal metric, the N×N dual for a score matrix), but
    a :class:`ScoreMatrixMetric` with N > n rows (n ≤ MAX_DENSE_DIM) is solved through its cheaper n×n dense form,
    with the same answer (same non-zero spectrum, same ``rtol``).
    """
    if isinstance(metric, ScoreMatrixMetric) and metric.n_samples > metric.dim and metric.dim <= MAX_DENSE_DIM:
        metric = DenseMetric(metric.to_dense())
    return metric.solve(g, damping=damping, rtol=rtol), None, ""


def _pivot_problem(factor: NDArray[np.float64], matrix: NDArray[np.float64], rtol: float) -> bool:
    """True if some squared Cholesky pivot of ``factor`` is ≤ rtol × the largest diagonal entry of its ``matrix``.

    Every squared pivot l_ii² is at least λ_min, and the largest diagonal entry is at most λ_max, so this flags a
    matrix only when λ_min/λ_max ≤ rtol: numerically singular at the pseudo-inverse's threshold.
    """
    top = np.max(np.diagonal(matrix, 0, -2, -1), axis=-1, keepdims=True)
    return bool(np.any(np.diagonal(factor, 0, -2, -1) ** 2 <= rtol * top))


def solve_cholesky(metric: Metric, g: NDArray[np.float64], damping: float = 0.0,
                   rtol: float = DEFAULT_RTOL) -> _Outcome:
    """Natural direction (G + damping·I)⁻¹g by Cholesky factorization (§2.4's G⁻¹∇J).

    Needs G + damping·I positive definite: with damping 0 the metric itself must be, otherwise the minimum-norm G⁺∇J
    of record needs ``"pinv"``. A block-diagonal metric is factored block by block (batched). If the factorization
    fails, or a pivot shows the matrix is singular to working precision (condition ≥ 1/rtol), x = 0 is returned with
    a message; this never raises for a numerical failure.
    """
    block = isinstance(metric, BlockDiagonalMetric)
    if block:
        A = metric.blocks + damping * np.eye(metric.block_size)
    else:
        A = metric.to_dense()
        A[np.diag_indices_from(A)] += damping
    try:
        L = np.linalg.cholesky(A) if block else scipy.linalg.cho_factor(A, lower=True, check_finite=False)[0]
    except np.linalg.LinAlgError:
        return np.zeros_like(g), None, _NOT_PD
    if (block or A.shape[0]) and _pivot_problem(L, A, rtol):
        return np.zeros_like(g), None, _NOT_PD + " (singular to working precision)"
    if block:  # L is triangular: forward substitution up to pivoting order
        y = np.linalg.solve(L, g.reshape(metric.n_blocks, metric.block_size, 1))
        x = np.linalg.solve(np.swapaxes(L, -1, -2), y).reshape(-1)
    else:
        x = scipy.linalg.cho_solve((L, True), g, check_finite=False)
    if not np.all(np.isfinite(x)):
        return np.zeros_like(g), None, _NOT_PD + " (the solve overflowed)"
    return x, None, ""


CG_LIMIT_REACHED = "CG did not converge"
"""The start of CG's message when it stopped at its iteration limit (:attr:`SolveResult.truncated`)."""


def default_cg_max_iter(n: int) -> int:
    """The default CG iteration limit: min(10·n, CG_MAX_ITER_CAP), at least 1."""
    return max(1, min(10 * n, CG_MAX_ITER_CAP))


def solve_cg(metric: Metric, g: NDArray[np.float64], damping: float = 0.0, tol: float = 1e-10,
             max_iter: int | None = None) -> _Outcome:
    """Natural direction (G + damping·I)⁻¹g by matrix-free conjugate gradient (§2.4), using only ``metric.matvec``.

    ``tol`` is relative to ‖g‖; ``max_iter`` defaults to :func:`default_cg_max_iter`. Started from 0 on a consistent
    singular system (g in the range of G, damping 0) the iterates stay in the range of G, so CG converges to the
    minimum-norm G⁺g of record (in exact arithmetic). On an inconsistent singular system it cannot converge, and says
    so.
    """
    n = metric.dim
    maxiter = default_cg_max_iter(n) if max_iter is None else max_iter

    def matvec(v: NDArray[np.float64]) -> NDArray[np.float64]:
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        return metric.matvec(v) + damping * v

    op = scipy.sparse.linalg.LinearOperator((n, n), matvec=matvec, dtype=np.float64)
    count = [0]
    kwargs = {_CG_TOL_KEYWORD: tol, "atol": 0.0, "maxiter": maxiter, "callback": lambda _xk: count.append(0)}
    x, info = scipy.sparse.linalg.cg(op, g, **kwargs)
    x, k = np.asarray(x, dtype=np.float64).reshape(-1), len(count) - 1
    if not np.all(np.isfinite(x)):
        return np.zeros_like(g), k, f"CG broke down after {k} iterations (non-finite iterate)"
    return x, k, "" if info == 0 else f"{CG_LIMIT_REACHED} in {k} iterations"


def solve_woodbury(metric: Metric, g: NDArray[np.float64], damping: float = 0.0,
                   rtol: float = DEFAULT_RTOL) -> _Outcome:
    """Natural direction for G = c·SᵀS/N through the N×N dual problem (§2.4; fast when N ≪ n).

    With damping ε > 0, by the Woodbury identity (c·SᵀS/N + εI)⁻¹g = (g − Sᵀ(Nε/c·I + S Sᵀ)⁻¹ S g)/ε, with the N×N
    system solved by Cholesky. With damping 0 it is the minimum-norm G⁺g of record, from the dual
    eigendecomposition in ``metric.solve``. Cost O(N²n + N³); never forms an n×n matrix. The subtraction loses about
    log10(‖G‖/ε) digits, which shows in the residual when ε is tiny relative to the metric's scale.
    """
    if isinstance(metric, RowsMetric):  # a matrix-free path metric: the dual problem needs its rows
        metric = metric.score_matrix()
    if not isinstance(metric, ScoreMatrixMetric):
        raise ValueError(f"method: 'woodbury' needs a ScoreMatrixMetric (G = c·SᵀS/N), got {type(metric).__name__}; "
                         "use 'pinv', 'cholesky' or 'cg'")
    if damping == 0.0:
        return metric.solve(g, damping=0.0, rtol=rtol), None, ""
    S = metric.scores
    K = S @ S.T
    K[np.diag_indices_from(K)] += metric.n_samples * damping / metric.scale
    try:
        c, lower = scipy.linalg.cho_factor(K, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return np.zeros_like(g), None, _NOT_PD + " (the N×N dual matrix failed to factor)"
    x = (g - S.T @ scipy.linalg.cho_solve((c, lower), S @ g, check_finite=False)) / damping
    if not np.all(np.isfinite(x)):
        return np.zeros_like(g), None, _NOT_PD + " (the dual solve overflowed)"
    return x, None, ""


# --- Dispatch ------------------------------------------------------------------------------------------------

def choose_method(metric: Metric) -> str:
    """The method ``"auto"`` uses for ``metric``: ``"pinv"`` (block-wise, exact) for a :class:`BlockDiagonalMetric`
    or a :class:`KroneckerBlockMetric`;
    ``"woodbury"`` for a :class:`ScoreMatrixMetric` of N ≤ n rows with N ≤ AUTO_WOODBURY_MAX_SAMPLES (5000); else
    ``"pinv"`` (a dense eigen-solve, the n×n dense form of a score matrix, or another metric's own exact ``solve``)
    if n ≤ AUTO_DENSE_MAX_DIM (4000), else ``"cg"``."""
    n = metric.dim
    if isinstance(metric, (BlockDiagonalMetric, KroneckerBlockMetric)):  # exact and cheap at any size
        return "pinv"
    if getattr(metric, "matrix_free", False):  # a Fisher-vector product (covariant.policies.neural): no dense form
        return "woodbury" if isinstance(metric, RowsMetric) and metric.n_samples <= min(n, AUTO_WOODBURY_MAX_SAMPLES) \
            else "cg"
    if isinstance(metric, ScoreMatrixMetric) and metric.n_samples <= min(n, AUTO_WOODBURY_MAX_SAMPLES):
        return "woodbury"
    return "pinv" if n <= AUTO_DENSE_MAX_DIM else "cg"


def _check_positive_finite(value: float, name: str, allow_zero: bool) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: must be a number, got {value!r}") from exc
    if not (np.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        raise ValueError(f"{name}: must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def solve(metric: Metric, gradient: ArrayLike, method: str = "auto", damping: float = 0.0, tol: float = 1e-10,
          max_iter: int | None = None, rtol: float = DEFAULT_RTOL) -> SolveResult:
    """Solve G x = ∇J for the natural direction (§2.4): G⁺∇J, or (G + damping·I)⁻¹∇J when damping > 0.

    Args:
        gradient: ∇J, shape (n,), finite.
        method: one of :data:`SOLVER_METHODS`; ``"auto"`` follows :func:`choose_method`.
        damping: ε ≥ 0 added to the diagonal.
        tol: CG's relative residual tolerance (CG only); > 0.
        max_iter: CG's iteration limit (CG only); default min(10·n, CG_MAX_ITER_CAP).
        rtol: eigenvalues ≤ rtol·λ_max count as zero (pinv, woodbury with damping 0); also the Cholesky
            singularity threshold.

    Returns:
        A :class:`SolveResult`. Numerical failures are reported in it (``converged=False`` and a message), never
        raised; invalid arguments raise ``ValueError`` naming the argument.
    """
    if not isinstance(metric, Metric):
        raise TypeError(f"metric: expected a covariant.metric.Metric, got {type(metric).__name__}")
    if not isinstance(method, str) or method not in SOLVER_METHODS:
        raise ValueError(f"method: must be one of {', '.join(map(repr, SOLVER_METHODS))}; got {method!r}")
    damping = _check_positive_finite(damping, "damping", allow_zero=True)
    tol = _check_positive_finite(tol, "tol", allow_zero=False)
    rtol = _check_positive_finite(rtol, "rtol", allow_zero=True)
    if max_iter is not None:
        if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
            raise ValueError(f"max_iter: must be an integer >= 1 or None, got {max_iter!r}")
        max_iter = int(max_iter)
    g = np.array(gradient, dtype=np.float64)
    if g.shape != (metric.dim,):
        raise ValueError(f"gradient: expected shape ({metric.dim},), got {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("gradient: contains non-finite values")

    used = choose_method(metric) if method == "auto" else method
    if used == "cg":
        x, iterations, message = solve_cg(metric, g, damping, tol, max_iter)
    else:
        direct = {"pinv": solve_pinv, "cholesky": solve_cholesky, "woodbury": solve_woodbury}[used]
        x, iterations, message = direct(metric, g, damping, rtol)
    residual = relative_residual(metric, x, g, damping)
    truncated = used == "cg" and message.startswith(CG_LIMIT_REACHED)
    if used == "cg":  # a method failed iff its message is not empty
        if not message and residual > 10 * tol:
            message = f"CG stopped after {iterations} iterations with a true residual above 10·tol"
        if message:
            message = f"{message} (relative residual {residual:.1e})"
    elif not message and damping > 0 and residual > DIRECT_RESIDUAL_LIMIT:
        message = (f"{used}: relative residual {residual:.1e} exceeds {DIRECT_RESIDUAL_LIMIT:g}; precision was lost "
                   "(damping is tiny relative to the metric's scale); try method='pinv'")
    return SolveResult(x=x, method=used, residual=residual, iterations=iterations, converged=not message,
                       message=message, damping=damping, truncated=truncated)


def largest_eigenvalue(metric: Metric, start: ArrayLike | None = None, rtol: float = 1e-3) -> float:
    """λ_max(G) of a symmetric positive semi-definite metric, from its ``matvec`` only: Lanczos (ARPACK's ``eigsh``)
    started from ``start`` (default: a vector of ones), so deterministic; to relative accuracy about ``rtol``. It
    sets the scale of a relative damping δ = ρ·λ_max (:class:`covariant.updates.Vanilla`), which bounds the
    condition number of G + δI by 1 + 1/ρ whatever G's normalisation. Tiny metrics (n ≤ 3) are solved densely."""
    n = metric.dim
    if n <= 3:
        dense = np.column_stack([metric.matvec(e) for e in np.eye(n)])
        return float(max(np.linalg.eigvalsh((dense + dense.T) / 2).max(), 0.0))
    v0 = np.ones(n) if start is None else np.asarray(start, dtype=np.float64).reshape(n)
    if not np.any(v0) or not np.all(np.isfinite(v0)):
        v0 = np.ones(n)
    op = scipy.sparse.linalg.LinearOperator((n, n), matvec=lambda v: metric.matvec(np.asarray(v).reshape(-1)),
                                            dtype=np.float64)
    for v in (v0, np.ones(n)):
        try:
            values = scipy.sparse.linalg.eigsh(op, k=1, which="LA", v0=v, tol=rtol, ncv=min(n - 1, 20),
                                               return_eigenvectors=False)
        except scipy.sparse.linalg.ArpackNoConvergence as exc:  # keep the best Ritz value found
            values = exc.eigenvalues
        except scipy.sparse.linalg.ArpackError:  # G v = 0 (ARPACK's "starting vector is zero"): try ones
            continue
        return float(max(np.max(values), 0.0)) if len(values) else 0.0
    return 0.0
