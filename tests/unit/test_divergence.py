"""sitl.analyze_divergence: integrated white noise grows as T^1.5, a random walk as T^2.5 (Fig. 5/6)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from companion.logsource import write_imu_csv
from sitl import analyze_divergence as div

DT_S = 0.01


class TestGrowthLaws:
    """Slopes of the RMS position spread against time on synthetic data (no mean removal)."""

    def test_white_noise_three_halves(self) -> None:
        """Double-integrated white noise: RMS position ~ T^1.5."""
        rng = np.random.default_rng(1)
        _, pos = div.integrate(div.simulate_white(400, 2000, 0.1, rng), DT_S)
        t = np.arange(1, 2001, dtype=np.float64) * DT_S
        assert div.growth_exponent(pos, t, 1.0) == pytest.approx(1.5, abs=0.1)

    def test_random_walk_five_halves(self) -> None:
        """Double-integrated random-walk acceleration: RMS position ~ T^2.5."""
        rng = np.random.default_rng(2)
        _, pos = div.integrate(div.simulate_random_walk(400, 2000, 0.1, rng), DT_S)
        t = np.arange(1, 2001, dtype=np.float64) * DT_S
        assert div.growth_exponent(pos, t, 1.0) == pytest.approx(2.5, abs=0.1)

    def test_constant_bias_square(self) -> None:
        """A constant bias: position = b T^2 / 2 exactly (eq. 7), exponent 2."""
        acc = np.full((1, 1000), 0.2)
        vel, pos = div.integrate(acc, DT_S)
        t = np.arange(1, 1001, dtype=np.float64) * DT_S
        assert vel[0, -1] == pytest.approx(0.2 * 10.0)
        assert pos[0, -1] == pytest.approx(0.1 * 10.0 * 10.01, rel=1e-9)  # Euler steps: b dt^2 n (n+1) / 2
        assert div.growth_exponent(pos, t, 1.0) == pytest.approx(2.0, abs=0.02)

    def test_matched_magnitudes(self) -> None:
        """The random walk's RMS over a series equals the white noise's std (the matching rule)."""
        rng = np.random.default_rng(3)
        rw = div.simulate_random_walk(2000, 500, 0.05, rng)
        assert np.sqrt(np.mean(rw**2)) == pytest.approx(0.05, rel=0.05)

    def test_mean_removal(self) -> None:
        """'first' removes the first seconds' mean, 'all' the whole mean, 'none' nothing; bad names raise."""
        a = np.vstack([np.r_[np.ones(10), 3 * np.ones(10)]])
        assert div.remove_mean(a, "first", 10)[0, -1] == pytest.approx(2.0)
        assert div.remove_mean(a, "all", 10).mean() == pytest.approx(0.0)
        assert np.array_equal(div.remove_mean(a, "none", 10), a)
        with pytest.raises(ValueError, match="remove-mean"):
            div.remove_mean(a, "median", 10)


class TestCommand:
    """`sitl analyze divergence` on a CSV recording prints the spreads and writes the plot."""

    def test_run_on_csv(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """30 s of static white noise at 100 Hz: 9 series, three rows of figures, a PNG."""
        rng = np.random.default_rng(4)
        n = 3000
        acc = rng.standard_normal((n, 3)) * 0.02 + np.array([0.1, -0.2, -9.8])
        path = tmp_path / "static.csv"
        write_imu_csv(path, np.arange(n) * 10_000, acc, np.zeros((n, 3)))
        png = tmp_path / "fig56.png"
        p = argparse.ArgumentParser()
        div.add_arguments(p)
        assert div.run(p.parse_args([str(path), "--plot", str(png)])) == 0
        out = capsys.readouterr().out
        assert "9 series of 10 s" in out and "random walk" in out and "white noise" in out
        assert png.stat().st_size > 20_000
        assert div.run(p.parse_args([str(path), "--length", "100"])) == 2  # longer than the data

    @pytest.mark.skipif(not div.DEFAULT_LOG.exists(), reason="shared flight-log folder not present")
    def test_run_on_log171_static_window(self, capsys: pytest.CaptureFixture[str]) -> None:
        """The default input: log171's still stretch (28.5-72.5 s) gives 4 pieces x 3 axes of 10 s."""
        p = argparse.ArgumentParser()
        div.add_arguments(p)
        assert div.run(p.parse_args([])) == 0
        out = capsys.readouterr().out
        assert "28.50-72.49 s, 12 series of 10 s" in out
        real = next(line for line in out.splitlines() if line.strip().startswith("static recording"))
        v_rms, p_rms = (float(x) for x in real.split()[2:4])
        assert 1e-4 < v_rms < 0.1 and 1e-4 < p_rms < 1.0  # metres, not gravity integrated (kilometres)
