"""companion.allan: eq. (6) against allantools, the noise fit on synthetic data, and the CLI."""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from companion import allan_cli
from companion.allan import (
    AllanError,
    cluster_sizes,
    fit_noise,
    overlapping_adev,
    simulate_white_plus_rrw,
)
from companion.logsource import write_imu_csv

RATE_HZ = 100.0
N_TRUE = 2e-3  # m/s^2/sqrt(Hz)
K_TRUE = 1e-4  # m/s^3/sqrt(Hz): N and K lines cross at sqrt(3) N / K = 35 s


class TestAgainstAllantools:
    """The overlapping Allan deviation equals allantools' oadev on the same data."""

    @pytest.mark.parametrize("offset", [0.0, -9.81])
    def test_oadev_agrees_to_1e9(self, offset: float) -> None:
        """Same taus, same values to 1e-9 relative (with and without a large mean, as accel z has)."""
        allantools = pytest.importorskip("allantools")
        # GIVEN white noise plus a random walk, 20 000 samples at 100 Hz
        y = simulate_white_plus_rrw(20_000, RATE_HZ, N_TRUE, K_TRUE, np.random.default_rng(3)) + offset
        # WHEN both compute the overlapping ADEV at our log-spaced cluster times
        ours = overlapping_adev(y, RATE_HZ)
        taus, adev, _err, _n = allantools.oadev(y, rate=RATE_HZ, data_type="freq", taus=ours.tau_s)
        # THEN the cluster times and the deviations agree
        assert np.allclose(taus, ours.tau_s, rtol=1e-12)
        assert np.max(np.abs(adev / ours.adev - 1.0)) < 1e-9

    def test_chunked_sum_equals_direct(self) -> None:
        """The cache-chunked sum (more than one chunk) equals the direct formula of eq. (6)."""
        y = np.random.default_rng(4).standard_normal(300_001)
        m = np.array([1, 7, 1000, 150_000])
        c = overlapping_adev(y, 10.0, m)
        theta = np.concatenate([[0.0], np.cumsum(y - y.mean())]) / 10.0
        for mm, got in zip(m, c.adev, strict=True):
            d = theta[2 * mm :] - 2 * theta[mm:-mm] + theta[: -2 * mm]
            want = math.sqrt(np.sum(d * d) / (2 * (mm / 10.0) ** 2 * len(d)))
            assert got == pytest.approx(want, rel=1e-10)


class TestErrorBoundsAndInput:
    """Fig. 4's error bound, and clear errors on unusable input."""

    def test_error_bound_formula(self) -> None:
        """epsilon = 1 / sqrt(2 (N/m - 1)) and the band brackets the estimate."""
        c = overlapping_adev(np.random.default_rng(0).standard_normal(1001), 1.0, [1, 10, 100])
        assert c.rel_error == pytest.approx(1.0 / np.sqrt(2.0 * (1001 / np.array([1, 10, 100]) - 1.0)))
        assert np.all(c.adev_low < c.adev) and np.all(c.adev < c.adev_high)

    def test_white_noise_slope_minus_half(self) -> None:
        """White noise of density N gives sigma(tau) = N / sqrt(tau) within the error band."""
        y = simulate_white_plus_rrw(100_000, RATE_HZ, N_TRUE, 0.0, np.random.default_rng(5))
        c = overlapping_adev(y, RATE_HZ)
        ok = 100_000 / c.m > 20
        expected = N_TRUE / np.sqrt(c.tau_s[ok])
        assert np.all(np.abs(c.adev[ok] / expected - 1.0) < 3 * c.rel_error[ok] + 0.02)

    @pytest.mark.parametrize(
        ("y", "rate", "message"),
        [([1.0, 2.0], 100.0, "too few"), ([1.0, np.nan, 2.0, 3.0], 100.0, "non-finite"), ([1.0] * 10, 0.0, "rate")],
    )
    def test_bad_input(self, y: list[float], rate: float, message: str) -> None:
        """Too few samples, NaN, or a zero rate raise AllanError."""
        with pytest.raises(AllanError, match=message):
            overlapping_adev(y, rate)

    def test_cluster_sizes_log_spaced(self) -> None:
        """Unique, increasing, from 1 to (N-1)/2."""
        m = cluster_sizes(10_001, per_decade=10)
        assert m[0] == 1 and m[-1] == 5000 and np.all(np.diff(m) > 0)
        assert 35 <= len(m) <= 38


class TestNoiseFit:
    """The weighted NNLS fit recovers the coefficients of synthetic white noise plus rate random walk."""

    def test_recovers_N_within_10_percent_one_hour(self) -> None:
        """One hour at 100 Hz: N within 10 %, and the reported uncertainty covers the error."""
        y = simulate_white_plus_rrw(360_000, RATE_HZ, N_TRUE, K_TRUE, np.random.default_rng(11))
        f = fit_noise(overlapping_adev(y, RATE_HZ))
        assert abs(f.N / N_TRUE - 1.0) < 0.10
        assert abs(f.N - N_TRUE) < 4 * f.N_sigma + 0.01 * N_TRUE
        assert f.resolved("N") and f.resolved("K")
        assert f.N_at_1s == pytest.approx(N_TRUE, rel=0.1)  # the classic slope read-off agrees

    def test_recovers_K_within_25_percent_over_ten_seeds(self) -> None:
        """Ten one-hour realisations: the mean fitted K is within 25 % of the truth."""
        ks, sigmas = [], []
        for seed in range(10):
            y = simulate_white_plus_rrw(360_000, RATE_HZ, N_TRUE, K_TRUE, np.random.default_rng(100 + seed))
            f = fit_noise(overlapping_adev(y, RATE_HZ, per_decade=6))
            ks.append(f.K)
            sigmas.append(f.K_sigma)
        assert abs(np.mean(ks) / K_TRUE - 1.0) < 0.25
        # one realisation pins K only loosely: the reported uncertainty is a real fraction of K
        assert 0.02 < np.median(sigmas) / K_TRUE < 1.0

    def test_goodness_of_fit(self) -> None:
        """The model describes white noise plus a walk (chi2/dof ~ 1 or below), not a vibration line."""
        rng = np.random.default_rng(12)
        y = simulate_white_plus_rrw(60_000, RATE_HZ, N_TRUE, K_TRUE, rng)
        assert fit_noise(overlapping_adev(y, RATE_HZ)).chi2_per_dof < 2.0
        t = np.arange(60_000) / RATE_HZ
        shaken = y + 0.05 * np.sin(2 * np.pi * 3.0 * t)  # a 3 Hz vibration line: a bump near tau = 0.15 s
        assert fit_noise(overlapping_adev(shaken, RATE_HZ)).chi2_per_dof > allan_cli.POOR_FIT_CHI2

    def test_bias_instability_flat_level(self) -> None:
        """A curve that is flat at level L gives B = L / 0.664 from the fit and from the minimum."""
        rate = 1.0
        m = cluster_sizes(100_000, 10)
        level = 1e-3
        from companion.allan import AllanCurve

        c = AllanCurve(rate, 100_000, m, m / rate, np.full(len(m), level))
        f = fit_noise(c)
        assert pytest.approx(level / 0.664, rel=0.01) == f.B
        assert f.B_from_min == pytest.approx(level / 0.664, rel=0.01)
        assert 1e-2 * level > f.N and 1e-2 * level > f.K

    def test_quantisation_slope_minus_one(self) -> None:
        """A -1 slope (quantisation) is attributed to Q: sigma = sqrt(3) Q / tau."""
        m = cluster_sizes(100_000, 10)
        tau = m / 100.0
        from companion.allan import AllanCurve

        q = 1e-4
        c = AllanCurve(100.0, 100_000, m, tau, math.sqrt(3.0) * q / tau)
        f = fit_noise(c)
        assert pytest.approx(q, rel=0.02) == f.Q and 0.05 * q > f.N


def _static_csv(tmp_path: Path, seconds: float = 600.0) -> Path:
    rng = np.random.default_rng(7)
    n = int(seconds * RATE_HZ)
    acc = np.column_stack([simulate_white_plus_rrw(n, RATE_HZ, N_TRUE, K_TRUE, rng) for _ in range(3)])
    acc[:, 2] -= 9.81
    gyro = np.column_stack([simulate_white_plus_rrw(n, RATE_HZ, 1e-4, 1e-6, rng) for _ in range(3)])
    path = tmp_path / "static.csv"
    write_imu_csv(path, np.arange(n) * 10_000, acc, gyro)
    return path


class TestCli:
    """`companion allan` end to end on a CSV recording."""

    def test_json_shape_and_values(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """--json prints exactly channels -> {tau_s, adev, N, B, K} in SI, six channels."""
        path = _static_csv(tmp_path)
        args = _parse([str(path), "--json"])
        assert allan_cli.run(args) == 0
        doc = json.loads(capsys.readouterr().out)
        assert list(doc) == ["channels"]
        assert list(doc["channels"]) == ["acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z"]
        for ch in doc["channels"].values():
            assert set(ch) == {"tau_s", "adev", "N", "B", "K"} and len(ch["tau_s"]) == len(ch["adev"])
        assert doc["channels"]["acc_x"]["N"] == pytest.approx(N_TRUE, rel=0.15)
        assert doc["channels"]["gyro_z"]["N"] == pytest.approx(1e-4, rel=0.15)

    def test_config_snippet_is_accepted_toml(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """--config-snippet prints TOML that the service's config accepts, with the fitted densities."""
        path = _static_csv(tmp_path)
        assert allan_cli.run(_parse([str(path), "--config-snippet", "--channels", "acc,gyro"])) == 0
        text = capsys.readouterr().out
        data = tomllib.loads(text)
        assert data.get("filter"), text
        from companion import config as service_config

        flat = service_config.flatten(data)  # raises ConfigError on an unknown key or a bad value
        acc_keys = [k for k in flat if "acc" in k]
        assert acc_keys and flat[acc_keys[0]] == pytest.approx(N_TRUE, rel=0.2)
        assert "m/s^2/sqrt(Hz)" in text
        # the bias random walks (K) are settings too, and reach the filter
        assert {"filter.accel_bias_rw", "filter.gyro_bias_rw"} <= set(flat), text
        assert "no such key" not in text
        from companion.service import filter_config_from

        fc = filter_config_from(service_config.build_config(overrides=flat))
        acc_k, gyro_k = float(flat["filter.accel_bias_rw"]), float(flat["filter.gyro_bias_rw"])
        assert acc_k > 0.0 and gyro_k > 0.0
        assert fc.acc_bias_rw == acc_k and fc.gyro_bias_rw == gyro_k

    def test_plot_window_and_channels(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """--window and --channels select the data; --plot writes a PNG."""
        path = _static_csv(tmp_path, seconds=120.0)
        png = tmp_path / "allan.png"
        assert allan_cli.run(_parse([str(path), "--channels", "gyro", "--window", "10:70", "--plot", str(png)])) == 0
        out = capsys.readouterr()
        assert "gyro_x" in out.out and "acc_x" not in out.out
        assert "10.00-69.99 s" in out.err
        assert png.stat().st_size > 10_000

    def test_bad_arguments(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A bad window, channel list or file is a clear error with exit code 2."""
        path = _static_csv(tmp_path, seconds=5.0)
        assert allan_cli.run(_parse([str(path), "--window", "5:1"])) == 2
        assert allan_cli.run(_parse([str(path), "--channels", "mag"])) == 2
        assert allan_cli.run(_parse([str(tmp_path / "missing.bin")])) == 2
        assert "START < END" in capsys.readouterr().err

    def test_window_outside_the_data(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A --window wholly outside the recording is refused with the log's span; one reaching past it is
        clamped with a warning that says so (the recording here spans 0-119.99 s)."""
        path = _static_csv(tmp_path, seconds=120.0)
        assert allan_cli.run(_parse([str(path), "--window", "200:300"])) == 2
        err = capsys.readouterr().err
        assert "--window 200:300 holds no IMU sample" in err and "0.00-119.99 s on the log clock" in err
        assert allan_cli.run(_parse([str(path), "--channels", "gyro", "--window", "60:300"])) == 0
        err = capsys.readouterr().err
        assert "warning: --window 60:300 reaches past the data" in err and "analysing 60.00-119.99 s" in err
        assert allan_cli.run(_parse([str(path), "--channels", "gyro", "--window", "60:"])) == 0
        assert "reaches past" not in capsys.readouterr().err  # an open end is not a mistake
        assert allan_cli.run(_parse([str(path), "--window", "50:50.05"])) == 2  # inside, but 5 samples
        assert "(the log's IMU data: 0.00-119.99 s on the log clock)" in capsys.readouterr().err

    def test_holes_use_longest_stretch(self) -> None:
        """A hole splits the record; the longest evenly sampled stretch is used."""
        t = np.concatenate([np.arange(100) * 10_000, 5_000_000 + np.arange(300) * 10_000])
        sl, rate, n_gaps = allan_cli.longest_gap_free(t)
        assert (sl.start, sl.stop, n_gaps) == (100, 400, 1) and rate == pytest.approx(100.0)


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    allan_cli.add_arguments(p)
    return p.parse_args(argv)


class TestStaticCheck:
    """The command warns when the recording does not look static."""

    def test_warns_on_motion_only(self) -> None:
        """Still noise: no warning; a turning, shaken IMU: both warnings."""
        rng = np.random.default_rng(9)
        acc = rng.normal(0, 0.01, (1000, 3)) + np.array([0.0, 0.0, -9.8])
        gyro = rng.normal(0, 5e-4, (1000, 3))
        assert allan_cli.static_warnings(acc, gyro) == []
        moving = allan_cli.static_warnings(
            acc + rng.normal(0, 1.0, (1000, 3)), gyro + np.sin(np.arange(1000) / 50)[:, None]
        )
        assert len(moving) == 2 and "gyro" in moving[0]


class TestEntryPoints:
    """The registered console commands reach these modules."""

    def test_companion_allan_and_bench(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`companion allan ... --json` and `sitl bench allan --sizes 2e4` run through the CLI registries."""
        from companion.cli import main as companion_main
        from sitl.cli import main as sitl_main

        path = _static_csv(tmp_path, seconds=60.0)
        assert companion_main(["allan", str(path), "--json", "--channels", "acc"]) == 0
        assert set(json.loads(capsys.readouterr().out)["channels"]) == {"acc_x", "acc_y", "acc_z"}
        assert sitl_main(["bench", "allan", "--sizes", "2e4", "--repeat", "1"]) == 0
        out = capsys.readouterr().out
        row = next(line for line in out.splitlines() if line.strip().startswith("20000"))
        assert float(row.split()[-1]) < 1e-9  # max relative difference against allantools
