"""The IMU front end (estimator.imu_deltas): coning and sculling against closed-form truths, equivalence
with the per-sample path at equal rates, holes in the stream, and the MTi model's vibration aliasing."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.special import j1

from estimator import model as M
from estimator.filter import FilterConfig, NavFilter
from estimator.geodesy import earth_rate_ned_radps, fix_from_geodetic
from estimator.imu_deltas import DeltaAccumulator, increment
from estimator.quaternion import dcm_from_quat, quat_conj, quat_log, quat_multiply
from estimator.types import FloatArray, GnssFix, ImuIncrement, ImuSample

RATE_HZ = 400.0
DT_US = 2_500
STEP_US = 10_000  # the filter at 100 Hz
LOG171 = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "flightlogs" / \
    "ardupilot-copter-quad-ac33dev-2015-log171.bin"


def _increments(samples: list[ImuSample], step_us: int = STEP_US) -> list[ImuSample]:
    """The first sample (where the filter starts) and the equivalent samples of every finished step."""
    acc = DeltaAccumulator(step_us)
    acc.start(samples[0])
    out = [samples[0]]
    for s in samples[1:]:
        e = acc.push(s)
        if e is not None:
            out.append(e)
    return out


def _strapdown(samples: list[ImuSample], grav_ned_mps2: FloatArray, x0: FloatArray | None = None) -> FloatArray:
    """The filter's process model (eqs. (12)-(16), ``model.propagate``) on one state row, biases zero."""
    X = np.zeros((1, M.N_STATE))
    X[0, 6] = 1.0
    if x0 is not None:
        X[0, :10] = x0[:10]
    t_prev = samples[0].t_us
    for s in samples[1:]:
        X = M.propagate(X, s.acc_body_mps2, s.gyro_body_radps, (s.t_us - t_prev) * 1e-6, grav_ned_mps2)
        X[0, M.QUAT] /= np.linalg.norm(X[0, M.QUAT])
        t_prev = s.t_us
    out: FloatArray = X[0]
    return out


def _angle_deg(q_a: FloatArray, q_b: FloatArray) -> float:
    return math.degrees(float(np.linalg.norm(quat_log(quat_multiply(quat_conj(q_a), q_b)))))


class TestConing:
    """Classic coning (Savage 1998): a body axis sweeping a cone; the attitude is periodic, the rates are not."""

    BETA_RAD = math.radians(2.0)
    OMEGA_RADPS = 2.0 * math.pi * 5.0
    SECONDS = 10.0

    def q_true(self, t_s: float) -> FloatArray:
        s, c = math.sin(self.BETA_RAD / 2), math.cos(self.BETA_RAD / 2)
        return np.array([c, 0.0, s * math.cos(self.OMEGA_RADPS * t_s), s * math.sin(self.OMEGA_RADPS * t_s)])

    def w_true(self, t_s: float) -> FloatArray:
        """omega = 2 conj(q) ⊗ dq/dt of q_true, in closed form."""
        b, w = self.BETA_RAD, self.OMEGA_RADPS
        return np.array([-2.0 * w * math.sin(b / 2) ** 2, -w * math.sin(b) * math.sin(w * t_s),
                         w * math.sin(b) * math.cos(w * t_s)])

    def errors_deg(self) -> dict[str, float]:
        n = int(self.SECONDS * RATE_HZ)
        samples = [ImuSample(k * DT_US, np.zeros(3), self.w_true(k * DT_US * 1e-6)) for k in range(n + 1)]
        q0, q_end = self.q_true(0.0), self.q_true(self.SECONDS)
        out = {}
        for name, ss in (("increments_100hz", _increments(samples)), ("samples_100hz", samples[::4]),
                         ("samples_400hz", samples)):
            x = _strapdown(ss, np.zeros(3))
            out[name] = _angle_deg(q_end, quat_multiply(q0, x[M.QUAT]))
        return out

    def test_increments_do_not_drift(self) -> None:
        """GIVEN a 2° 5 Hz cone sampled at 400 Hz WHEN integrated for 10 s THEN the 100 Hz increments stay
        within 0.001° of the closed-form attitude, the 100 Hz single samples drift 0.09°, the 400 Hz ones 0.006°."""
        e = self.errors_deg()
        print(e)
        assert e["increments_100hz"] < 1e-3
        assert e["samples_100hz"] > 0.05
        assert e["samples_400hz"] > 20 * e["increments_100hz"]


class TestSculling:
    """Classic sculling: roll oscillation φ0 sin Ωt in phase with a body-y specific force A sin Ωt."""

    PHI0_RAD = math.radians(2.0)
    A_MPS2 = 2.0
    OMEGA_RADPS = 2.0 * math.pi * 5.0
    SECONDS = 10.0  # whole periods

    def test_increments_rectify_like_the_truth(self) -> None:
        """GIVEN the sculling motion at 400 Hz WHEN integrated for 10 s THEN the velocity is the closed form
        (0, 0, A T J1(φ0)) within 1e-5 m/s with increments; single samples miss it by > 1e-4 (400 Hz) and
        > 1e-3 m/s (100 Hz)."""
        w, phi0, a = self.OMEGA_RADPS, self.PHI0_RAD, self.A_MPS2
        n = int(self.SECONDS * RATE_HZ)
        samples = []
        for k in range(n + 1):
            t = k * DT_US * 1e-6
            samples.append(ImuSample(k * DT_US, np.array([0.0, a * math.sin(w * t), 0.0]),
                                     np.array([phi0 * w * math.cos(w * t), 0.0, 0.0])))
        # roll φ(t) about x: the NED specific force is (0, A sinΩt cos φ, A sinΩt sin φ); over whole periods
        # the mean of sin(x) sin(φ0 sin x) is J1(φ0) and that of sin(x) cos(φ0 sin x) is 0
        v_true = np.array([0.0, 0.0, a * self.SECONDS * float(j1(phi0))])
        err = {name: float(np.linalg.norm(_strapdown(ss, np.zeros(3))[M.VEL] - v_true))
               for name, ss in (("increments_100hz", _increments(samples)), ("samples_100hz", samples[::4]),
                                ("samples_400hz", samples))}
        print(err)
        assert err["increments_100hz"] < 1e-5
        assert err["samples_400hz"] > 1e-4
        assert err["samples_100hz"] > 1e-3


class TestSensorIncrements:
    """An IMU that integrates itself (an MTi's DeltaQ / DeltaV): the increments of the closed-form motions
    above, each exact over its 400 Hz interval, composed into 100 Hz filter steps."""

    @staticmethod
    def _gauss_legendre(f: Callable[[float], FloatArray], a: float, b: float) -> FloatArray:
        x, w = np.polynomial.legendre.leggauss(8)
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        out: FloatArray = half * np.sum([wi * f(mid + half * xi) for xi, wi in zip(x, w, strict=True)], axis=0)
        return out

    def test_coning_increments_compose_exactly(self) -> None:
        """GIVEN the 2° 5 Hz cone's exact dq per 400 Hz interval (conj(q(t-dt)) ⊗ q(t)) WHEN composed into
        100 Hz steps, or handed over one by one, and integrated by the filter model THEN the attitude after
        10 s is the closed form within 1e-7° (the rate samples' increments: 1e-4°)."""
        cone = TestConing()
        n = int(cone.SECONDS * RATE_HZ)
        incs: list[ImuSample] = [ImuSample(0, np.zeros(3), cone.w_true(0.0))]
        for k in range(1, n + 1):
            dq = quat_multiply(quat_conj(cone.q_true((k - 1) * DT_US * 1e-6)), cone.q_true(k * DT_US * 1e-6))
            inc = increment(k * DT_US, DT_US, dq, (0.0, 0.0, 0.0))
            assert inc is not None
            incs.append(inc)
        q0, q_end = cone.q_true(0.0), cone.q_true(cone.SECONDS)
        err = {name: _angle_deg(q_end, quat_multiply(q0, _strapdown(ss, np.zeros(3))[M.QUAT]))
               for name, ss in (("composed_100hz", _increments(incs)), ("one_by_one", incs))}
        print(err)
        assert err["composed_100hz"] < 1e-7
        assert err["one_by_one"] < 1e-7

    def test_sculling_increments_compose_exactly(self) -> None:
        """GIVEN the sculling motion's exact dq and dv per 400 Hz interval (dv in the interval's start frame,
        Gauss-Legendre) WHEN composed into 100 Hz steps THEN the velocity after 10 s is the closed form
        (0, 0, A T J1(φ0)) within 1e-8 m/s."""
        sc = TestSculling()
        w, phi0, a = sc.OMEGA_RADPS, sc.PHI0_RAD, sc.A_MPS2
        n = int(sc.SECONDS * RATE_HZ)
        incs: list[ImuSample] = [ImuSample(0, np.zeros(3), np.array([phi0 * w, 0.0, 0.0]))]
        for k in range(1, n + 1):
            t0, t1 = (k - 1) * DT_US * 1e-6, k * DT_US * 1e-6
            roll0 = phi0 * math.sin(w * t0)

            def f_start(t: float, roll0: float = roll0) -> FloatArray:
                d = phi0 * math.sin(w * t) - roll0  # the body's roll since the interval's start
                return np.array([0.0, a * math.sin(w * t) * math.cos(d), a * math.sin(w * t) * math.sin(d)])

            d1 = phi0 * math.sin(w * t1) - roll0
            inc = increment(k * DT_US, DT_US, (math.cos(d1 / 2), math.sin(d1 / 2), 0.0, 0.0),
                            self._gauss_legendre(f_start, t0, t1))
            assert inc is not None
            incs.append(inc)
        v_true = np.array([0.0, 0.0, a * sc.SECONDS * float(j1(phi0))])
        err = float(np.linalg.norm(_strapdown(_increments(incs), np.zeros(3))[M.VEL] - v_true))
        print(err)
        assert err < 1e-8

    def test_a_lone_increment_is_its_equivalent_sample(self) -> None:
        """GIVEN one increment WHEN the filter model holds its equivalent sample over the interval THEN the
        attitude and velocity change are exactly dq and C(q_start) dv."""
        dq = np.array([math.cos(0.05), math.sin(0.05) * 0.6, 0.0, math.sin(0.05) * 0.8])
        dv = np.array([0.3, -0.2, -0.1])
        inc = increment(10_000, 10_000, dq, dv)
        assert inc is not None and isinstance(inc, ImuIncrement)
        x = _strapdown([ImuSample(0, np.zeros(3), np.zeros(3)), inc], np.zeros(3))
        np.testing.assert_allclose(x[M.QUAT], dq, atol=1e-12)
        np.testing.assert_allclose(x[M.VEL], dv, atol=1e-12)

    def test_mixed_step_composes_both(self) -> None:
        """GIVEN a constant rotation fed as rate samples, then increments, then samples again, in one step
        WHEN the step closes THEN its rotation is the rate times the step (the kinds compose)."""
        w_radps = np.array([0.3, -0.2, 0.5])
        acc = DeltaAccumulator(STEP_US)
        acc.start(ImuSample(0, np.zeros(3), w_radps))
        out = [acc.push(ImuSample(DT_US, np.zeros(3), w_radps))]
        th = w_radps * DT_US * 1e-6
        ang = float(np.linalg.norm(th))
        dq = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * th / ang])
        for k in (2, 3):
            out.append(acc.push(increment(k * DT_US, DT_US, dq, np.zeros(3))))  # type: ignore[arg-type]
        out.append(acc.push(ImuSample(4 * DT_US, np.zeros(3), w_radps)))
        assert out[:3] == [None, None, None] and out[3] is not None
        np.testing.assert_allclose(out[3].gyro_body_radps, w_radps, rtol=1e-9)

    @pytest.mark.parametrize(("dq", "dv", "dt_us"), [
        ((1.1, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2_500),  # not a unit quaternion
        ((1.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0), 2_500),
        ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0),
    ])
    def test_invalid_increments_rejected(self, dq: tuple[float, ...], dv: tuple[float, ...], dt_us: int) -> None:
        """GIVEN a dq that is not a rotation, a NaN dv or no interval WHEN made THEN None; pushed as an
        ImuIncrement THEN rejected and counted, the step unchanged."""
        assert increment(2_500, dt_us, dq, dv) is None
        acc = DeltaAccumulator(STEP_US)
        acc.start(ImuSample(0, np.zeros(3), np.zeros(3)))
        acc.push(ImuSample(DT_US, np.zeros(3), np.zeros(3)))
        bad = ImuIncrement(2 * DT_US, np.zeros(3), np.zeros(3), dt_us, dq, dv)  # type: ignore[arg-type]
        assert acc.push(bad) is None
        assert acc.rejected == 1 and acc.pending == 1 and "increment" in acc.last_rejection


def _run_filter(imu: list[ImuSample], fixes: dict[int, GnssFix], via_accumulator: bool) -> NavFilter:
    """NavFilter over a stream with GNSS updates at their sample index; optionally through the front end."""
    f = NavFilter(FilterConfig())
    s0 = imu[0]
    f.initialize(s0.t_us, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    acc = DeltaAccumulator(STEP_US)
    acc.start(s0)
    for k, s in enumerate(imu[1:], start=1):
        step = acc.push(s) if via_accumulator else s
        if step is not None:
            f.predict(step)
        fix = fixes.get(k)
        if fix is not None:
            f.update_gnss(fix)
    return f


class TestEqualRates:
    """Input not faster than filter.rate_hz: the filter gets exactly the samples it got before."""

    def _check_same(self, imu: list[ImuSample], fixes: dict[int, GnssFix]) -> None:
        a = _run_filter(imu, fixes, via_accumulator=False)
        b = _run_filter(imu, fixes, via_accumulator=True)
        assert a.imu_steps == b.imu_steps > 0.99 * (len(imu) - 1)
        assert a.imu_gaps == b.imu_gaps
        np.testing.assert_allclose(b.x, a.x, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(b.P, a.P, rtol=0.0, atol=1e-15)

    def test_simulator_100hz(self) -> None:
        """GIVEN hover-jam15 (100 Hz MTi) with its GNSS WHEN filtered at 100 Hz through the front end THEN x and P
        equal the per-sample filter's."""
        from sitl.replay_source import from_scenario

        inp = from_scenario("hover-jam15", seed=1)
        imu = inp.imu[: 100 * 40]
        assert inp.origin is not None
        t_index = {s.t_us: k for k, s in enumerate(imu)}
        fixes = {t_index[g.t_us]: fix_from_geodetic(inp.origin, g, "wgs84") for g in inp.gnss
                 if g.t_us in t_index}
        assert len(fixes) > 500
        self._check_same(imu, fixes)

    @pytest.mark.skipif(not LOG171.exists(), reason="the shared flight logs are not here")
    def test_real_log(self) -> None:
        """GIVEN the real ArduPilot log171 (its jittery IMU time stamps) WHEN filtered at 100 Hz through the
        front end THEN x and P equal the per-sample filter's."""
        from companion.logsource import read_log

        log = read_log(LOG171)
        imu = list(log.imu)[:6000]
        gnss = [g for g in log.gnss if imu[0].t_us <= g.t_us <= imu[-1].t_us]
        origin = log.origin
        assert origin is not None and gnss
        fixes = {}
        times = np.array([s.t_us for s in imu])
        for g in gnss:
            k = int(np.searchsorted(times, g.t_us))
            if 0 < k < len(imu):
                fixes[k] = fix_from_geodetic(origin, g, "ardupilot")
        dt = np.diff(times)
        assert dt.std() > 0  # real jitter
        self._check_same(imu, fixes)


class TestHoles:
    """A hole in the stream, bad samples and restarts."""

    def _stream(self, n: int, t0: int = 0) -> list[ImuSample]:
        return [ImuSample(t0 + k * DT_US, np.array([0.1, 0.0, -9.8]), np.array([0.0, 0.0, 0.2]))
                for k in range(n)]

    def test_steps_of_four_at_400hz(self) -> None:
        """GIVEN 400 Hz input and a 100 Hz filter WHEN pushed THEN a step closes every 4th sample, ending on it."""
        ss = self._stream(41)
        out = _increments(ss)
        assert [s.t_us for s in out] == [k * STEP_US for k in range(11)]
        np.testing.assert_allclose(out[-1].gyro_body_radps, [0.0, 0.0, 0.2], atol=1e-12)
        np.testing.assert_allclose(out[-1].acc_body_mps2[2], -9.8, atol=1e-12)

    def test_flush_ends_the_step_at_the_last_sample(self) -> None:
        """GIVEN two samples of an open step WHEN flushed THEN one increment covers exactly them, and a second
        flush gives nothing."""
        acc = DeltaAccumulator(STEP_US)
        ss = self._stream(4)
        acc.start(ss[0])
        for s in ss[1:3]:
            assert acc.push(s) is None
        assert acc.pending == 2
        e = acc.flush()
        assert e is not None and e.t_us == ss[2].t_us
        np.testing.assert_allclose(e.gyro_body_radps * 5e-3, [0.0, 0.0, 0.2 * 5e-3], atol=1e-15)  # 5 ms of rate
        assert acc.flush() is None and acc.pending == 0

    def test_bad_samples_rejected_and_counted(self) -> None:
        """GIVEN NaN, a repeated and a backwards time WHEN pushed THEN each is counted and the step is unchanged."""
        acc = DeltaAccumulator(STEP_US)
        ss = self._stream(3)
        acc.start(ss[0])
        acc.push(ss[1])
        acc.push(ImuSample(ss[2].t_us, np.array([math.nan, 0.0, 0.0]), np.zeros(3)))
        acc.push(ImuSample(ss[1].t_us, ss[1].acc_body_mps2, ss[1].gyro_body_radps))
        acc.push(ImuSample(ss[0].t_us, ss[0].acc_body_mps2, ss[0].gyro_body_radps))
        assert acc.rejected == 3 and acc.pending == 1
        assert "not increasing" in acc.last_rejection

    def test_restart_hands_the_next_sample_through(self) -> None:
        """GIVEN an open step WHEN restarted THEN the next sample goes through as it is (the filter holds it)."""
        acc = DeltaAccumulator(STEP_US)
        ss = self._stream(10)
        for s in ss[:6]:
            acc.push(s)
        acc.restart()
        assert acc.push(ss[6]) is ss[6]


def _vibrating_400hz(seed: int, rate_hz: float = RATE_HZ, seconds: float = 20.0) -> tuple[list[ImuSample], object]:
    """hover-jam15 at 400 Hz with the MTi model's rotor/engine vibration lines only (noise, biases, quantisation
    and the broadband part off, so that the aliasing is what is measured), Earth rate taken out with the truth."""
    from sitl.scenario import load_scenario
    from sitl.sim import simulate

    sc = load_scenario("hover-jam15")
    vib = dataclasses.replace(sc.imu.vibration, broadband_acc_mps2_rthz=0.0, broadband_gyro_radps_rthz=0.0)
    imu_cfg = dataclasses.replace(
        sc.imu, rate_hz=rate_hz, vibration=vib, acc_noise_density_mps2_rthz=0.0, acc_turn_on_bias_mps2=0.0,
        acc_bias_rw_mps2_rts=0.0, acc_bias_instability_mps2=0.0, acc_quant_mps2=0.0,
        gyro_noise_density_radps_rthz=0.0, gyro_turn_on_bias_radps=0.0, gyro_bias_rw_radps_rts=0.0,
        gyro_bias_instability_radps=0.0, gyro_quant_radps=0.0)
    fl = simulate(dataclasses.replace(sc, imu=imu_cfg), seed=seed)
    tr = fl.truth
    w_ie = earth_rate_ned_radps(math.radians(sc.origin.lat_deg))
    n = int(seconds * rate_hz)
    imu = [ImuSample(s.t_us, s.acc_body_mps2, s.gyro_body_radps - dcm_from_quat(tr.q_ned_from_body_wxyz[k]).T @ w_ie)
           for k, s in enumerate(fl.imu[:n])]
    return imu, fl


class TestVibrationAliasing:
    """The simulator's MTi vibration (rotor 1/rev, 2/rev, tail, engine 1x/2x, sampled without anti-alias filter)."""

    @pytest.mark.parametrize("seed", [1, 2, 3])
    def test_increments_beat_the_100hz_samples(self, seed: int) -> None:
        """GIVEN 20 s of hover with vibration at 400 Hz WHEN dead-reckoned by the 100 Hz filter model THEN the
        increments' position error is below the one of the step's own (instantaneous) samples."""
        imu, fl = _vibrating_400hz(seed)
        tr = fl.truth  # type: ignore[attr-defined]
        g = np.array([0.0, 0.0, float(fl.trajectory.g_ned_mps2[2])])  # type: ignore[attr-defined]
        x0 = np.concatenate([tr.pos_ned_m[0], tr.vel_ned_mps[0], tr.q_ned_from_body_wxyz[0]])
        err = {}
        for name, ss in (("increments_100hz", _increments(imu)), ("samples_100hz", imu[::4])):
            x = _strapdown(ss, g, x0)
            k = int(np.searchsorted(tr.t_us, ss[-1].t_us))
            err[name] = float(np.linalg.norm(x[M.POS] - tr.pos_ned_m[k]))
        print(seed, err)
        assert err["increments_100hz"] < err["samples_100hz"]


class TestMtiIncrementsOnTheWire:
    """The paper's unit at its own internal rate: the simulator's MTi (vibration lines, no anti-alias filter)
    sampled at 2 kHz inside the unit, sent at 100 Hz by the MTi emulator as MTData2 bytes, decoded by the
    service's own MtiSource, and dead-reckoned by the filter model at 100 Hz."""

    @staticmethod
    def _decoded(imu: list[ImuSample], output: str, factor: int) -> list[ImuSample]:
        import structlog

        from companion.drivers.sources import MtiSource
        from sitl.emulators import MtiEmulator

        emu = MtiEmulator(imu, sdi_factor=factor)
        try:
            xdis = (0x8030, 0x4010) if output == "increments" else (0x8020, 0x4020)
            emu.items = [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (xdis[0] | 0x3, 0xFFFF), (xdis[1] | 0x3, 0xFFFF)]
            got: list[ImuSample] = []
            src = MtiSource("/dev/null", 921600, on_sample=got.append, log=structlog.get_logger("test"),
                            options={"imu_hz": emu.rate_hz})
            for t_us, data in emu.frames():
                src._on_data(data, t_us + 1_000)
            assert len(got) == len(emu.imu) and src.counters["increments_invalid"] == 0
            off = got[-1].t_us - emu.imu[-1].t_us  # back onto the simulator's clock (a constant offset here)
            return [dataclasses.replace(g, t_us=g.t_us - off) for g in got]
        finally:
            emu.close()

    @pytest.mark.parametrize("seed", [1, 2])
    def test_unit_increments_beat_its_decimated_rates(self, seed: int) -> None:
        """GIVEN vibrating hover sampled at 2 kHz inside the unit WHEN sent at 100 Hz as DeltaQ/DeltaV and,
        alternatively, as RateOfTurn/Acceleration (every 20th internal sample) THEN the increments dead-reckon
        as well as every internal sample does (within 15 %), the rates at least 1.4x worse (measured: 3.5 and
        6.9 cm against 3.7 cm, seed 1)."""
        imu, fl = _vibrating_400hz(seed, rate_hz=2000.0, seconds=10.0)
        tr = fl.truth  # type: ignore[attr-defined]
        g = np.array([0.0, 0.0, float(fl.trajectory.g_ned_mps2[2])])  # type: ignore[attr-defined]
        x0 = np.concatenate([tr.pos_ned_m[0], tr.vel_ned_mps[0], tr.q_ned_from_body_wxyz[0]])
        err = {}
        for output in ("increments", "rates", "internal"):
            ss = imu if output == "internal" else self._decoded(imu, output, 20)
            assert all(isinstance(x, ImuIncrement) == (output == "increments") for x in ss[1:])
            x = _strapdown(ss if output == "internal" else _increments(ss), g, x0)
            k = int(np.searchsorted(tr.t_us, ss[-1].t_us))
            err[output] = float(np.linalg.norm(x[M.POS] - tr.pos_ned_m[k]))
        print(seed, err)
        assert err["increments"] < 1.15 * err["internal"]
        assert err["rates"] > 1.4 * err["internal"]
