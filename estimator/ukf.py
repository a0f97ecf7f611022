"""Scaled unscented transform and UKF core (Wan & van der Merwe), sigma points as rows.

- :class:`SigmaPoints`: scaled sigma points (alpha, beta, kappa), weights ``Wm``/``Wc``; points are the
  rows of a ``(2n+1, n)`` array: ``X[0] = x``, ``X[1:n+1] = x + gamma L^T``, ``X[n+1:] = x - gamma L^T``
  with ``P = L L^T`` (lower Cholesky) and ``gamma = sqrt(n + lambda)`` -- Lau et al. eqs. (23)-(24).
- process / measurement functions take the whole batch ``(2n+1, n)`` and return ``(2n+1, m)``.
- additive-noise form (:func:`predict_additive`, :func:`update_additive`) and augmented form
  (:func:`predict_augmented`, :func:`update_augmented`): the noise is appended to the state for the
  sigma points (eqs. (23)-(24): "P_i is the i-th column of the covariance matrix of the process and
  measurement noise terms, and the physical states").
- gains by Cholesky solve of S (never an explicit inverse); P symmetrised after every step; a failed
  factorisation (or a non-finite result) raises :class:`FilterFault` and leaves the caller's arrays
  untouched (every function returns new arrays).
- hooks ``mean_fn(X, Wm)`` and ``residual_fn(A, b)`` for states that are not plain vectors (quaternion).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dtrtri as _dtrtri

from estimator.types import FloatArray

__all__ = [
    "FilterFault",
    "MeanFn",
    "ResidualFn",
    "SigmaPoints",
    "UpdateResult",
    "cholesky_lower",
    "predict_additive",
    "predict_augmented",
    "solve_lower",
    "unscented_transform",
    "update_additive",
    "update_augmented",
    "update_from_points",
]

MeanFn = Callable[[FloatArray, FloatArray], FloatArray]
ResidualFn = Callable[[FloatArray, FloatArray], FloatArray]


class FilterFault(RuntimeError):
    """A covariance factorisation failed or produced non-finite numbers; the filter state is unchanged.

    ``where`` names the step ("predict", "update gnss_pos", ...). The caller decides (normally: reset
    from the latest good fix).
    """

    def __init__(self, where: str, detail: str = "") -> None:
        super().__init__(f"filter fault in {where}" + (f": {detail}" if detail else ""))
        self.where = where
        self.detail = detail


def solve_lower(L: FloatArray, b: FloatArray, *, trans: bool = False) -> FloatArray:
    """``L^-1 b`` (or ``L^-T b`` with ``trans``) for the small lower-triangular Cholesky factor L of S.

    numpy's LAPACK solve on the factor: scipy's ``dtrtrs``/``solve_triangular`` go through a
    multi-threaded BLAS-3 ``trsm`` whose thread hand-off costs milliseconds on a loaded 2-core
    machine (measured: 1.1 ms vs 0.1 ms per GNSS update), for a 6x6 system.
    """
    try:
        out = np.linalg.solve(L.T if trans else L, b)
    except np.linalg.LinAlgError as exc:
        raise FilterFault("triangular solve", "singular factor") from exc
    return cast(FloatArray, out)


def _inverse_lower(L: FloatArray, where: str) -> FloatArray:
    """``L^-1`` of a small lower-triangular Cholesky factor, or :class:`FilterFault`."""
    inv, info = _dtrtri(L, lower=1)
    if info != 0 or not np.isfinite(inv).all():
        raise FilterFault(where, "singular factor")
    return cast(FloatArray, inv)


def cholesky_lower(a: FloatArray, where: str) -> FloatArray:
    """Lower Cholesky factor of ``a`` or :class:`FilterFault` (never NaN)."""
    # LAPACK dpotrf directly (numpy.linalg.cholesky's wrapper costs more than the 19x19 factorisation).
    # ``a`` is symmetric, so its transpose (a Fortran-ordered view, no copy) is the same matrix.
    c, info = _dpotrf(a.T, lower=1, clean=1)
    if info != 0:
        raise FilterFault(where, "covariance not positive definite" if info > 0 else "bad covariance")
    if not math.isfinite(float(c[-1, -1])):  # NaN input propagates to the last pivot
        raise FilterFault(where, "non-finite covariance")
    return cast(FloatArray, c)


class SigmaPoints:
    """Scaled sigma points of van der Merwe: ``lambda = alpha^2 (n + kappa) - n``."""

    __slots__ = ("Wc", "Wm", "alpha", "beta", "gamma", "kappa", "lam", "n", "sqrt_Wc")

    def __init__(self, n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> None:
        if n < 1:
            raise ValueError("n must be >= 1")
        if not (alpha > 0.0 and np.isfinite(alpha) and np.isfinite(beta) and np.isfinite(kappa)):
            raise ValueError("alpha must be > 0, beta and kappa finite")
        lam = alpha * alpha * (n + kappa) - n
        if n + lam <= 0.0:
            raise ValueError("n + lambda must be > 0 (increase alpha or kappa)")
        self.n, self.alpha, self.beta, self.kappa, self.lam = n, alpha, beta, kappa, lam
        self.gamma = float(np.sqrt(n + lam))
        wm = np.full(2 * n + 1, 0.5 / (n + lam))
        wc = wm.copy()
        wm[0] = lam / (n + lam)
        wc[0] = lam / (n + lam) + (1.0 - alpha * alpha + beta)
        self.Wm: FloatArray = wm
        self.Wc: FloatArray = wc
        # with every Wc >= 0 (alpha = 1, beta >= 0) the covariance is A^T A with A = sqrt(Wc) dX:
        # one BLAS syrk, exactly symmetric, no separate symmetrisation needed
        self.sqrt_Wc: FloatArray | None = np.sqrt(wc)[:, None] if (wc >= 0.0).all() else None

    @property
    def num_points(self) -> int:
        return 2 * self.n + 1

    def points(self, x: FloatArray, P: FloatArray, where: str = "sigma points") -> FloatArray:
        """Rows ``(2n+1, n)`` of eqs. (23)-(24); a new array (safe to keep)."""
        L = cholesky_lower(P, where)
        gLt = self.gamma * L.T  # row i of L^T is column i of L: the i-th sigma direction
        n = self.n
        X = np.empty((2 * n + 1, n))
        X[0] = x
        np.add(x, gLt, out=X[1 : n + 1])
        np.subtract(x, gLt, out=X[n + 1 :])
        return X


def unscented_transform(
    Y: FloatArray,
    Wm: FloatArray,
    Wc: FloatArray,
    noise_cov: FloatArray | None = None,
    mean_fn: MeanFn | None = None,
    residual_fn: ResidualFn | None = None,
    sqrt_wc: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Weighted mean and covariance of transformed sigma points ``Y`` (rows), plus additive noise.

    ``sqrt_wc`` (``(2n+1, 1)``, when every Wc >= 0) selects the exactly symmetric ``A^T A`` form.
    ``noise_cov`` must be symmetric.
    """
    y = Wm @ Y if mean_fn is None else mean_fn(Y, Wm)
    dY = Y - y if residual_fn is None else residual_fn(Y, y)
    if sqrt_wc is not None:
        A = dY * sqrt_wc
        cov: FloatArray = A.T @ A  # syrk: symmetric to the last bit
        if noise_cov is not None:
            cov += noise_cov
        return y, cov
    cov = (dY.T * Wc) @ dY
    if noise_cov is not None:
        cov = cov + noise_cov
    cov = 0.5 * (cov + cov.T)
    return y, cov


ProcessFn = Callable[[FloatArray], FloatArray]
AugProcessFn = Callable[[FloatArray, FloatArray], FloatArray]
MeasFn = Callable[[FloatArray], FloatArray]
AugMeasFn = Callable[[FloatArray, FloatArray], FloatArray]


def predict_additive(
    x: FloatArray,
    P: FloatArray,
    fx: ProcessFn,
    Q: FloatArray,
    sp: SigmaPoints,
    mean_fn: MeanFn | None = None,
    residual_fn: ResidualFn | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Additive-noise time update: ``x- = sum Wm f(X)``, ``P- = sum Wc dX dX^T + Q``."""
    X = sp.points(x, P, "predict")
    x_new, P_new = unscented_transform(fx(X), sp.Wm, sp.Wc, Q, mean_fn, residual_fn, sp.sqrt_Wc)
    _check_finite(x_new, P_new, "predict")
    return x_new, P_new


def predict_augmented(
    x: FloatArray,
    P: FloatArray,
    fx: AugProcessFn,
    Qn: FloatArray,
    sp: SigmaPoints,
    mean_fn: MeanFn | None = None,
    residual_fn: ResidualFn | None = None,
    Q_add: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Augmented time update (eqs. (23)-(24)): sigma points of ``[x; w]`` with ``cov = diag(P, Qn)``.

    ``fx(X, W)`` receives the state rows and the matching process-noise rows. ``sp.n`` must be
    ``len(x) + len(Qn)``. ``Q_add`` (optional) is added to the result (e.g. a quaternion jitter).
    """
    n, nw = x.shape[0], Qn.shape[0]
    xa = np.zeros(n + nw)
    xa[:n] = x
    Pa = np.zeros((n + nw, n + nw))
    Pa[:n, :n] = P
    Pa[n:, n:] = Qn
    Xa = sp.points(xa, Pa, "predict")
    x_new, P_new = unscented_transform(
        fx(Xa[:, :n], Xa[:, n:]), sp.Wm, sp.Wc, Q_add, mean_fn, residual_fn, sp.sqrt_Wc
    )
    _check_finite(x_new, P_new, "predict")
    return x_new, P_new


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """One measurement update: new mean/cov, innovation, its covariance S, gain K and NIS."""

    x: FloatArray
    P: FloatArray
    innovation: FloatArray
    S: FloatArray
    K: FloatArray
    nis: float


def update_from_points(
    x: FloatArray,
    P: FloatArray,
    dX: FloatArray,
    Y: FloatArray,
    Wm: FloatArray,
    Wc: FloatArray,
    z: FloatArray,
    R: FloatArray | None,
    where: str,
    z_residual_fn: ResidualFn | None = None,
) -> UpdateResult:
    """Steps 4.2-4.7 given state deviations ``dX`` (rows, residual-aware) and measurement points ``Y``.

    ``R`` is None when the measurement noise is already inside ``Y`` (augmented form). The result
    holds the posterior ``x + K nu`` and ``P - K S K^T``; the caller decides whether to adopt it.
    """
    y_hat = Wm @ Y  # Fig. 9 step 4.2
    dY = Y - y_hat if z_residual_fn is None else z_residual_fn(Y, y_hat)
    dYw = dY.T * Wc
    S = dYw @ dY  # step 4.3
    if R is not None:
        S = S + R
    S = 0.5 * (S + S.T)
    Pxz = dX.T @ (dY * Wc[:, None])  # step 4.4, (n, m)
    Ls = cholesky_lower(S, where)
    nu = z - y_hat if z_residual_fn is None else z_residual_fn(z[None, :], y_hat)[0]
    # step 4.5 K = Pxz S^-1 through the inverse of S's Cholesky factor (m <= 6: LAPACK dtrtri, the unblocked
    # level-2 path; one call instead of three solves, 5x faster at these sizes, same result to 1e-16)
    Li = _inverse_lower(Ls, where)
    A = Li @ Pxz.T  # L^-1 Pxz^T
    K: FloatArray = (Li.T @ A).T  # (L^-T L^-1 Pxz^T)^T = Pxz S^-1
    w = Li @ nu
    nis = float(w @ w)
    if not (np.isfinite(nis) and np.isfinite(K).all()):
        raise FilterFault(where, "non-finite gain")
    x_new: FloatArray = x + K @ nu  # step 4.6
    P_new: FloatArray = P - A.T @ A  # step 4.7: K S K^T = Pxz S^-1 Pxz^T = A^T A
    P_new = 0.5 * (P_new + P_new.T)
    _check_finite(x_new, P_new, where)
    return UpdateResult(x_new, P_new, nu, S, K, nis)


def update_additive(
    x: FloatArray,
    P: FloatArray,
    hx: MeasFn,
    z: FloatArray,
    R: FloatArray,
    sp: SigmaPoints,
    residual_fn: ResidualFn | None = None,
    z_residual_fn: ResidualFn | None = None,
    where: str = "update",
) -> UpdateResult:
    """Additive-noise measurement update: sigma points of (x, P), ``S = sum Wc dY dY^T + R``.

    The returned mean is ``x + K nu`` with a plain addition; the caller renormalises states that
    need it (quaternion).
    """
    X = sp.points(x, P, where)
    dX = X - x if residual_fn is None else residual_fn(X, x)
    return update_from_points(x, P, dX, hx(X), sp.Wm, sp.Wc, z, R, where, z_residual_fn)


def update_augmented(
    x: FloatArray,
    P: FloatArray,
    hx: AugMeasFn,
    z: FloatArray,
    R: FloatArray,
    sp: SigmaPoints,
    residual_fn: ResidualFn | None = None,
    z_residual_fn: ResidualFn | None = None,
    where: str = "update",
) -> UpdateResult:
    """Augmented measurement update: sigma points of ``[x; v]`` with ``diag(P, R)``; ``hx(X, V)``.

    ``sp.n`` must be ``len(x) + len(z)``. K and P refer to the physical states only.
    """
    n, m = x.shape[0], z.shape[0]
    xa = np.zeros(n + m)
    xa[:n] = x
    Pa = np.zeros((n + m, n + m))
    Pa[:n, :n] = P
    Pa[n:, n:] = R
    Xa = sp.points(xa, Pa, where)
    X = Xa[:, :n]
    dX = X - x if residual_fn is None else residual_fn(X, x)
    return update_from_points(x, P, dX, hx(X, Xa[:, n:]), sp.Wm, sp.Wc, z, None, where, z_residual_fn)


def _check_finite(x: FloatArray, P: FloatArray, where: str) -> None:
    # one reduction each: any NaN/inf element makes the sum non-finite
    if not math.isfinite(float(x @ x) + float(P.sum())):
        raise FilterFault(where, "non-finite state or covariance")
