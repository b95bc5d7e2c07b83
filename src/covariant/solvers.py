"""Linear solvers for the natural direction G x = ∇J (paper §2.4).

The covariant step is the steepest-ascent direction of J measured in the metric G, G⁻¹∇J (§2.4). Policy metrics
are often singular, so the project's convention is the minimum-norm solution G⁺∇J, and (G + εI)⁻¹∇J only when the
caller asks for damping ε > 0. This module offers several ways of computing that direction, all behind
:func:`solve`, which returns a :class:`SolveResult` carrying the direction, the method actually used, and an honest
relative residual ‖(G + εI)x − ∇J‖ / ‖∇J‖ computed with the metric's own ``matvec``.

Methods (``SOLVER_METHODS``):

* ``"pinv"`` — exact minimum-norm least squares (damping 0) or exact damped solve via the metric's own
  :meth:`~covariant.metric.Metric.solve` (block-wise for :class:`BlockDiagonalMetric`, the N×N dual problem for
  :class:`ScoreMatrixMetric`; for a score matrix with more rows than columns the n×n dense form is cheaper and is
  used instead);
* ``"cholesky"`` — Cholesky factorization of G + εI (block by block for :class:`BlockDiagonalMetric`); needs
  G + εI positive definite, and reports failure (``converged=False``, x = 0) rather than raising when it is not;
* ``"cg"`` — matrix-free conjugate gradient on G + εI using only ``metric.matvec``;
* ``"woodbury"`` — the dual (Woodbury) solve for a :class:`ScoreMatrixMetric` G = c·SᵀS/N, working with the N×N
  matrix S Sᵀ only; the fast route when N ≪ n;
* ``"auto"`` — picks one of the above (see :func:`choose_method`).

Direct methods (pinv, cholesky, woodbury) report ``iterations=None``. A direct solve is ``converged`` unless it
failed outright, or — for a damped (hence non-singular, consistent) system — its relative residual exceeds
:data:`DIRECT_RESIDUAL_LIMIT`, which flags precision lost to a damping far below the metric's scale. With damping 0
a large residual from ``"pinv"`` is not a failure: it measures how far ∇J lies outside the range of G, and x is
still the minimum-norm least-squares solution of record.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from covariant.metric import (
    DEFAULT_RTOL,
    MAX_DENSE_DIM,
    BlockDiagonalMetric,
    DenseMetric,
    Metric,
    ScoreMatrixMetric,
)

__all__ = [
    "AUTO_DENSE_MAX_DIM",
    "AUTO_WOODBURY_MAX_SAMPLES",
    "CG_MAX_ITER_CAP",
    "DEFAULT_RTOL",
    "DIRECT_RESIDUAL_LIMIT",
    "SOLVER_METHODS",
    "SolveResult",
    "choose_method",
    "default_cg_max_iter",
    "relative_residual",
    "solve",
    "solve_cg",
    "solve_cholesky",
    "solve_pinv",
    "solve_woodbury",
]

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

_TINY = np.finfo(np.float64).tiny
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
    """

    x: NDArray[np.float64]
    method: str
    residual: float
    iterations: int | None
    converged: bool
    message: str = ""


def relative_residual(metric: Metric, x: NDArray[np.float64], g: NDArray[np.float64], damping: float) -> float:
    """‖(G + damping·I)x − g‖ / max(‖g‖, tiny), with G applied through ``metric.matvec``."""
    r = metric.matvec(x) + damping * x - g
    return float(np.linalg.norm(r) / max(float(np.linalg.norm(g)), _TINY))


# ----------------------------------------------------------------------------------------------------------------
# Methods. Each returns (x, iterations, failure message or "") and leaves the residual to `solve`.
# ----------------------------------------------------------------------------------------------------------------

_Outcome = tuple[NDArray[np.float64], Optional[int], str]


def solve_pinv(metric: Metric, g: NDArray[np.float64], damping: float = 0.0,
               rtol: float = DEFAULT_RTOL) -> _Outcome:
    """Exact natural direction G⁺g (damping 0) or (G + damping·I)⁻¹g via an eigen-solve (§2.4).

    The minimum-norm solution G⁺∇J is the project's convention for a singular metric. This delegates to
    ``metric.solve`` (block-wise for a block-diagonal metric, the N×N dual problem for a score matrix), except that a
    :class:`ScoreMatrixMetric` with more rows than columns (N > n, n ≤ MAX_DENSE_DIM) is solved through its n×n
    dense form, which is cheaper than the N×N dual; the answer is the same (same non-zero spectrum, same ``rtol``).
    """
    if isinstance(metric, ScoreMatrixMetric) and metric.n_samples > metric.dim and metric.dim <= MAX_DENSE_DIM:
        return DenseMetric(metric.to_dense()).solve(g, damping=damping, rtol=rtol), None, ""
    return metric.solve(g, damping=damping, rtol=rtol), None, ""


def _pivot_problem(diag_factor: NDArray[np.float64], diag_matrix: NDArray[np.float64], rtol: float) -> bool:
    """True if some squared Cholesky pivot is ≤ rtol × the largest diagonal entry of its matrix.

    Every squared pivot l_ii² is at least λ_min, and the largest diagonal entry is at most λ_max, so this flags a
    matrix only when λ_min/λ_max ≤ rtol: numerically singular at the pseudo-inverse's threshold.
    """
    top = np.max(diag_matrix, axis=-1, keepdims=True)
    return bool(np.any(diag_factor ** 2 <= rtol * top))


def solve_cholesky(metric: Metric, g: NDArray[np.float64], damping: float = 0.0,
                   rtol: float = DEFAULT_RTOL) -> _Outcome:
    """Natural direction (G + damping·I)⁻¹g by Cholesky factorization (§2.4's G⁻¹∇J).

    Needs G + damping·I positive definite: with damping 0 the metric itself must be, otherwise the minimum-norm G⁺∇J
    of record needs ``"pinv"``. A block-diagonal metric is factored block by block (batched). If the factorization
    fails, or a pivot shows the matrix is singular to working precision (condition ≥ 1/rtol), x = 0 is returned with
    a message; this never raises for a numerical failure.
    """
    if isinstance(metric, BlockDiagonalMetric):
        k = metric.block_size
        A = metric.blocks + damping * np.eye(k)
        try:
            L = np.linalg.cholesky(A)
        except np.linalg.LinAlgError:
            return np.zeros_like(g), None, _NOT_PD
        if _pivot_problem(np.diagonal(L, axis1=-2, axis2=-1), np.diagonal(A, axis1=-2, axis2=-1), rtol):
            return np.zeros_like(g), None, _NOT_PD + " (singular to working precision)"
        rhs = g.reshape(metric.n_blocks, k, 1)
        y = np.linalg.solve(L, rhs)  # L is triangular: forward substitution up to pivoting order
        x = np.linalg.solve(np.swapaxes(L, -1, -2), y).reshape(-1)
    else:
        A = metric.to_dense()
        A[np.diag_indices_from(A)] += damping
        try:
            c, lower = scipy.linalg.cho_factor(A, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return np.zeros_like(g), None, _NOT_PD
        if A.shape[0] and _pivot_problem(np.diag(c), np.diag(A), rtol):
            return np.zeros_like(g), None, _NOT_PD + " (singular to working precision)"
        x = scipy.linalg.cho_solve((c, lower), g, check_finite=False)
    if not np.all(np.isfinite(x)):
        return np.zeros_like(g), None, _NOT_PD + " (the solve overflowed)"
    return x, None, ""


def default_cg_max_iter(n: int) -> int:
    """The default CG iteration limit: min(10·n, CG_MAX_ITER_CAP), at least 1."""
    return max(1, min(10 * n, CG_MAX_ITER_CAP))


def solve_cg(metric: Metric, g: NDArray[np.float64], damping: float = 0.0, tol: float = 1e-10,
             max_iter: int | None = None) -> _Outcome:
    """Natural direction (G + damping·I)⁻¹g by matrix-free conjugate gradient (§2.4), using only ``metric.matvec``.

    ``tol`` is relative to ‖g‖; ``max_iter`` defaults to :func:`default_cg_max_iter`. Started from 0 on a consistent
    singular system (g in the range of G, damping 0) the iterates stay in the range of G, so CG converges to the
    minimum-norm G⁺g of record (in exact arithmetic). On an inconsistent singular system it cannot converge, and says
    so. The iteration count is taken from scipy's callback.
    """
    n = metric.dim
    maxiter = default_cg_max_iter(n) if max_iter is None else max_iter

    def matvec(v: NDArray[np.float64]) -> NDArray[np.float64]:
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        return metric.matvec(v) + damping * v

    op = scipy.sparse.linalg.LinearOperator((n, n), matvec=matvec, dtype=np.float64)
    count = [0]

    def callback(_xk: NDArray[np.float64]) -> None:
        count[0] += 1

    kwargs = {_CG_TOL_KEYWORD: tol, "atol": 0.0, "maxiter": maxiter, "callback": callback}
    x, info = scipy.sparse.linalg.cg(op, g, **kwargs)
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(x)):
        return np.zeros_like(g), count[0], f"CG broke down after {count[0]} iterations (non-finite iterate)"
    message = "" if info == 0 else f"CG did not converge in {count[0]} iterations"
    return x, count[0], message


def solve_woodbury(metric: Metric, g: NDArray[np.float64], damping: float = 0.0,
                   rtol: float = DEFAULT_RTOL) -> _Outcome:
    """Natural direction for G = c·SᵀS/N through the N×N dual problem (§2.4; fast when N ≪ n).

    With damping ε > 0, by the Woodbury identity (c·SᵀS/N + εI)⁻¹g = (g − Sᵀ(Nε/c·I + S Sᵀ)⁻¹ S g)/ε, with the N×N
    system solved by Cholesky. With damping 0 it is the minimum-norm G⁺g of record, from the dual
    eigendecomposition in ``metric.solve``. Cost O(N²n + N³); never forms an n×n matrix. The subtraction loses about
    log10(‖G‖/ε) digits, which shows in the residual when ε is tiny relative to the metric's scale.
    """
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
    y = scipy.linalg.cho_solve((c, lower), S @ g, check_finite=False)
    x = (g - S.T @ y) / damping
    if not np.all(np.isfinite(x)):
        return np.zeros_like(g), None, _NOT_PD + " (the dual solve overflowed)"
    return x, None, ""


# ----------------------------------------------------------------------------------------------------------------
# Dispatch
# ----------------------------------------------------------------------------------------------------------------

def choose_method(metric: Metric) -> str:
    """The method ``"auto"`` uses for ``metric``:

    * :class:`BlockDiagonalMetric` → ``"pinv"`` (block-wise, exact);
    * :class:`DenseMetric` → ``"pinv"`` if n ≤ AUTO_DENSE_MAX_DIM (4000), else ``"cg"``;
    * :class:`ScoreMatrixMetric` (N rows, n columns) → ``"woodbury"`` if N ≤ n and N ≤ AUTO_WOODBURY_MAX_SAMPLES
      (5000); else ``"pinv"`` on the n×n dense form if n ≤ AUTO_DENSE_MAX_DIM; else ``"cg"``;
    * any other :class:`Metric` → ``"pinv"`` (its own exact ``solve``) if n ≤ AUTO_DENSE_MAX_DIM, else ``"cg"``.
    """
    n = metric.dim
    if isinstance(metric, BlockDiagonalMetric):
        return "pinv"
    if isinstance(metric, ScoreMatrixMetric):
        N = metric.n_samples
        if N <= n and N <= AUTO_WOODBURY_MAX_SAMPLES:
            return "woodbury"
        return "pinv" if n <= AUTO_DENSE_MAX_DIM else "cg"
    return "pinv" if n <= AUTO_DENSE_MAX_DIM else "cg"


def _check_positive_finite(value: float, name: str, allow_zero: bool) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: must be a number, got {value!r}") from exc
    ok = np.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: must be a finite number {bound}, got {value!r}")
    return v


def solve(metric: Metric, gradient: ArrayLike, method: str = "auto", damping: float = 0.0, tol: float = 1e-10,
          max_iter: int | None = None, rtol: float = DEFAULT_RTOL) -> SolveResult:
    """Solve G x = ∇J for the natural direction (§2.4): G⁺∇J, or (G + damping·I)⁻¹∇J when damping > 0.

    Args:
        metric: the metric G.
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
    runners: dict[str, Callable[[], _Outcome]] = {
        "pinv": lambda: solve_pinv(metric, g, damping, rtol),
        "cholesky": lambda: solve_cholesky(metric, g, damping, rtol),
        "cg": lambda: solve_cg(metric, g, damping, tol, max_iter),
        "woodbury": lambda: solve_woodbury(metric, g, damping, rtol),
    }
    x, iterations, message = runners[used]()
    residual = relative_residual(metric, x, g, damping)
    converged = message == ""
    if used == "cg":
        if converged and residual > 10 * tol:
            converged = False
            message = f"CG stopped after {iterations} iterations with a true residual above 10·tol"
        if not converged:
            message = f"{message} (relative residual {residual:.1e})"
    elif converged and damping > 0 and residual > DIRECT_RESIDUAL_LIMIT:
        converged = False
        message = (f"{used}: relative residual {residual:.1e} exceeds {DIRECT_RESIDUAL_LIMIT:g}; precision was lost "
                   "(damping is tiny relative to the metric's scale); try method='pinv'")
    return SolveResult(x=x, method=used, residual=residual, iterations=iterations, converged=converged,
                       message=message)
