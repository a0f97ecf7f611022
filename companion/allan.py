"""Overlapping Allan deviation (Lau et al. eq. (6), Fig. 4) and the noise coefficients it identifies.

Conventions: the input is one channel of rate-type samples ``y`` (specific force in m/s^2, or angular rate
in rad/s) at a constant rate ``rate_hz``. Cluster time ``tau = m / rate_hz``. The coefficients are SI:

=====  ===========================  ==========================  ==================================
name   noise (Allan slope)          accelerometer               gyro
=====  ===========================  ==========================  ==================================
``Q``  quantisation (-1)            m/s                         rad
``N``  velocity/angle random walk   m/s^2/sqrt(Hz) = m/s/sqrt(s) rad/s/sqrt(Hz) = rad/sqrt(s)
       (-1/2), read at tau = 1 s
``B``  bias instability (0)         m/s^2                       rad/s
``K``  rate random walk (+1/2),     m/s^3/sqrt(Hz)              rad/s^2/sqrt(Hz)
       read at tau = 3 s
=====  ===========================  ==========================  ==================================

The Allan variance model fitted (IEEE Std 952 / 1293 annex C)::

    sigma^2(tau) = 3 Q^2 / tau^2 + N^2 / tau + (2 ln 2 / pi) B^2 + K^2 tau / 3

is linear in (Q^2, N^2, B^2, K^2); the fit is non-negative weighted least squares (scipy ``nnls``) with
weights from the error bound of Fig. 4, iterated so that the weights come from the model rather than
from the noisy estimate itself where the model lies below it (never above: see ``fit_noise``).
Neighbouring overlapping estimates are strongly correlated; the reported 1-sigma uncertainties
inflate the least-squares covariance by the number of cluster times per octave to account for it (a
heuristic, stated so); ``chi2_per_dof`` says whether the model describes the curve at all.
N is the white-noise density of the channel; K is the density of the bias random walk: those are the
filter's noise settings.

The computation is vectorised: one cumulative sum per channel (float64, mean removed first, as
allantools does), then for each cluster size the second difference of the integrated signal is summed
in cache-sized chunks, so memory stays at one float64 copy of the channel plus a small buffer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import nnls

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

BIAS_INSTABILITY_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)  # 0.664: flat level = 0.664 B
_CHUNK = 1 << 17  # samples per chunk of the second difference (1 MiB of float64: stays in cache)
FIT_MIN_CLUSTERS = 8.0  # cluster times with fewer than this many clusters (N/m) are drawn, not fitted


class AllanError(ValueError):
    """The data cannot give an Allan deviation (too short, not finite, bad rate)."""


@dataclass(frozen=True)
class AllanCurve:
    """Overlapping Allan deviation of one channel at the cluster sizes ``m``."""

    rate_hz: float
    n_samples: int
    m: IntArray
    tau_s: FloatArray
    adev: FloatArray

    @property
    def rel_error(self) -> FloatArray:
        """Fig. 4's error bound (Lau et al., after [24]): epsilon = 1 / sqrt(2 (N/m - 1))."""
        out: FloatArray = 1.0 / np.sqrt(2.0 * np.maximum(self.n_samples / self.m - 1.0, 1e-12))
        return out

    @property
    def adev_low(self) -> FloatArray:
        out: FloatArray = self.adev * np.maximum(1.0 - self.rel_error, 0.0)
        return out

    @property
    def adev_high(self) -> FloatArray:
        out: FloatArray = self.adev * (1.0 + self.rel_error)
        return out


@dataclass(frozen=True)
class NoiseFit:
    """Fitted coefficients (SI, see the module table) with 1-sigma uncertainties and slope read-offs."""

    Q: float
    N: float
    B: float
    K: float
    Q_sigma: float
    N_sigma: float
    B_sigma: float
    K_sigma: float
    tau_fit_s: tuple[float, float]  # cluster-time range used by the fit
    B_from_min: float  # classic read-off: min(adev) / 0.664
    tau_min_s: float  # where the curve has its minimum
    N_at_1s: float  # classic read-off: the -1/2 line through the point of slope nearest -1/2, at tau = 1 s
    K_at_3s: float  # classic read-off: the +1/2 line through the point of slope nearest +1/2, at tau = 3 s
    #  (NaN when the curve never rises at about +1/2 within the data)
    chi2_per_dof: float = math.nan  # goodness of fit: ~1 when the model describes the curve

    def avar_terms(self, tau_s: FloatArray) -> dict[str, FloatArray]:
        tau = np.asarray(tau_s, dtype=np.float64)
        return {
            "Q": 3.0 * self.Q**2 / tau**2,
            "N": self.N**2 / tau,
            "B": np.full_like(tau, BIAS_INSTABILITY_FACTOR**2 * self.B**2),
            "K": self.K**2 * tau / 3.0,
        }

    def adev_model(self, tau_s: FloatArray) -> FloatArray:
        out: FloatArray = np.sqrt(sum(self.avar_terms(tau_s).values()))
        return out

    def resolved(self, name: str) -> bool:
        """A coefficient is resolved when it is more than twice its uncertainty."""
        value, sigma = getattr(self, name), getattr(self, f"{name}_sigma")
        return bool(value > 0 and value > 2.0 * sigma)


def cluster_sizes(n_samples: int, per_decade: int = 10, m_max: int | None = None) -> IntArray:
    """Log-spaced integer cluster sizes 1..m_max (default: the largest the overlapping estimator allows)."""
    top = (n_samples - 1) // 2 if m_max is None else min(m_max, (n_samples - 1) // 2)
    if top < 1:
        raise AllanError(f"{n_samples} samples: too few for an Allan deviation (need at least 3)")
    k = max(int(math.ceil(math.log10(top) * per_decade)) + 1, 1)
    m = np.unique(np.round(np.logspace(0.0, math.log10(top), k)).astype(np.int64))
    out: IntArray = m[(m >= 1) & (m <= top)]
    return out


def overlapping_adev(
    y: npt.ArrayLike, rate_hz: float, m: Sequence[int] | IntArray | None = None, *, per_decade: int = 10
) -> AllanCurve:
    """Overlapping Allan deviation of rate samples ``y`` (Lau et al. eq. (6), in the integrated form).

    Eq. (6) with ``a_k`` the integral of the signal up to sample k (theta):
    ``sigma^2(tau) = sum_k (theta_{k+2m} - 2 theta_{k+m} + theta_k)^2 / (2 tau^2 (N_theta - 2m))``,
    ``theta_k = tau0 * sum_{i<k} y_i`` — the same estimator as allantools' ``oadev(data_type="freq")``.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise AllanError(f"sample rate {rate_hz!r} Hz is not a positive number")
    x = np.asarray(y, dtype=np.float64).ravel()
    if not np.all(np.isfinite(x)):
        raise AllanError("the channel has non-finite samples")
    n = len(x)
    ms = cluster_sizes(n, per_decade) if m is None else np.asarray(m, dtype=np.int64)
    if len(ms) == 0 or ms.min() < 1 or ms.max() > (n - 1) // 2:
        raise AllanError(f"cluster sizes must lie in 1..{(n - 1) // 2} for {n} samples")
    # theta in units of (y * samples); the mean removed first keeps the cumsum small (exactness)
    theta = np.empty(n + 1)
    theta[0] = 0.0
    theta[1:] = x
    theta[1:] -= x.mean()
    np.cumsum(theta[1:], out=theta[1:])  # in place: one float64 copy of the channel in all
    n_theta = n + 1
    buf = np.empty(min(_CHUNK, n_theta))
    avar = np.empty(len(ms))
    for i, mm in enumerate(ms.tolist()):
        count = n_theta - 2 * mm  # number of second differences
        total = 0.0
        for k0 in range(0, count, _CHUNK):
            k1 = min(k0 + _CHUNK, count)
            b = buf[: k1 - k0]
            np.multiply(theta[k0 + mm : k1 + mm], -2.0, out=b)  # Lau et al. eq. (6): a_{k+2m} - 2 a_{k+m} + a_k
            b += theta[k0 + 2 * mm : k1 + 2 * mm]
            b += theta[k0:k1]
            np.multiply(b, b, out=b)
            total += float(b.sum())  # not np.dot: a BLAS call per chunk stalls when the cores are shared
        avar[i] = total / (2.0 * count * mm * mm)  # / (2 tau^2 (N - 2m)) with theta in samples
    return AllanCurve(rate_hz=float(rate_hz), n_samples=n, m=ms, tau_s=ms / float(rate_hz), adev=np.sqrt(avar))


def fit_noise(curve: AllanCurve, *, min_clusters: float = FIT_MIN_CLUSTERS, iterations: int = 6) -> NoiseFit:
    """Weighted non-negative least squares of the Allan variance model (module docstring)."""
    sel = (curve.n_samples / curve.m >= min_clusters) & (curve.adev > 0)
    if sel.sum() < 4:
        sel = curve.adev > 0
    if sel.sum() < 2:
        raise AllanError("too few cluster times to fit the noise model")
    tau = curve.tau_s[sel]
    avar = curve.adev[sel] ** 2
    eps = curve.rel_error[sel]
    A = np.column_stack([3.0 / tau**2, 1.0 / tau, np.full_like(tau, BIAS_INSTABILITY_FACTOR**2), tau / 3.0])
    # scale the columns so that nnls works on comparable numbers
    model = avar.copy()
    x = np.zeros(4)
    for _ in range(iterations):
        sigma = 2.0 * eps * model  # 1-sigma of an Allan *variance* estimate ~ 2 epsilon (relative)
        Aw = A / sigma[:, None]
        scale = np.linalg.norm(Aw, axis=0)
        scale[scale == 0] = 1.0
        xs, _res = nnls(Aw / scale, avar / sigma)
        x = xs / scale
        new_model = A @ x
        # weights from the model where it lies below the estimate, else from the estimate: a model that
        # overshoots a point must not down-weight that point (that runs away to a wrong fixed point)
        model = np.where(new_model > 0, np.minimum(new_model, avar), avar)
    # uncertainty: (J^T J)^-1 at the final weights, inflated for the correlation of neighbouring taus
    sigma = 2.0 * eps * model
    Aw = A / sigma[:, None]
    per_octave = max(len(tau) / max(math.log2(tau[-1] / tau[0]), 1e-9), 1.0) if len(tau) > 1 else 1.0
    cov = np.linalg.pinv(Aw.T @ Aw) * per_octave
    model_fit = A @ x
    dof = max(len(tau) - int(np.count_nonzero(x > 0)), 1)
    # correlated points repeat each independent residual ~per_octave times in both the sum and the count
    # of degrees of freedom, so the ratio stays comparable with 1
    chi2 = float(np.sum(((avar - model_fit) / sigma) ** 2)) / dof
    var_x = np.clip(np.diag(cov), 0.0, None)

    def coef(j: int) -> tuple[float, float]:
        c = math.sqrt(max(float(x[j]), 0.0))
        s = math.sqrt(float(var_x[j]))
        return c, (s / (2.0 * c) if c > 0 and s < c * c else math.sqrt(s))

    (q, qs), (nn, ns), (b, bs), (k, ks) = (coef(j) for j in range(4))
    b_min, tau_min, n1, k3 = _slope_readings(curve)
    return NoiseFit(
        Q=q, N=nn, B=b, K=k, Q_sigma=qs, N_sigma=ns, B_sigma=bs, K_sigma=ks,
        tau_fit_s=(float(tau[0]), float(tau[-1])), B_from_min=b_min, tau_min_s=tau_min, N_at_1s=n1, K_at_3s=k3,
        chi2_per_dof=chi2,
    )  # fmt: skip


def _slope_readings(curve: AllanCurve) -> tuple[float, float, float, float]:
    """The graphical method (IEEE 952): slope lines through the curve, read at tau = 1 s and 3 s."""
    ok = curve.n_samples / curve.m >= 2.0
    tau, adev = curve.tau_s[ok], curve.adev[ok]
    i_min = int(np.argmin(adev))
    b_min = float(adev[i_min] / BIAS_INSTABILITY_FACTOR)
    if len(tau) < 3:
        return b_min, float(tau[i_min]), math.nan, math.nan
    slope = np.gradient(np.log(adev), np.log(tau))
    i_n = int(np.argmin(np.abs(slope - (-0.5))))
    n1 = float(adev[i_n] * math.sqrt(tau[i_n]))  # sigma = N / sqrt(tau)  ->  N = sigma(1 s)
    i_k = int(np.argmin(np.abs(slope - 0.5)))
    k3 = float(adev[i_k] * math.sqrt(3.0 / tau[i_k])) if abs(slope[i_k] - 0.5) < 0.2 else math.nan
    return b_min, float(tau[i_min]), n1, k3  # sigma = K sqrt(tau/3)  ->  K = sigma(3 s)


@dataclass(frozen=True)
class ChannelResult:
    name: str  # acc_x .. gyro_z
    curve: AllanCurve
    fit: NoiseFit


CHANNELS = ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")
UNITS = {
    "acc": {"Q": "m/s", "N": "m/s^2/sqrt(Hz)", "B": "m/s^2", "K": "m/s^3/sqrt(Hz)", "adev": "m/s^2"},
    "gyro": {"Q": "rad", "N": "rad/s/sqrt(Hz)", "B": "rad/s", "K": "rad/s^2/sqrt(Hz)", "adev": "rad/s"},
}


def analyse_channels(
    acc_body_mps2: FloatArray | None,
    gyro_body_radps: FloatArray | None,
    rate_hz: float,
    *,
    per_decade: int = 10,
) -> list[ChannelResult]:
    """Allan curve and fit of each axis of the given (N, 3) arrays; one channel in memory at a time."""
    out: list[ChannelResult] = []
    for prefix, arr in (("acc", acc_body_mps2), ("gyro", gyro_body_radps)):
        if arr is None:
            continue
        for axis, name in enumerate("xyz"):
            column = np.ascontiguousarray(arr[:, axis], dtype=np.float64)
            curve = overlapping_adev(column, rate_hz, per_decade=per_decade)
            out.append(ChannelResult(f"{prefix}_{name}", curve, fit_noise(curve)))
    return out


def simulate_white_plus_rrw(
    n_samples: int, rate_hz: float, N: float, K: float, rng: np.random.Generator, B_const: float = 0.0
) -> FloatArray:
    """White noise of density N plus a bias random walk of density K (the Allan model's N and K terms)."""
    dt = 1.0 / rate_hz
    white = rng.standard_normal(n_samples) * (N / math.sqrt(dt))
    walk = np.cumsum(rng.standard_normal(n_samples) * (K * math.sqrt(dt)))
    out: FloatArray = white + walk + B_const
    return out
