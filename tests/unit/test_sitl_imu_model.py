"""sitl.imu_model: simulated IMU noise, biases, vibration (aliasing included) and AHRS errors match their settings."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl.imu_model import aliased_hz, gauss_markov, isolator_response, random_walk, simulate_ahrs, simulate_imu
from sitl.scenario import AhrsConfig, ImuConfig, VibrationConfig

QUIET_VIB = VibrationConfig(enabled=False)

# an IMU with every error source switched off; each test turns on the one it checks
SILENT = ImuConfig(
    rate_hz=100.0, acc_noise_density_mps2_rthz=0.0, acc_turn_on_bias_mps2=0.0, acc_bias_rw_mps2_rts=0.0,
    acc_bias_instability_mps2=0.0, acc_quant_mps2=0.0, gyro_noise_density_radps_rthz=0.0,
    gyro_turn_on_bias_radps=0.0, gyro_bias_rw_radps_rts=0.0, gyro_bias_instability_radps=0.0,
    gyro_quant_radps=0.0, vibration=QUIET_VIB,
)


def _run(cfg: ImuConfig, seconds: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = int(seconds * cfg.rate_hz)
    t = np.arange(n) / cfg.rate_hz
    true_acc = np.tile([0.0, 0.0, -9.79], (n, 1))
    acc, gyro, _ = simulate_imu(np.random.default_rng(seed), cfg, t, true_acc, np.zeros((n, 3)))
    return t, acc - true_acc, gyro


def _amplitude_spectrum(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    win = np.hanning(x.size)
    spec = np.abs(np.fft.rfft((x - x.mean()) * win)) * 2.0 / win.sum()
    return np.fft.rfftfreq(x.size, 1.0 / fs), spec


class TestNoiseAndBias:
    def test_white_noise_sigma_is_density_times_sqrt_rate(self) -> None:
        """Sample standard deviation = noise density x sqrt(rate), zero mean, uncorrelated."""
        cfg = dataclasses.replace(SILENT, acc_noise_density_mps2_rthz=0.002, gyro_noise_density_radps_rthz=8.7e-4)
        _, acc_err, gyro = _run(cfg, 200.0)
        assert acc_err.std(axis=0) == pytest.approx([0.02] * 3, rel=0.02)
        assert gyro.std(axis=0) == pytest.approx([8.7e-3] * 3, rel=0.02)
        assert np.abs(acc_err.mean(axis=0)).max() < 4 * 0.02 / math.sqrt(acc_err.shape[0])
        lag1 = np.corrcoef(acc_err[1:, 0], acc_err[:-1, 0])[0, 1]
        assert abs(lag1) < 0.03

    def test_turn_on_bias_is_constant_with_configured_spread(self) -> None:
        """The turn-on bias is constant within a run and has the configured sigma across power-ups."""
        cfg = dataclasses.replace(SILENT, acc_turn_on_bias_mps2=0.02)
        biases = []
        for seed in range(60):
            _, acc_err, _ = _run(cfg, 1.0, seed)
            assert np.ptp(acc_err, axis=0).max() < 1e-12
            biases.append(acc_err[0])
        assert np.std(biases) == pytest.approx(0.02, rel=0.15)

    def test_random_walk_variance_grows_linearly(self) -> None:
        """A random-walk bias with coefficient K has variance K^2 t."""
        rng = np.random.default_rng(3)
        k = 2.0e-4
        walks = random_walk(rng, 10001, 0.01, k, dims=400)
        assert walks[0] == pytest.approx(np.zeros(400))
        assert walks[-1].var() == pytest.approx(k * k * 100.0, rel=0.2)
        assert walks[2500].var() == pytest.approx(k * k * 25.0, rel=0.2)

    def test_gauss_markov_is_stationary_with_the_configured_correlation(self) -> None:
        """Bias instability: stationary sigma and autocorrelation exp(-lag/tau)."""
        rng = np.random.default_rng(4)
        x = gauss_markov(rng, 20000, 0.1, 0.002, 10.0, dims=200)
        assert x[0].std() == pytest.approx(0.002, rel=0.15)
        assert x[-1].std() == pytest.approx(0.002, rel=0.15)
        lag = 100  # 10 s = tau
        r = np.mean(x[lag:] * x[:-lag]) / np.mean(x * x)
        assert r == pytest.approx(math.exp(-1.0), abs=0.05)

    def test_saturation_and_quantisation(self) -> None:
        """Outputs are clipped at the range and rounded to the LSB."""
        cfg = dataclasses.replace(SILENT, acc_noise_density_mps2_rthz=0.05, acc_quant_mps2=0.01, acc_range_mps2=9.8)
        _, acc_err, _ = _run(cfg, 20.0)
        acc = acc_err + np.array([0.0, 0.0, -9.79])
        np.testing.assert_allclose(acc / 0.01, np.round(acc / 0.01), atol=1e-6)
        assert acc[:, 2].min() >= -9.8 - 1e-9
        assert np.mean(acc[:, 2] <= -9.8 + 1e-9) > 0.3  # the z axis sits at the rail often

    def test_allan_deviation_matches_configured_coefficients(self) -> None:
        """Overlapping Allan deviation (allantools): N/sqrt(tau) at short tau, K sqrt(tau/3) at long tau."""
        allantools = pytest.importorskip("allantools")
        cfg = dataclasses.replace(SILENT, acc_noise_density_mps2_rthz=0.002, acc_bias_rw_mps2_rts=2.0e-4)
        _, acc_err, _ = _run(cfg, 1200.0, seed=5)
        taus = np.array([0.1, 1.0, 100.0])
        got = np.array([
            allantools.oadev(acc_err[:, ax], rate=100.0, data_type="freq", taus=taus)[1] for ax in range(3)
        ]).mean(axis=0)
        expected = np.sqrt((0.002 / np.sqrt(taus)) ** 2 + (2.0e-4 * np.sqrt(taus / 3.0)) ** 2)
        np.testing.assert_allclose(got[:2], expected[:2], rtol=0.1)
        assert got[2] == pytest.approx(expected[2], rel=0.4)  # few independent samples at 100 s

    @pytest.mark.slow
    def test_project_allan_tool_recovers_configured_coefficients(self) -> None:
        """companion.allan's overlapping ADEV + noise fit returns the simulator's N and K on every channel."""
        allan = pytest.importorskip("companion.allan", reason="companion/allan.py (issue 8) not present")
        cfg = dataclasses.replace(SILENT, acc_noise_density_mps2_rthz=0.002, acc_bias_rw_mps2_rts=2.0e-4,
                                  gyro_noise_density_radps_rthz=8.7e-4, gyro_bias_rw_radps_rts=1.0e-5)
        _, acc_err, gyro = _run(cfg, 3600.0, seed=11)
        results = allan.analyse_channels(acc_err, gyro, 100.0)
        for r in results:
            n_cfg, k_cfg = (0.002, 2.0e-4) if r.name.startswith("acc") else (8.7e-4, 1.0e-5)
            assert abs(r.fit.N / n_cfg - 1.0) < 0.05, (r.name, r.fit.N)
            assert abs(r.fit.K / k_cfg - 1.0) < 0.5, (r.name, r.fit.K)


class TestVibration:
    VIB = VibrationConfig(
        enabled=True, rotor_rpm=1500.0, rotor_1rev_acc_mps2=(0.0, 0.0, 1.0), rotor_2rev_acc_mps2=(0.0, 0.0, 0.0),
        tail_acc_mps2=(0.0, 0.0, 0.0), engine_ratio=5.4, engine_1x_acc_mps2=(0.0, 0.0, 30.0),
        engine_2x_acc_mps2=(0.0, 0.0, 0.0), rotor_1rev_gyro_radps=(0.0, 0.0, 0.0),
        rotor_2rev_gyro_radps=(0.0, 0.0, 0.0), tail_gyro_radps=(0.0, 0.0, 0.0),
        engine_1x_gyro_radps=(0.0, 0.0, 0.0), engine_2x_gyro_radps=(0.0, 0.0, 0.0), rpm_jitter_frac=0.0,
        broadband_acc_mps2_rthz=0.0, broadband_gyro_radps_rthz=0.0, isolator_fn_hz=18.0, isolator_zeta=0.2,
    )

    def test_spectrum_peaks_at_the_rotor_line_and_the_aliased_engine_line(self) -> None:
        """A 25 Hz rotor line appears at 25 Hz; a 135 Hz engine line sampled at 100 Hz folds to 35 Hz."""
        cfg = dataclasses.replace(SILENT, vibration=self.VIB)
        _, acc_err, _ = _run(cfg, 60.0)
        freq, spec = _amplitude_spectrum(acc_err[:, 2], 100.0)
        peaks = freq[np.argsort(spec)[-2:]]
        assert sorted(np.round(peaks, 1).tolist()) == [25.0, 35.0]
        assert aliased_hz(135.0, 100.0) == pytest.approx(35.0)
        # the isolator (2nd-order low-pass) sets the amplitudes
        amp25 = spec[np.argmin(np.abs(freq - 25.0))]
        amp35 = spec[np.argmin(np.abs(freq - 35.0))]
        assert amp25 == pytest.approx(1.0 * abs(isolator_response(25.0, 18.0, 0.2)), rel=0.05)
        assert amp35 == pytest.approx(30.0 * abs(isolator_response(135.0, 18.0, 0.2)), rel=0.05)

    def test_rpm_jitter_spreads_the_line_and_zero_mean_survives(self) -> None:
        """With rpm jitter the lines broaden around their nominal (aliased) frequencies; the mean stays zero."""
        vib = dataclasses.replace(self.VIB, rpm_jitter_frac=0.01, broadband_acc_mps2_rthz=0.05)
        cfg = dataclasses.replace(SILENT, vibration=vib)
        _, acc_err, _ = _run(cfg, 120.0, seed=2)
        freq, spec = _amplitude_spectrum(acc_err[:, 2], 100.0)
        band = (freq > 20.0) & (freq < 30.0)
        assert freq[band][np.argmax(spec[band])] == pytest.approx(25.0, abs=0.8)
        band = (freq > 30.0) & (freq < 45.0)
        assert freq[band][np.argmax(spec[band])] == pytest.approx(35.0, abs=3.0)
        assert abs(acc_err[:, 2].mean()) < 0.01
        assert np.abs(acc_err[:, :2]).max() > 0.0  # broadband on every axis

    def test_broadband_vibration_has_no_content_near_dc(self) -> None:
        """Vibration is bounded motion: integrated over 60 s it adds almost no velocity error."""
        vib = dataclasses.replace(self.VIB, rotor_1rev_acc_mps2=(0.0, 0.0, 0.0), engine_1x_acc_mps2=(0.0, 0.0, 0.0),
                                  broadband_acc_mps2_rthz=0.05)
        cfg = dataclasses.replace(SILENT, vibration=vib)
        _, acc_err, _ = _run(cfg, 60.0, seed=3)
        assert acc_err.std() > 0.15  # strong vibration ...
        vel_err = np.cumsum(acc_err, axis=0) / 100.0
        # ... yet far below the 0.05 * sqrt(60) = 0.39 m/s a white noise of that density would give (what is
        # left is the part above 50 Hz folded onto low frequencies by the sampling)
        assert np.abs(vel_err).max() < 0.1

    def test_default_mti_helicopter_vibration_level(self) -> None:
        """The default two-stroke vibration after the isolators is of order 0.5-1 m/s^2 and 1-2 deg/s RMS."""
        _, acc_err, gyro = _run(ImuConfig(), 30.0)
        assert 0.3 < acc_err.std(axis=0).mean() < 1.2
        assert math.radians(0.5) < gyro.std(axis=0).mean() < math.radians(3.0)


class TestAhrs:
    def test_errors_are_mti_class(self) -> None:
        """AHRS roll/pitch errors about 0.5 deg and heading about 1 deg RMS over many power-ups."""
        n = 3000
        t = np.arange(n, dtype=np.float64) * 0.1
        errs = np.concatenate([
            simulate_ahrs(np.random.default_rng(s), AhrsConfig(), t, np.zeros((n, 3)))[1] for s in range(40)
        ])
        rms = np.degrees(np.sqrt(np.mean(errs**2, axis=0)))
        assert 0.25 < rms[0] < 0.7 and 0.25 < rms[1] < 0.7
        assert 0.5 < rms[2] < 1.3

    def test_ahrs_levels_to_its_own_accelerometer_bias(self) -> None:
        """The AHRS tilt error follows the IMU's accelerometer bias: pitch +b_x/g, roll -b_y/g."""
        cfg = dataclasses.replace(AhrsConfig(), roll_pitch_const_deg=0.0, roll_pitch_gm_deg=0.0,
                                  roll_pitch_white_deg=0.0, dynamic_gain=0.0, level_tau_s=2.0)
        n = 400
        t = np.arange(n, dtype=np.float64) * 0.1
        bias = np.tile([0.05, -0.03, 0.0], (n, 1))
        _, err = simulate_ahrs(np.random.default_rng(0), cfg, t, np.zeros((n, 3)), bias, 9.8)
        assert err[-1, 1] == pytest.approx(0.05 / 9.8, rel=1e-6)
        assert err[-1, 0] == pytest.approx(0.03 / 9.8, rel=1e-6)

    def test_dynamic_error_pulls_toward_level_in_sustained_tilt(self) -> None:
        """In a sustained 15 deg bank the AHRS under-reads roll by about dynamic_gain x 15 deg."""
        cfg = dataclasses.replace(AhrsConfig(), roll_pitch_const_deg=0.0, roll_pitch_gm_deg=0.0,
                                  roll_pitch_white_deg=0.0, heading_const_deg=0.0, heading_gm_deg=0.0,
                                  heading_white_deg=0.0, dynamic_gain=0.05, dynamic_tau_s=5.0)
        n = 600
        t = np.arange(n, dtype=np.float64) * 0.1
        euler = np.zeros((n, 3))
        euler[100:, 0] = math.radians(15.0)
        out, err = simulate_ahrs(np.random.default_rng(0), cfg, t, euler)
        assert abs(err[50, 0]) < 1e-12
        assert math.degrees(err[-1, 0]) == pytest.approx(-0.75, abs=0.02)
        assert math.degrees(out[-1, 0]) == pytest.approx(14.25, abs=0.02)
