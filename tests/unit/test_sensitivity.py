"""sitl.analyze_sensitivity: the Monte Carlo of section II-A ranks acceleration over attitude (Fig. 3)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from sitl import analyze_sensitivity as sens

SIGMA_ATT = np.radians(sens.PAPER_SIGMA_ATT_DEG)


class TestModel:
    """The position-error equation (3)-(4) under the paper's assumptions."""

    def test_linear_terms(self) -> None:
        """Level and static: north error = (a_x - g pitch) T^2/2, east = (a_y + g roll) T^2/2, down = a_z T^2/2."""
        X = np.array([[0.01, 0.02, 0.5, 0.1, 0.2, 0.3]])
        dp = sens.position_error(X, 10.0)[0]
        g = sens.G_MPS2
        assert dp == pytest.approx([50 * (0.1 - g * 0.02), 50 * (0.2 + g * 0.01), 50 * 0.3])

    def test_exact_matches_linear_for_small_errors(self) -> None:
        """Eq. (5)'s rotation and the kept products agree with I + Gamma to second order."""
        rng = np.random.default_rng(2)
        X = rng.standard_normal((500, 6)) * np.r_[np.radians([0.1] * 3), [0.01] * 3]
        att = np.radians([10.0, -5.0, 120.0])

        def gap(scale: float) -> float:
            lin = sens.position_error(scale * X, 15.0, att)
            exact = sens.position_error(scale * X, 15.0, att, exact=True)
            return float(np.max(np.abs(exact - lin)) / np.max(np.abs(lin)))

        # the neglected terms are second order: below 1 % of the first-order error, half that at half the errors
        assert gap(1.0) < 1e-2
        assert gap(1.0) / gap(0.5) == pytest.approx(2.0, rel=0.25)  # relative gap ~ error size


class TestIndices:
    """Correlations and Sobol indices say which input dominates, and the estimator is right."""

    def test_paper_magnitudes_acceleration_dominates(self) -> None:
        """MTi attitude errors vs a vibrating accelerometer: acceleration dominates (index and r)."""
        res = sens.analyse(5000, SIGMA_ATT, np.full(3, 0.5), 15.0, seed=1)
        for o in (0, 1):  # north, east
            assert res.group_first["acceleration"][o] > 0.9 > 0.1 > res.group_first["attitude"][o]
            assert np.max(np.abs(res.corr[o, 3:])) > 0.95 > 0.3 > np.max(np.abs(res.corr[o, :3]))

    def test_quiet_accelerometer_attitude_dominates(self) -> None:
        """A bench accelerometer (0.02 m/s^2) flips it: the attitude error dominates north and east."""
        res = sens.analyse(5000, SIGMA_ATT, np.full(3, 0.02), 15.0, seed=1)
        for o in (0, 1):
            assert res.group_first["attitude"][o] > 0.8 > 0.2 > res.group_first["acceleration"][o]
            assert np.max(np.abs(res.corr[o, :3])) > np.max(np.abs(res.corr[o, 3:]))
        # down has no first-order attitude term
        assert res.group_first["acceleration"][2] == pytest.approx(1.0, abs=0.05)

    def test_saltelli_matches_analytic_linear_indices(self) -> None:
        """For the linear model S_i = c_i^2 sigma_i^2 / Var(Y); the estimator agrees within MC error."""
        sigma_acc = np.array([0.1, 0.1, 0.1])
        res = sens.analyse(20_000, SIGMA_ATT, sigma_acc, 15.0, seed=3)
        g = sens.G_MPS2
        # north = (a_x - g pitch) T^2 / 2
        var_pitch, var_ax = (g * SIGMA_ATT[1]) ** 2, sigma_acc[0] ** 2
        s_pitch = var_pitch / (var_pitch + var_ax)
        assert res.first_order[0, 1] == pytest.approx(s_pitch, abs=0.03)
        assert res.first_order[0, 3] == pytest.approx(1 - s_pitch, abs=0.03)
        assert res.total[0, 1] == pytest.approx(s_pitch, abs=0.03)
        assert np.nansum(res.first_order[0]) == pytest.approx(1.0, abs=0.05)
        assert res.spread_m[0] == pytest.approx(112.5 * math.sqrt(var_pitch + var_ax), rel=0.03)


class TestCommand:
    """`sitl analyze sensitivity` prints the figures and writes the plot."""

    def test_run_prints_and_plots(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """Default run: acceleration is the dominant group; the PNG is written."""
        p = argparse.ArgumentParser()
        sens.add_arguments(p)
        png = tmp_path / "fig3.png"
        assert sens.run(p.parse_args(["--samples", "2000", "--plot", str(png)])) == 0
        out = capsys.readouterr().out
        assert "dominant: acceleration" in out and "S_i" in out
        assert png.stat().st_size > 20_000
        assert sens.run(p.parse_args(["--sigma-acc", "1,2"])) == 2
