"""IMU and AHRS error models: what an MTi-class unit on a vibrating two-stroke helicopter outputs.

Accelerometer and gyro, per axis and independently (``ImuConfig``):

    y = sat( f_true + vib + b_turn_on + b_rw(t) + b_gm(t) + n_white ) quantised to the LSB

- white noise: noise density ``N`` (root-PSD); a sample at rate ``fs`` has sigma ``N sqrt(fs)``
  (the Allan deviation at tau is ``N / sqrt(tau)``);
- turn-on bias: constant per power-up, drawn once per seed;
- random-walk bias: ``b_rw' = K w`` (``K`` in unit/sqrt(s); Allan slope +1/2);
- bias instability: first-order Gauss-Markov, 1-sigma ``B``, correlation time ``tau`` (exact
  discretisation ``b[k+1] = e^{-dt/tau} b[k] + B sqrt(1 - e^{-2dt/tau}) w``, started stationary);
- saturation at +-range, then quantisation (rounding) to the LSB;
- vibration (``VibrationConfig``): main-rotor 1/rev and 2/rev, tail rotor and engine 1x/2x lines,
  all geared to one rotor speed with a Gauss-Markov rpm jitter, passed through the isolators (a
  2nd-order low-pass, ``H = 1 / (1 - r^2 + 2j zeta r)``, ``r = f / fn``, applied to each line at its
  instantaneous frequency) and **sampled instantaneously** at the IMU rate without an anti-alias
  filter, so lines above Nyquist fold to ``|f - k fs|``; plus broadband airframe vibration generated
  as white noise at ``internal_rate_hz``, filtered by the same isolator in the time domain and picked at
  the sample instants (so it aliases too). Vibration is bounded motion, so the broadband part has
  no content near DC: it is high-passed (2nd order, ``broadband_highpass_hz``) before the isolator.

AHRS orientation (``AhrsConfig``): roll, pitch and heading errors = constant (per seed) +
Gauss-Markov + white + a dynamic error, ``-dynamic_gain x`` the low-passed manoeuvre tilt (an AHRS
that partly takes the specific force for gravity drifts toward level in sustained accelerations),
plus, on roll/pitch, the tilt the AHRS takes from its **own** accelerometer bias: it levels to the
biased accelerometer (time constant ``level_tau_s``), so pitch error = +b_x / g and roll error
= -b_y / g (FRD). That part is coherent with the IMU stream: a navigator using both sees the bias
and the tilt cancel in hover, as with a real unit whose AHRS shares the accelerometers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sitl.scenario import AhrsConfig, ImuConfig, VibrationConfig

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ImuErrors:
    """The error components of one simulated IMU stream (each (N, 3)), kept for analysis and tests."""

    acc_bias_mps2: FloatArray  # turn-on + random walk + Gauss-Markov (what a filter should estimate)
    gyro_bias_radps: FloatArray
    acc_vibration_mps2: FloatArray
    gyro_vibration_radps: FloatArray


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, sigma: float, tau_s: float,
                 dims: int = 3) -> FloatArray:
    """Stationary first-order Gauss-Markov sequence, exact discretisation, (n, dims)."""
    if sigma == 0.0 or n == 0:
        return np.zeros((n, dims))
    phi = math.exp(-dt_s / tau_s)
    q = sigma * math.sqrt(1.0 - phi * phi)
    w = rng.standard_normal((n, dims)) * q
    w[0] = rng.standard_normal(dims) * sigma
    from scipy.signal import lfilter

    out: FloatArray = lfilter([1.0], [1.0, -phi], w, axis=0)
    return out


def random_walk(rng: np.random.Generator, n: int, dt_s: float, k_per_rts: float, dims: int = 3) -> FloatArray:
    """Random walk starting at zero with increments of sigma ``k sqrt(dt)``, (n, dims)."""
    if k_per_rts == 0.0 or n == 0:
        return np.zeros((n, dims))
    inc = rng.standard_normal((n, dims)) * k_per_rts * math.sqrt(dt_s)
    inc[0] = 0.0
    out: FloatArray = np.cumsum(inc, axis=0)
    return out


def isolator_response(f_hz: FloatArray | float, fn_hz: float, zeta: float) -> npt.NDArray[np.complex128]:
    """Complex gain of the isolator (2nd-order low-pass) at frequency ``f_hz``."""
    r = np.asarray(f_hz, dtype=np.float64) / fn_hz
    out: npt.NDArray[np.complex128] = np.asarray(1.0 / (1.0 - r * r + 2j * zeta * r), dtype=np.complex128)
    return out


def vibration_lines(vib: VibrationConfig) -> list[tuple[str, float, FloatArray, FloatArray]]:
    """(name, frequency multiple of the rotor speed, acc amplitudes (3,), gyro amplitudes (3,))."""
    return [
        ("rotor 1/rev", 1.0, np.array(vib.rotor_1rev_acc_mps2), np.array(vib.rotor_1rev_gyro_radps)),
        ("rotor 2/rev", 2.0, np.array(vib.rotor_2rev_acc_mps2), np.array(vib.rotor_2rev_gyro_radps)),
        ("tail rotor", vib.tail_ratio, np.array(vib.tail_acc_mps2), np.array(vib.tail_gyro_radps)),
        ("engine 1x", vib.engine_ratio, np.array(vib.engine_1x_acc_mps2), np.array(vib.engine_1x_gyro_radps)),
        ("engine 2x", 2.0 * vib.engine_ratio, np.array(vib.engine_2x_acc_mps2),
         np.array(vib.engine_2x_gyro_radps)),
    ]


def aliased_hz(f_hz: float, fs_hz: float) -> float:
    """Frequency at which a line at ``f_hz`` appears when sampled at ``fs_hz`` (0..fs/2)."""
    f = math.fmod(f_hz, fs_hz)
    return min(f, fs_hz - f)


def simulate_vibration(rng: np.random.Generator, vib: VibrationConfig, t_s: FloatArray
                       ) -> tuple[FloatArray, FloatArray]:
    """Vibration at the IMU after the isolators, at the sample instants ``t_s``: (acc (N,3), gyro (N,3))."""
    n = t_s.size
    acc = np.zeros((n, 3))
    gyro = np.zeros((n, 3))
    if not vib.enabled or n == 0:
        return acc, gyro
    dt = float(np.median(np.diff(t_s))) if n > 1 else 0.01
    f_rotor = vib.rotor_rpm / 60.0
    # rpm jitter (shared: the engine drives the rotors through gears); phase = 2 pi integral of f
    jitter = gauss_markov(rng, n, dt, vib.rpm_jitter_frac, vib.rpm_jitter_tau_s, dims=1)[:, 0]
    f_inst = f_rotor * (1.0 + jitter)
    cycles = np.concatenate([[0.0], np.cumsum(0.5 * (f_inst[1:] + f_inst[:-1]) * np.diff(t_s))])
    for _, mult, amp_acc, amp_gyro in vibration_lines(vib):
        h = isolator_response(mult * f_inst, vib.isolator_fn_hz, vib.isolator_zeta)
        gain, lag = np.abs(h), np.angle(h)
        phase0 = rng.uniform(0.0, 2.0 * np.pi, size=(2, 3))
        arg = 2.0 * np.pi * mult * cycles[:, None] + lag[:, None]
        acc += gain[:, None] * amp_acc[None] * np.sin(arg + phase0[0][None])
        gyro += gain[:, None] * amp_gyro[None] * np.sin(arg + phase0[1][None])
    if vib.broadband_acc_mps2_rthz > 0.0 or vib.broadband_gyro_radps_rthz > 0.0:
        from scipy.signal import bilinear, butter, lfilter, sosfilt

        fs = vib.internal_rate_hz
        t0, t1 = float(t_s[0]), float(t_s[-1])
        m = int(math.ceil((t1 - t0) * fs)) + 2
        wn = 2.0 * np.pi * vib.isolator_fn_hz
        # prewarped bilinear transform of wn^2 / (s^2 + 2 zeta wn s + wn^2)
        wn_w = 2.0 * fs * math.tan(wn / (2.0 * fs))
        b, a = bilinear([wn_w**2], [1.0, 2.0 * vib.isolator_zeta * wn_w, wn_w**2], fs)
        idx = np.clip(np.rint((t_s - t0) * fs).astype(int), 0, m - 1)
        settle = int(fs * 2.0)  # start the filter 2 s early so it is in steady state
        hp = butter(2, min(vib.broadband_highpass_hz, 0.45 * fs), btype="highpass", fs=fs, output="sos") \
            if vib.broadband_highpass_hz > 0.0 else None
        for density, out in ((vib.broadband_acc_mps2_rthz, acc), (vib.broadband_gyro_radps_rthz, gyro)):
            if density <= 0.0:
                continue
            w = rng.standard_normal((m + settle, 3)) * density * math.sqrt(fs)
            if vib.broadband_highpass_hz > 0.0:
                w = sosfilt(hp, w, axis=0)
            out += lfilter(b, a, w, axis=0)[settle:][idx]
    return acc, gyro


def simulate_imu(rng: np.random.Generator, cfg: ImuConfig, t_s: FloatArray, acc_true_mps2: FloatArray,
                 gyro_true_radps: FloatArray) -> tuple[FloatArray, FloatArray, ImuErrors]:
    """Noisy IMU readings at ``t_s`` from the true specific force and rate; returns (acc, gyro, errors)."""
    n = t_s.size
    dt = 1.0 / cfg.rate_hz
    r_acc, r_gyro, r_vib = rng.spawn(3)
    acc_vib, gyro_vib = simulate_vibration(r_vib, cfg.vibration, t_s)

    def channel(r: np.random.Generator, true: FloatArray, vib: FloatArray, nd: float, turn_on: float,
                rw: float, bi: float, tau: float, quant: float, rng_lim: float) -> tuple[FloatArray, FloatArray]:
        bias = (r.standard_normal(3) * turn_on)[None] + random_walk(r, n, dt, rw) + gauss_markov(r, n, dt, bi, tau)
        white = r.standard_normal((n, 3)) * nd * math.sqrt(cfg.rate_hz)
        y = np.clip(true + vib + bias + white, -rng_lim, rng_lim)
        if quant > 0.0:
            y = np.round(y / quant) * quant
        return y, bias

    acc, acc_bias = channel(r_acc, acc_true_mps2, acc_vib, cfg.acc_noise_density_mps2_rthz,
                            cfg.acc_turn_on_bias_mps2, cfg.acc_bias_rw_mps2_rts, cfg.acc_bias_instability_mps2,
                            cfg.acc_bias_tau_s, cfg.acc_quant_mps2, cfg.acc_range_mps2)
    gyro, gyro_bias = channel(r_gyro, gyro_true_radps, gyro_vib, cfg.gyro_noise_density_radps_rthz,
                              cfg.gyro_turn_on_bias_radps, cfg.gyro_bias_rw_radps_rts,
                              cfg.gyro_bias_instability_radps, cfg.gyro_bias_tau_s, cfg.gyro_quant_radps,
                              cfg.gyro_range_radps)
    return acc, gyro, ImuErrors(acc_bias, gyro_bias, acc_vib, gyro_vib)


def simulate_ahrs(rng: np.random.Generator, cfg: AhrsConfig, t_s: FloatArray, euler_true_rad: FloatArray,
                  acc_bias_body_mps2: FloatArray | None = None, g_mps2: float = 9.80665
                  ) -> tuple[FloatArray, FloatArray]:
    """AHRS Euler angles (roll, pitch, yaw; rad) at ``t_s`` and their errors, both (N, 3).

    ``acc_bias_body_mps2`` (N, 3): the IMU's accelerometer bias at ``t_s`` (for the levelling error).
    """
    n = t_s.size
    dt = float(np.median(np.diff(t_s))) if n > 1 else 0.01
    d = math.radians
    const = rng.standard_normal(3) * np.array([d(cfg.roll_pitch_const_deg)] * 2 + [d(cfg.heading_const_deg)])
    gm_rp = gauss_markov(rng, n, dt, d(cfg.roll_pitch_gm_deg), cfg.roll_pitch_tau_s, dims=2)
    gm_h = gauss_markov(rng, n, dt, d(cfg.heading_gm_deg), cfg.heading_tau_s, dims=1)
    white = rng.standard_normal((n, 3)) * np.array(
        [d(cfg.roll_pitch_white_deg)] * 2 + [d(cfg.heading_white_deg)])
    err = const[None] + np.hstack([gm_rp, gm_h]) + white
    if acc_bias_body_mps2 is not None and n:
        from scipy.signal import lfilter as _lf

        a_lvl = math.exp(-dt / cfg.level_tau_s)
        tilt_b = np.stack([-acc_bias_body_mps2[:, 1], acc_bias_body_mps2[:, 0]], axis=-1) / g_mps2
        err[:, :2] += _lf([1.0 - a_lvl], [1.0, -a_lvl], tilt_b, axis=0, zi=tilt_b[:1] * a_lvl)[0]
    if cfg.dynamic_gain > 0.0 and n:
        from scipy.signal import lfilter

        a = math.exp(-dt / cfg.dynamic_tau_s)
        tilt = euler_true_rad[:, :2]
        lp = lfilter([1.0 - a], [1.0, -a], tilt, axis=0, zi=tilt[:1] * a)[0]
        err[:, :2] -= cfg.dynamic_gain * lp
    out = euler_true_rad + err
    out[:, 2] = (out[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    return out, err
