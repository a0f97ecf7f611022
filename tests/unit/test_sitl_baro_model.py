"""sitl.baro_model: the barometer's statistics match its [baro] table, it runs through outages, and adding it
left every other simulated stream bit-identical."""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import zlib
from typing import Any

import numpy as np
import pytest

from estimator.baro import pressure_altitude_m, pressure_pa
from estimator.geodesy import Origin
from estimator.types import GnssGeodetic
from sitl.baro_model import quantise_scaled_pressure, simulate_baro
from sitl.gnss_model import NO_FIX_ACC_M, simulate_gnss
from sitl.imu_model import simulate_imu
from sitl.scenario import SCENARIO_DIR, BaroConfig, ScenarioError, load_scenario, parse_scenario
from sitl.sim import SimFlight, simulate

ORIGIN = Origin.from_deg(22.3193, 114.1694, 60.0)
QUIET = BaroConfig(noise_m=0.0, bias_rw_m_rts=0.0, offset_sigma_m=0.0, speed_coef_m_per_mps_sq=0.0)


def _static(down_m: float = -30.0, vel_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Any:
    """A truth function: the IMU held at one point with a given velocity (the model reads them separately)."""

    def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.tile([0.0, 0.0, down_m], (t.size, 1)), np.tile(np.asarray(vel_ned_mps, dtype=float), (t.size, 1)))

    return truth


def _run(cfg: BaroConfig, duration_s: float, seed: int = 1, **kw: Any) -> tuple[np.ndarray, np.ndarray, Any]:
    samples, truth = simulate_baro(np.random.default_rng(seed), cfg, duration_s, 10.0, ORIGIN, _static(**kw))
    t_us = np.array([s.t_us for s in samples], dtype=np.int64)
    alt = np.array([s.alt_m for s in samples])
    return t_us, alt, truth


@functools.cache
def _static_hour() -> tuple[np.ndarray, np.ndarray, Any]:
    """The default barometer held still for an hour (72 001 samples)."""
    return _run(BaroConfig(), 3600.0)


@functools.cache
def _hover(profile: str = "repeat") -> SimFlight:
    """hover-jam15 at its seed 1 (its own outage profile is "repeat")."""
    sc = load_scenario("hover-jam15")
    sc = dataclasses.replace(sc, outages=tuple(dataclasses.replace(o, profile=profile) for o in sc.outages))
    return simulate(sc, 1)


def _assert_same_streams(a: SimFlight, b: SimFlight) -> None:
    """IMU, AHRS and GNSS of two flights are bit-identical."""
    assert [s.t_us for s in a.imu] == [s.t_us for s in b.imu]
    assert np.array_equal(np.array([s.acc_body_mps2 for s in a.imu]), np.array([s.acc_body_mps2 for s in b.imu]))
    assert np.array_equal(np.array([s.gyro_body_radps for s in a.imu]), np.array([s.gyro_body_radps for s in b.imu]))
    assert np.array_equal(np.array([s.q_ned_from_body_wxyz for s in a.ahrs]),
                          np.array([s.q_ned_from_body_wxyz for s in b.ahrs]))
    _assert_same_gnss(a.gnss, b.gnss)


def _assert_same_gnss(a: list[GnssGeodetic], b: list[GnssGeodetic]) -> None:
    """Two GNSS report streams are bit-identical."""
    assert len(a) == len(b)
    nan3 = np.full(3, np.nan)
    for g, h in zip(a, b, strict=True):
        assert (g.t_us, g.lat_deg, g.lon_deg, g.alt_m, g.fix_type, g.hdop, g.vdop, g.h_acc_m, g.num_sats) == (
            h.t_us, h.lat_deg, h.lon_deg, h.alt_m, h.fix_type, h.hdop, h.vdop, h.h_acc_m, h.num_sats)
        assert np.array_equal(nan3 if g.vel_ned_mps is None else g.vel_ned_mps,
                              nan3 if h.vel_ned_mps is None else h.vel_ned_mps, equal_nan=True)


def _base() -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / "hover-jam15.toml").read_text(encoding="utf-8"))


class TestStatistics:
    def test_white_noise_matches_noise_m(self) -> None:
        """Over a long static flight the sample-to-sample scatter gives the configured white noise within 10 %."""
        # GIVEN a static barometer with the default noise and random walk for an hour
        _, alt, _ = _static_hour()
        # WHEN its samples are differenced (the walk adds only K^2 dt = 2e-5 m^2 to each difference)
        sigma = float(np.std(np.diff(alt))) / math.sqrt(2.0)
        # THEN the per-sample noise is noise_m
        assert sigma == pytest.approx(BaroConfig().noise_m, rel=0.10)

    def test_noise_is_gaussian_not_uniform(self) -> None:
        """The white noise has Gaussian tails (ArduPilot SITL's is uniform, bounded at SIM_BARO_RND)."""
        _, _, truth = _static_hour()
        n = truth.noise_m / BaroConfig().noise_m
        kurtosis = float(np.mean(n**4) / np.mean(n**2) ** 2)
        assert kurtosis == pytest.approx(3.0, abs=0.2)  # uniform would be 1.8
        assert np.max(np.abs(n)) > 3.5

    def test_random_walk_grows_with_the_square_root_of_time(self) -> None:
        """The bias wanders as bias_rw_m_rts sqrt(tau): the variance of tau-second changes is K^2 tau."""
        # GIVEN a barometer with only its random walk, sampled at 1 Hz for 40 000 s
        k = 0.02
        cfg = dataclasses.replace(QUIET, rate_hz=1.0, bias_rw_m_rts=k)
        _, alt, truth = _run(cfg, 40_000.0, seed=5)
        # WHEN the changes over 10 s and 100 s are measured on the reported stream
        for lag, tol in [(10, 0.1), (100, 0.2)]:
            d = alt[lag:] - alt[:-lag]
            # THEN their variance is K^2 tau
            assert float(np.mean(d**2)) == pytest.approx(k * k * lag, rel=tol)
        assert truth.bias_rw_m[0] == 0.0

    def test_offset_is_drawn_per_seed_with_offset_sigma_m(self) -> None:
        """Each seed draws one constant offset; over seeds they scatter with offset_sigma_m about zero."""
        cfg = dataclasses.replace(QUIET, offset_sigma_m=5.0)
        offsets = []
        for seed in range(400):
            _, alt, truth = _run(cfg, 1.0, seed=seed)
            # the whole stream sits offset_m from the true height (quantisation: 0.5 mm)
            np.testing.assert_allclose(alt - truth.height_m, truth.offset_m, atol=2e-3)
            offsets.append(truth.offset_m)
        assert float(np.std(offsets)) == pytest.approx(5.0, rel=0.12)
        assert abs(float(np.mean(offsets))) < 0.75  # 3 sigma of the mean of 400

    def test_scenario_baro_sits_its_offset_from_the_true_height(self) -> None:
        """In a simulated flight the baro reads the true height plus the seed's offset, scattered by its noise
        and walk."""
        f = _hover()
        assert f.baro_truth is not None
        alt = np.array([b.alt_m for b in f.baro])
        err = alt - f.baro_truth.height_m
        assert float(np.mean(err)) == pytest.approx(f.baro_truth.offset_m, abs=0.5)
        assert float(np.std(err)) == pytest.approx(0.3, rel=0.3)  # white noise plus 105 s of walk

    def test_height_is_the_true_height_above_msl(self) -> None:
        """The error-free reading is the true height: origin altitude minus down."""
        _, alt, truth = _run(QUIET, 2.0, down_m=-42.0)
        np.testing.assert_allclose(truth.height_m, ORIGIN.alt_m + 42.0, atol=1e-6)
        np.testing.assert_allclose(alt, ORIGIN.alt_m + 42.0, atol=1e-3)


class TestSpeedTerm:
    def test_one_metre_high_at_ten_metres_per_second(self) -> None:
        """At 10 m/s horizontal the default static-port error reads 1 m high, whatever the direction."""
        cfg = dataclasses.replace(QUIET, speed_coef_m_per_mps_sq=BaroConfig().speed_coef_m_per_mps_sq)
        for vel in [(10.0, 0.0, 0.0), (0.0, -10.0, 0.0), (6.0, 8.0, 0.0)]:
            _, alt, truth = _run(cfg, 1.0, vel_ned_mps=vel)
            np.testing.assert_allclose(alt - truth.height_m, 1.0, atol=1e-3)
            np.testing.assert_allclose(truth.speed_err_m, 1.0, atol=1e-12)

    def test_quadratic_in_speed_and_blind_to_climb(self) -> None:
        """Twice the speed is four times the error; vertical speed alone gives none; a negative coefficient
        reads low."""
        cfg = dataclasses.replace(QUIET, speed_coef_m_per_mps_sq=0.01)
        _, alt, truth = _run(cfg, 1.0, vel_ned_mps=(20.0, 0.0, 0.0))
        np.testing.assert_allclose(alt - truth.height_m, 4.0, atol=1e-3)
        _, alt, truth = _run(cfg, 1.0, vel_ned_mps=(0.0, 0.0, -3.0))
        np.testing.assert_allclose(alt - truth.height_m, 0.0, atol=1e-3)
        _, alt, truth = _run(dataclasses.replace(cfg, speed_coef_m_per_mps_sq=-0.01), 1.0,
                             vel_ned_mps=(10.0, 0.0, 0.0))
        np.testing.assert_allclose(alt - truth.height_m, -1.0, atol=1e-3)

    def test_cruise_scenario_reads_high_in_forward_flight(self) -> None:
        """In cruise-jam15 (8 m/s legs) the speed term is 0.64 m at cruise speed and zero in the hover."""
        f = simulate(load_scenario("cruise-jam15"), 2)
        assert f.baro_truth is not None
        _, vel, _ = f.truth_at(np.array([b.t_us for b in f.baro]))
        v_h = np.hypot(vel[:, 0], vel[:, 1])
        np.testing.assert_allclose(f.baro_truth.speed_err_m, 0.01 * v_h**2, atol=1e-12)
        assert float(np.max(f.baro_truth.speed_err_m)) == pytest.approx(0.64, abs=0.05)
        assert float(f.baro_truth.speed_err_m[0]) < 1e-3


class TestRateAndClock:
    def test_default_twenty_hertz_on_the_imu_clock(self) -> None:
        """Samples every 50 ms from the first IMU instant, one per rate period over the flight."""
        t_us, _, _ = _run(BaroConfig(), 30.0)
        assert t_us[0] == 10_000_000 and t_us.size == 30 * 20 + 1
        assert set(np.diff(t_us).tolist()) == {50_000}

    def test_configured_rate(self) -> None:
        """rate_hz = 5 gives 200 ms steps."""
        t_us, _, _ = _run(dataclasses.replace(BaroConfig(), rate_hz=5.0), 30.0)
        assert t_us.size == 151 and set(np.diff(t_us).tolist()) == {200_000}

    def test_scaled_pressure_round_trip_is_exact(self) -> None:
        """The samples are already what float32 hPa carries: re-encoding them changes nothing."""
        _, alt, _ = _run(BaroConfig(), 60.0)
        for a in alt[:300]:
            press = float(np.float32(pressure_pa(float(a)) / 100.0))
            assert pressure_altitude_m(press * 100.0) == a
            assert quantise_scaled_pressure(float(a)) == a


class TestOutage:
    @pytest.mark.parametrize("profile", ["repeat", "silence", "zeros"])
    def test_keeps_running_through_gnss_outages(self, profile: str) -> None:
        """Jamming does not touch the barometer: it samples at its rate, with its usual error, inside the window."""
        f = _hover(profile=profile)
        start, end = f.outages[0]
        t = np.array([b.t_us for b in f.baro])
        inside = (t >= start) & (t < end)
        assert int(inside.sum()) == round((end - start) / 50_000)
        assert set(np.diff(t).tolist()) == {50_000}
        assert f.baro_truth is not None
        err = np.array([b.alt_m for b in f.baro]) - f.baro_truth.height_m
        assert abs(float(np.mean(err[inside])) - float(np.mean(err[~inside]))) < 0.5
        # while the GNSS there is silent, zeros or a frozen repeat that says it has no accuracy
        assert all(g.h_acc_m == NO_FIX_ACC_M for g in f.gnss if start <= g.t_us < end)

    def test_replay_input_carries_the_baro_to_scaled_pressure(self) -> None:
        """from_scenario passes the flight's barometer into ReplayInput.baro, and the replay's SCALED_PRESSURE
        decodes back to the same altitudes."""
        from sitl.replay import _mav, build_timeline
        from sitl.replay_source import from_scenario

        inp = from_scenario("hover-jam15", seed=1)
        assert inp.baro == _hover().baro
        mav = _mav()
        msgs = [m for _, m in build_timeline(inp, mav) if m.get_type() == "SCALED_PRESSURE"]
        assert len(msgs) == len(inp.baro)
        for b, m in list(zip(inp.baro, msgs, strict=True))[::50]:
            back = _mav().parse_buffer(m.pack(mav))[0]
            assert back.time_boot_ms == b.t_us // 1000
            assert pressure_altitude_m(back.press_abs * 100.0) == b.alt_m


class TestScenarioTable:
    def test_defaults_without_a_table(self) -> None:
        """A scenario without [baro] gets the default barometer."""
        assert parse_scenario(_base(), source="ok.toml").baro == BaroConfig()

    def test_keys_are_read(self) -> None:
        """Every key of [baro] reaches the config."""
        data = _base()
        data["baro"] = {"enabled": True, "rate_hz": 10, "noise_m": 0.5, "bias_rw_m_rts": 0.01,
                        "offset_sigma_m": 2.0, "speed_coef_m_per_mps_sq": -0.005}
        assert parse_scenario(data, source="ok.toml").baro == BaroConfig(
            rate_hz=10.0, noise_m=0.5, bias_rw_m_rts=0.01, offset_sigma_m=2.0, speed_coef_m_per_mps_sq=-0.005)

    @pytest.mark.parametrize(("table", "needle"), [
        ({"noise_mm": 0.3}, "[baro]: unknown key 'noise_mm' (allowed keys: bias_rw_m_rts, enabled, "),
        ({"enabled": 1}, "[baro]: enabled: expected true or false, got 1 (int)"),
        ({"rate_hz": 0}, "[baro]: rate_hz: expected a number > 0"),
        ({"rate_hz": 400}, "[baro]: rate_hz: expected a number <= 100"),
        ({"noise_m": -0.1}, "[baro]: noise_m: expected a number >= 0"),
        ({"speed_coef_m_per_mps_sq": 1.0}, "[baro]: speed_coef_m_per_mps_sq: expected a number <= 0.1"),
    ])
    def test_bad_table_is_an_error(self, table: dict[str, Any], needle: str) -> None:
        """A misspelt key, a wrong type or an out-of-range value in [baro] is refused, naming it."""
        data = _base()
        data["baro"] = table
        with pytest.raises(ScenarioError) as exc:
            parse_scenario(data, source="bad.toml")
        assert needle in str(exc.value)

    def test_disabled_gives_no_samples(self) -> None:
        """enabled = false: the flight has no barometer, and nothing else changes."""
        data = _base()
        data["baro"] = {"enabled": False}
        f = simulate(parse_scenario(data, source="off.toml"), 1)
        assert f.baro == [] and f.baro_truth is not None and f.baro_truth.t_s.size == 0
        _assert_same_streams(f, _hover())


class TestOtherStreamsUnchanged:
    def test_spawn_four_keeps_the_first_three_children(self) -> None:
        """numpy: Generator.spawn(4) gives the same first three child streams as spawn(3)."""
        seq = [3, zlib.crc32(b"cruise-jam15")]
        three = np.random.default_rng(np.random.SeedSequence(seq)).spawn(3)
        four = np.random.default_rng(np.random.SeedSequence(seq)).spawn(4)
        for a, b in zip(three, four[:3], strict=True):
            assert np.array_equal(a.standard_normal(1000), b.standard_normal(1000))
        assert not np.array_equal(three[0].standard_normal(10), four[3].standard_normal(10))

    def test_imu_and_gnss_are_what_the_three_stream_simulator_drew(self) -> None:
        """simulate()'s IMU and GNSS are bit-identical to the models run on spawn(3)'s children, the draw the
        simulator made before it had a barometer."""
        # GIVEN a scenario and seed, and the random streams as the simulator spawned them before the barometer
        sc = load_scenario("cruise-jam15")
        seed = 3
        r_imu, _r_ahrs, r_gnss = np.random.default_rng(
            np.random.SeedSequence([seed, zlib.crc32(sc.name.encode())])).spawn(3)
        # WHEN the flight is simulated now (four streams)
        f = simulate(sc, seed)
        # THEN the IMU stream equals the IMU model fed the first of the three streams
        t_s = f.flight_s(f.truth.t_us)
        acc, gyro, _ = simulate_imu(r_imu, sc.imu, t_s, f.truth.acc_body_mps2, f.truth.gyro_body_radps)
        assert np.array_equal(np.array([s.acc_body_mps2 for s in f.imu]), acc)
        assert np.array_equal(np.array([s.gyro_body_radps for s in f.imu]), gyro)
        # AND the GNSS equals the receiver model fed the third
        lever = f.lever_arm_body_m

        def antenna_truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            k = f.trajectory.at(t)
            p = k.pos_ned_m + np.einsum("nij,j->ni", k.rot_ned_from_body, lever)
            v = k.vel_ned_mps + np.einsum("nij,nj->ni", k.rot_ned_from_body, np.cross(k.omega_nb_body_radps, lever))
            return p, v

        gnss, _ = simulate_gnss(r_gnss, sc.gnss, sc.outages, sc.duration_s, sc.start_time_s, f.origin, antenna_truth)
        _assert_same_gnss(gnss, f.gnss)

    def test_baro_settings_do_not_move_the_other_streams(self) -> None:
        """Changing the barometer's rate and noise changes its own stream only."""
        data = _base()
        data["baro"] = {"rate_hz": 7.0, "noise_m": 2.0}
        f = simulate(parse_scenario(data, source="b.toml"), 1)
        on = _hover()
        assert len(f.baro) == 7 * 105 + 1 != len(on.baro)
        _assert_same_streams(f, on)
