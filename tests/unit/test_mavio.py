"""MAVLink decode (real pymavlink bytes -> samples with units) and encode (outputs, covariance layout)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavio import (
    DecodeError,
    Encoder,
    Outputs,
    decode_attitude,
    decode_gps,
    decode_imu,
    decode_origin,
    euler_from_q_wxyz,
    q_from_euler_wxyz,
    rot_ned_from_body,
    urt21,
)
from estimator.types import FixType, Mode, NavState

TX = mav2.MAVLink(None, srcSystem=1, srcComponent=1)


def wire(msg: Any) -> Any:
    """Pack with pymavlink and parse back from the bytes, as the service receives it."""
    rx = mav2.MAVLink(None)
    rx.robust_parsing = True
    out = rx.parse_buffer(msg.pack(TX))
    assert out and len(out) == 1
    return out[0]


class TestImu:
    """IMU messages decode to body-FRD m/s^2 and rad/s with the right time stamp."""

    def test_highres_is_si(self) -> None:
        """HIGHRES_IMU: SI units, time_usec."""
        s = decode_imu(wire(TX.highres_imu_encode(123_456_789, 0.1, -0.2, -9.7, 0.01, 0.02, -0.03,
                                                  0, 0, 0, 0, 0, 0, 0, 0x3F)))
        assert s.t_us == 123_456_789
        np.testing.assert_allclose(s.acc_body_mps2, [0.1, -0.2, -9.7], rtol=1e-6)
        np.testing.assert_allclose(s.gyro_body_radps, [0.01, 0.02, -0.03], rtol=1e-6)

    @pytest.mark.parametrize("kind", ["scaled_imu", "scaled_imu2", "scaled_imu3"])
    def test_scaled_is_milli_g_and_mrad(self, kind: str) -> None:
        """SCALED_IMU/2/3: mG x 9.80665e-3, mrad/s x 1e-3, time_boot_ms x 1000."""
        enc = getattr(TX, f"{kind}_encode")
        s = decode_imu(wire(enc(4321, 100, -200, -1000, 10, -20, 30, 0, 0, 0)))
        assert s.t_us == 4_321_000
        np.testing.assert_allclose(s.acc_body_mps2, [0.980665, -1.96133, -9.80665])
        np.testing.assert_allclose(s.gyro_body_radps, [0.01, -0.02, 0.03])

    def test_raw_imu_scaled_like_scaled_imu(self) -> None:
        """RAW_IMU is scaled as ArduPilot sends it (like SCALED_IMU), stamped with time_usec."""
        s = decode_imu(wire(TX.raw_imu_encode(9_000_001, 0, 0, -1000, 0, 0, 500, 0, 0, 0)))
        assert s.t_us == 9_000_001
        assert s.acc_body_mps2[2] == pytest.approx(-9.80665)
        assert s.gyro_body_radps[2] == pytest.approx(0.5)

    def test_rejections(self) -> None:
        """NaN, out-of-range and another IMU instance are DecodeErrors naming the message."""
        with pytest.raises(DecodeError, match="HIGHRES_IMU"):
            decode_imu(wire(TX.highres_imu_encode(1, math.nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
        with pytest.raises(DecodeError, match="out of range"):
            decode_imu(wire(TX.highres_imu_encode(1, 0, 0, 0, 0, 0, 99.0, 0, 0, 0, 0, 0, 0, 0, 0)))
        with pytest.raises(DecodeError, match="instance"):
            decode_imu(wire(TX.highres_imu_encode(1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1)))


class TestAttitude:
    """ATTITUDE and ATTITUDE_QUATERNION give the same q_ned_from_body (w first)."""

    def test_euler_and_quaternion_agree(self) -> None:
        """ZYX Euler -> quaternion matches the quaternion message; time_boot_ms x 1000."""
        r, p, y = 0.1, -0.2, 2.5
        q = q_from_euler_wxyz(r, p, y)
        a = decode_attitude(wire(TX.attitude_encode(777, r, p, y, 0, 0, 0)))
        b = decode_attitude(wire(TX.attitude_quaternion_encode(777, *[float(v) for v in q], 0, 0, 0)))
        assert a.t_us == b.t_us == 777_000
        np.testing.assert_allclose(a.q_ned_from_body_wxyz, b.q_ned_from_body_wxyz, atol=1e-6)
        np.testing.assert_allclose(euler_from_q_wxyz(a.q_ned_from_body_wxyz), (r, p, y), atol=1e-6)

    def test_rotation_convention(self) -> None:
        """Yaw 90 deg: body forward is NED east."""
        rot = rot_ned_from_body(q_from_euler_wxyz(0.0, 0.0, math.pi / 2))
        np.testing.assert_allclose(rot @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)

    def test_round_trip_random(self) -> None:
        """Euler -> q -> Euler is the identity away from gimbal lock (seeded)."""
        rng = np.random.default_rng(3)
        for _ in range(200):
            e = (rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3, 3))
            np.testing.assert_allclose(euler_from_q_wxyz(q_from_euler_wxyz(*e)), e, atol=1e-9)

    def test_bad_quaternion(self) -> None:
        """A quaternion of norm 2 is refused."""
        with pytest.raises(DecodeError, match="norm"):
            decode_attitude(wire(TX.attitude_quaternion_encode(1, 2.0, 0, 0, 0, 0, 0, 0)))


class TestGps:
    """GPS_RAW_INT / GPS2_RAW: DOP x 100, unknown markers, accuracies in mm, ground speed and course."""

    def test_units(self) -> None:
        """eph/epv /100; alt mm -> m; h_acc/v_acc mm -> m; vel_acc mm/s; vel/cog -> vn, ve; vertical unknown."""
        g = decode_gps(wire(TX.gps_raw_int_encode(5_000_000, 6, 473977420, 85455940, 488123, 121, 200,
                                                  500, 9000, 10, 0, 300, 450, 120, 0, 0)))
        assert g.t_us == 5_000_000 and g.fix_type is FixType.RTK_FIXED
        assert (g.lat_deg, g.lon_deg, g.alt_m) == pytest.approx((47.397742, 8.545594, 488.123))
        assert (g.hdop, g.vdop) == pytest.approx((1.21, 2.0))
        assert (g.h_acc_m, g.v_acc_m, g.vel_acc_mps) == pytest.approx((0.3, 0.45, 0.12))
        assert g.vel_ned_mps is not None
        np.testing.assert_allclose(g.vel_ned_mps[:2], [0.0, 5.0], atol=1e-12)  # 5 m/s due east
        assert math.isnan(g.vel_ned_mps[2])
        assert g.num_sats == 10

    def test_unknowns(self) -> None:
        """65535/9999 DOP, 0 accuracies, 255 satellites, 65535 speed are all unknown."""
        g = decode_gps(wire(TX.gps_raw_int_encode(1, 3, 10, 10, 0, 65535, 9999, 65535, 65535, 255)))
        assert math.isnan(g.hdop) and math.isnan(g.vdop)
        assert math.isnan(g.h_acc_m) and math.isnan(g.v_acc_m) and math.isnan(g.vel_acc_mps)
        assert g.num_sats == -1 and g.vel_ned_mps is None

    def test_gps2_raw(self) -> None:
        """GPS2_RAW decodes with the same meaning."""
        g = decode_gps(wire(TX.gps2_raw_encode(7, 3, 10, 20, 30000, 150, 250, 100, 0, 8, 0, 0)))
        assert (g.hdop, g.vdop, g.alt_m) == pytest.approx((1.5, 2.5, 30.0))
        assert g.vel_ned_mps is not None and g.vel_ned_mps[0] == pytest.approx(1.0)

    def test_out_of_range(self) -> None:
        """A 3D fix at latitude 95 deg is refused."""
        with pytest.raises(DecodeError, match="out of range"):
            decode_gps(wire(TX.gps_raw_int_encode(1, 3, 950000000, 0, 0, 100, 100, 0, 0, 10)))

    def test_origin(self) -> None:
        """GPS_GLOBAL_ORIGIN: degE7 and mm MSL; all zeros means none."""
        o = decode_origin(wire(TX.gps_global_origin_encode(473977420, 85455940, 488000)))
        assert math.degrees(o.lat_rad) == pytest.approx(47.397742) and o.alt_m == pytest.approx(488.0)
        with pytest.raises(DecodeError):
            decode_origin(wire(TX.gps_global_origin_encode(0, 0, 0)))


def _state(t_us: int = 42_000_000) -> NavState:
    pos_cov = np.array([[4.0, 0.1, 0.0], [0.1, 9.0, 0.0], [0.0, 0.0, 16.0]])
    return NavState(
        t_us=t_us, pos_ned_m=np.array([1.0, 2.0, -3.0]), vel_ned_mps=np.array([0.0, 5.0, 0.0]),
        q_ned_from_body_wxyz=q_from_euler_wxyz(0.0, 0.0, math.pi / 2), acc_bias_body_mps2=np.zeros(3),
        acc_awnb_body_mps2=np.zeros(3), gyro_bias_body_radps=np.zeros(3), gyro_body_radps=np.array([0, 0, 0.1]),
        pos_cov_ned_m2=pos_cov, vel_cov_ned_m2ps2=np.eye(3) * 0.25, att_cov_rad2=np.diag([1e-6, 4e-6, 0.01]),
        mode=Mode.NORMAL,
    )


class TestEncode:
    """Outputs: stamped with the state's time, URT covariance, finite attitude variances, frames."""

    def test_heartbeat_wire_bytes(self) -> None:
        """The companion HEARTBEAT packs to the bytes in protocols.md 1.7 (sysid 1, compid 197, seq 0)."""
        enc = Encoder(1, 197)
        buf = enc.pack(enc.heartbeat())
        assert buf[:19].hex() == "fd09000000 01c5000000 0000000012080004 03".replace(" ", "")
        # advanced by us (pack() does not), one sequence per link (issue 17)
        assert enc.pack(enc.heartbeat(), "gcs")[4] == 0 and enc.pack(enc.heartbeat(), "gcs")[4] == 1
        assert enc.pack(enc.heartbeat())[4] == 1

    def test_vision_position_estimate(self) -> None:
        """usec = state time; covariance diagonal at 0, 6, 11, 15, 18, 20; attitude floor applied."""
        enc = Encoder(1, 197)
        msgs = enc.estimate(_state(), 257, Outputs(vision_speed=True, odometry=True, att_sigma_floor_rad=0.01))
        vpe = wire(msgs[0])
        assert vpe.get_type() == "VISION_POSITION_ESTIMATE" and vpe.usec == 42_000_000
        assert (vpe.x, vpe.y, vpe.z) == pytest.approx((1.0, 2.0, -3.0))
        assert vpe.yaw == pytest.approx(math.pi / 2)
        c = vpe.covariance
        assert [c[i] for i in (0, 6, 11)] == pytest.approx([4.0, 9.0, 16.0])
        assert c[1] == pytest.approx(0.1)
        assert [c[i] for i in (15, 18, 20)] == pytest.approx([1e-4, 1e-4, 0.01])  # floor 0.01 rad
        assert vpe.reset_counter == 1  # 257 mod 256
        vse = wire(msgs[1])
        assert vse.covariance[0] == pytest.approx(0.25) and vse.covariance[1] == 0.0
        odo = wire(msgs[2])
        assert (odo.frame_id, odo.child_frame_id) == (20, 12)
        assert (odo.vx, odo.vy) == pytest.approx((5.0, 0.0), abs=1e-6)  # east flight, yaw 90: body forward

    def test_urt_index(self) -> None:
        """Element (i, j) of the 6x6 lands at 6i - i(i-1)/2 + (j - i)."""
        m = np.arange(36, dtype=float).reshape(6, 6)
        m = m + m.T
        u = urt21(m)
        for i in range(6):
            for j in range(i, 6):
                assert u[6 * i - i * (i - 1) // 2 + (j - i)] == m[i, j]

    def test_px4_odometry_frames(self) -> None:
        """For PX4, ODOMETRY pose in LOCAL_NED (1), twist in BODY_FRD (12)."""
        enc = Encoder(1, 197)
        odo = wire(enc.estimate(_state(), 0, Outputs(False, False, True, autopilot="px4"))[0])
        assert (odo.frame_id, odo.child_frame_id) == (1, 12)

    def test_statustext_chunks(self) -> None:
        """Long texts are split into 50-byte chunks sharing one id."""
        enc = Encoder(1, 197)
        parts = enc.statustext(4, "x" * 120)
        assert [len(p.text) for p in parts] == [50, 50, 20]
        assert len({p.id for p in parts}) == 1 and [p.chunk_seq for p in parts] == [0, 1, 2]
        assert enc.statustext(6, "short")[0].id == 0

    def test_commands(self) -> None:
        """SET_MESSAGE_INTERVAL in microseconds; SET_GPS_GLOBAL_ORIGIN in degE7 / mm."""
        from estimator.geodesy import Origin

        enc = Encoder(1, 197)
        c = wire(enc.set_message_interval(1, 1, 105, 100.0))
        assert (c.command, c.param1, c.param2) == (511, 105.0, 10_000.0)
        o = wire(enc.set_gps_global_origin(1, Origin.from_deg(47.1, 8.2, 500.5)))
        assert (o.latitude, o.longitude, o.altitude) == (471000000, 82000000, 500500)
