"""Statistical consistency of NavFilter on simulated flight (seeded): NIS and normalised errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from estimator.filter import FilterConfig, NavFilter
from tests.consistency.simdata import simulate

LEVER = (0.3, 0.1, -0.2)


def _run(cfg: FilterConfig, seed: int) -> tuple[dict[str, list[float]], np.ndarray, np.ndarray]:
    sim = simulate(seed, 50.0, lever_body_m=LEVER)
    f = NavFilter(dataclasses.replace(cfg, lever_arm_body_m=LEVER))
    f.initialize(0, sim.pos[0] + np.array([1.0, -1.0, 0.5]), sim.vel[0], sim.quat[0])
    nis: dict[str, list[float]] = {"gnss_pos": [], "gnss_vel": [], "attitude": []}
    ep, ev = [], []
    for k in range(1, len(sim.t_us)):
        f.predict(sim.imu[k - 1])
        if k in sim.gnss:
            for r in f.update_gnss(sim.gnss[k]):
                assert r.fused, r.reason
                if k > 1000:
                    nis[r.source].append(r.nis)
        if k in sim.att:
            r = f.update_attitude(sim.att[k])
            if k > 1000:
                nis["attitude"].append(r.nis)
        if k > 1000:  # after the first 10 s (initial transient)
            s = f.state()
            ep.append((s.pos_ned_m - sim.pos[k]) / np.sqrt(np.diag(s.pos_cov_ned_m2)))
            ev.append((s.vel_ned_mps - sim.vel[k]) / np.sqrt(np.diag(s.vel_cov_ned_m2ps2)))
    return nis, np.array(ep), np.array(ev)


class TestConsistency:
    """The filter's reported covariances match its actual errors on data that fits its model."""

    @pytest.mark.parametrize(
        "cfg",
        [FilterConfig(), dataclasses.replace(FilterConfig(), pps=False), FilterConfig.benchmark()],
        ids=["default", "default-no-pps", "benchmark"],
    )
    def test_nis_and_normalised_errors(self, cfg: FilterConfig) -> None:
        """Mean NIS of every channel lies in the 95% chi-square band; rms(error/sigma) < 1.5 per axis."""
        nis, ep, ev = _run(cfg, seed=4)
        for source, values in nis.items():
            n = len(values)
            assert n > 350, source
            lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
            assert lo < np.mean(values) < hi, (source, np.mean(values), lo, hi)
        rms_p = np.sqrt(np.mean(ep**2, axis=0))
        rms_v = np.sqrt(np.mean(ev**2, axis=0))
        assert (rms_p < 1.5).all(), rms_p
        assert (rms_v < 1.5).all(), rms_v
        # and not grossly pessimistic either (a filter that reports huge sigmas would pass the bound)
        assert (rms_p > 0.3).all() and (rms_v > 0.3).all()
