"""MAVLink <-> estimator samples: decode every input into ``estimator.types``, encode every output.

Sans-I/O: functions take pymavlink message objects (parsed by a ``MAVLink`` object fed with bytes)
and return frozen samples in SI units, or raise :class:`DecodeError` with the reason a message is
rejected (NaN, out of range, unknown instance). The :class:`Encoder` packs outgoing messages with
the companion's identity and advances the sequence number itself (``pack`` does not), one sequence
per link, so that each receiver sees a gap-free sequence from us (issue 17).

Units at this edge (protocols.md 1.3): HIGHRES_IMU is SI; SCALED_IMU/2/3 are mG and mrad/s; ArduPilot
scales RAW_IMU exactly like SCALED_IMU (mG, mrad/s), which is what we assume for RAW_IMU. GPS_RAW_INT
eph/epv are HDOP/VDOP x 100 (65535, 9999 or 0 = unknown), alt is mm MSL, vel cm/s, cog cdeg,
h_acc/v_acc mm and vel_acc mm/s (0 = unknown). GPS_RAW_INT carries only the horizontal ground speed
and course: the decoded velocity is ``[vn, ve, NaN]`` (vertical unknown); the service decides what
the filter gets (see service.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from estimator.baro import pressure_altitude_m
from estimator.geodesy import Origin
from estimator.quaternion import dcm_from_quat, euler_zyx_from_quat, quat_from_euler_zyx
from estimator.types import AttitudeSample, BaroSample, FixType, FloatArray, GnssGeodetic, ImuSample, NavState

G0_MPS2 = 9.80665
MG_TO_MPS2 = G0_MPS2 * 1e-3
MRAD_TO_RAD = 1e-3

MAX_ACC_MPS2 = 50.0 * G0_MPS2  # beyond any MEMS range: corrupt
MAX_GYRO_RADPS = 50.0  # ~2900 deg/s
IMU_TYPES = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU", "SCALED_IMU2", "SCALED_IMU3")  # preference order
ATT_TYPES = ("ATTITUDE_QUATERNION", "ATTITUDE")
GPS_TYPES = {"GPS_RAW_INT": 1, "GPS2_RAW": 2}

MSG_ID = {
    "HIGHRES_IMU": mav2.MAVLINK_MSG_ID_HIGHRES_IMU,
    "SCALED_IMU": mav2.MAVLINK_MSG_ID_SCALED_IMU,
    "SCALED_IMU2": mav2.MAVLINK_MSG_ID_SCALED_IMU2,
    "SCALED_IMU3": mav2.MAVLINK_MSG_ID_SCALED_IMU3,
    "RAW_IMU": mav2.MAVLINK_MSG_ID_RAW_IMU,
    "ATTITUDE": mav2.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "GPS_RAW_INT": mav2.MAVLINK_MSG_ID_GPS_RAW_INT,
    "GPS2_RAW": mav2.MAVLINK_MSG_ID_GPS2_RAW,
    "GPS_GLOBAL_ORIGIN": mav2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "SYSTEM_TIME": mav2.MAVLINK_MSG_ID_SYSTEM_TIME,
    "SCALED_PRESSURE": mav2.MAVLINK_MSG_ID_SCALED_PRESSURE,
}


class DecodeError(ValueError):
    """A message that cannot become a sample; the text is the counted, logged reason."""


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
def imu_time_us(msg: Any) -> int:
    """The autopilot time stamp (us) of an IMU message: time_usec, or time_boot_ms x 1000."""
    t = msg.get_type()
    if t in ("HIGHRES_IMU", "RAW_IMU"):
        return int(msg.time_usec)
    return int(msg.time_boot_ms) * 1000


def decode_imu(msg: Any, t_us: int | None = None, *, instance: int = 0) -> ImuSample:
    """HIGHRES_IMU / SCALED_IMU(2,3) / RAW_IMU -> ImuSample (body FRD, m/s^2 and rad/s)."""
    kind = msg.get_type()
    if kind == "HIGHRES_IMU":
        if int(getattr(msg, "id", 0)) != instance:
            raise DecodeError(f"HIGHRES_IMU id {msg.id} is not IMU instance {instance}")
        acc = (float(msg.xacc), float(msg.yacc), float(msg.zacc))
        gyro = (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro))
    elif kind in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU"):
        if kind == "RAW_IMU" and int(getattr(msg, "id", 0)) != instance:
            raise DecodeError(f"RAW_IMU id {msg.id} is not IMU instance {instance}")
        # mG and mrad/s; ArduPilot's RAW_IMU is scaled exactly like SCALED_IMU
        acc = (msg.xacc * MG_TO_MPS2, msg.yacc * MG_TO_MPS2, msg.zacc * MG_TO_MPS2)
        gyro = (msg.xgyro * MRAD_TO_RAD, msg.ygyro * MRAD_TO_RAD, msg.zgyro * MRAD_TO_RAD)
    else:
        raise DecodeError(f"{kind} is not an IMU message")
    if not _finite(*acc, *gyro):
        raise DecodeError(f"{kind}: non-finite field")
    if max(abs(a) for a in acc) > MAX_ACC_MPS2 or max(abs(g) for g in gyro) > MAX_GYRO_RADPS:
        raise DecodeError(f"{kind}: acceleration or rate out of range")
    return ImuSample(
        t_us=imu_time_us(msg) if t_us is None else t_us,
        acc_body_mps2=np.array(acc, dtype=float),
        gyro_body_radps=np.array(gyro, dtype=float),
    )


def q_from_euler_wxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """q_ned_from_body (w, x, y, z) of aerospace ZYX Euler angles (estimator.quaternion does the maths)."""
    return quat_from_euler_zyx(np.array([roll_rad, pitch_rad, yaw_rad]))


def euler_from_q_wxyz(q: FloatArray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad, ZYX, of q_ned_from_body (w, x, y, z)."""
    roll, pitch, yaw = (float(v) for v in euler_zyx_from_quat(q))
    return roll, pitch, yaw


def rot_ned_from_body(q: FloatArray) -> FloatArray:
    """C_b^n of Lau et al. eq. (14) for q_ned_from_body (w, x, y, z)."""
    return dcm_from_quat(q)


def decode_attitude(msg: Any) -> AttitudeSample:
    """ATTITUDE_QUATERNION / ATTITUDE -> AttitudeSample (q_ned_from_body, w first)."""
    kind = msg.get_type()
    t_us = int(msg.time_boot_ms) * 1000
    if kind == "ATTITUDE_QUATERNION":
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        if not np.all(np.isfinite(q)):
            raise DecodeError("ATTITUDE_QUATERNION: non-finite quaternion")
        n = float(np.linalg.norm(q))
        if not 0.9 < n < 1.1:
            raise DecodeError(f"ATTITUDE_QUATERNION: quaternion norm {n:.3f} is not 1")
        q = q / n
    elif kind == "ATTITUDE":
        r, p, y = float(msg.roll), float(msg.pitch), float(msg.yaw)
        if not _finite(r, p, y) or max(abs(r), abs(p), abs(y)) > 2 * math.pi:
            raise DecodeError("ATTITUDE: non-finite or out-of-range angle")
        q = q_from_euler_wxyz(r, p, y)
    else:
        raise DecodeError(f"{kind} is not an attitude message")
    if q[0] < 0:
        q = -q
    return AttitudeSample(t_us=t_us, q_ned_from_body_wxyz=q)


def decode_baro(msg: Any) -> BaroSample:
    """SCALED_PRESSURE (the autopilot's first barometer: press_abs in hPa) -> BaroSample (ISA pressure
    altitude). A pressure that is not finite or not in 100-1200 hPa (an absent sensor reads 0) is refused."""
    press_hpa = float(msg.press_abs)
    alt_m = pressure_altitude_m(press_hpa * 100.0) if math.isfinite(press_hpa) else math.nan
    if not math.isfinite(alt_m):
        raise DecodeError(f"SCALED_PRESSURE: pressure {press_hpa!r} hPa is not a barometer reading")
    return BaroSample(t_us=int(msg.time_boot_ms) * 1000, alt_m=alt_m)


def _dop(raw: int) -> float:
    return math.nan if raw in (0, 9999, 65535) or raw < 0 else raw / 100.0


def _acc(raw: int, scale: float) -> float:
    return math.nan if raw <= 0 or raw >= 0xFFFFFFFF else raw * scale


def decode_gps(msg: Any, t_us: int | None = None) -> GnssGeodetic:
    """GPS_RAW_INT / GPS2_RAW -> GnssGeodetic (deg, m MSL, NED m/s with vertical NaN)."""
    kind = msg.get_type()
    if kind not in GPS_TYPES:
        raise DecodeError(f"{kind} is not a GPS message")
    try:
        fix_type = FixType(int(msg.fix_type))
    except ValueError:
        raise DecodeError(f"{kind}: unknown fix_type {msg.fix_type}") from None
    lat_deg, lon_deg, alt_m = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
    if fix_type >= FixType.FIX_2D and (abs(lat_deg) > 90 or abs(lon_deg) > 180 or not -2000 < alt_m < 100_000):
        raise DecodeError(f"{kind}: position out of range ({lat_deg}, {lon_deg}, {alt_m})")
    vel: FloatArray | None = None
    if msg.vel != 65535:
        speed = msg.vel * 1e-2
        if msg.cog != 65535 and 0 <= msg.cog <= 36000:
            cog = math.radians(msg.cog * 1e-2)
            vel = np.array([speed * math.cos(cog), speed * math.sin(cog), math.nan])
        elif speed == 0.0:
            vel = np.array([0.0, 0.0, math.nan])
    return GnssGeodetic(
        t_us=int(msg.time_usec) if t_us is None else t_us,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        alt_m=alt_m,
        vel_ned_mps=vel,
        fix_type=fix_type,
        hdop=_dop(int(msg.eph)),
        vdop=_dop(int(msg.epv)),
        h_acc_m=_acc(int(getattr(msg, "h_acc", 0)), 1e-3),
        v_acc_m=_acc(int(getattr(msg, "v_acc", 0)), 1e-3),
        vel_acc_mps=_acc(int(getattr(msg, "vel_acc", 0)), 1e-3),
        num_sats=-1 if msg.satellites_visible == 255 else int(msg.satellites_visible),
    )


def decode_origin(msg: Any) -> Origin:
    """GPS_GLOBAL_ORIGIN -> Origin (WGS84 lat/lon, altitude MSL m)."""
    lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
    if abs(lat) > 90 or abs(lon) > 180 or not -2000 < alt < 100_000:
        raise DecodeError(f"GPS_GLOBAL_ORIGIN out of range ({lat}, {lon}, {alt})")
    if lat == 0 and lon == 0:
        raise DecodeError("GPS_GLOBAL_ORIGIN is all zeros (no origin)")
    return Origin.from_deg(lat, lon, alt)


# ---------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------
def urt21(cov6: FloatArray) -> list[float]:
    """Upper-right triangle, row-major, of a symmetric 6x6 (protocols.md 1.4)."""
    return [float(cov6[i, j]) for i in range(6) for j in range(i, 6)]


def pose_cov6(state: NavState, att_sigma_floor_rad: float = 0.01) -> FloatArray:
    """6x6 (x, y, z, roll, pitch, yaw) covariance: position block, attitude block, finite and PSD-ish."""
    c = np.zeros((6, 6))
    c[:3, :3] = 0.5 * (state.pos_cov_ned_m2 + state.pos_cov_ned_m2.T)
    att = np.array(state.att_cov_rad2, dtype=float)
    if att.shape != (3, 3) or not np.all(np.isfinite(att)):
        att = np.diag([1.0, 1.0, 1.0])
    att = 0.5 * (att + att.T)
    floor = att_sigma_floor_rad**2
    for i in range(3):
        att[i, i] = max(att[i, i], floor)
    c[3:, 3:] = att
    return c


@dataclass(frozen=True, slots=True)
class Outputs:
    vision_position: bool = True
    vision_speed: bool = True
    odometry: bool = False
    autopilot: str = "ardupilot"  # "ardupilot" or "px4" (ODOMETRY frames)
    att_sigma_floor_rad: float = 0.01


def state_is_finite(state: NavState) -> bool:
    return bool(
        np.all(np.isfinite(state.pos_ned_m))
        and np.all(np.isfinite(state.vel_ned_mps))
        and np.all(np.isfinite(state.q_ned_from_body_wxyz))
        and np.all(np.isfinite(state.pos_cov_ned_m2))
        and np.all(np.isfinite(state.vel_cov_ned_m2ps2))
    )


def crc_extra(msg_id: int) -> int | None:
    """The CRC_EXTRA byte of a message id of our dialect, None when unknown."""
    t = mav2.mavlink_map.get(msg_id)
    return None if t is None else int(t.crc_extra)


def with_seq(frame: bytes, seq: int) -> bytes | None:
    """One whole MAVLink 1 or 2 frame with its sequence number set to ``seq`` and the CRC recomputed; a
    signature is dropped (it covered the old number: a link that signs signs the result again). None for
    what is not one whole frame of a known message."""
    v2 = frame[:1] == bytes([mav2.PROTOCOL_MARKER_V2])
    hdr = 10 if v2 else 6
    if len(frame) < hdr + 2 or frame[0] not in (mav2.PROTOCOL_MARKER_V1, mav2.PROTOCOL_MARKER_V2):
        return None
    plen = frame[1]
    signed = v2 and bool(frame[2] & mav2.MAVLINK_IFLAG_SIGNED)
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16) if v2 else frame[5]
    extra = crc_extra(msg_id)
    if len(frame) != hdr + plen + 2 + (13 if signed else 0) or extra is None:
        return None
    seq_at = 4 if v2 else 2
    out = bytearray(frame[: hdr + plen])
    out[seq_at] = seq % 256
    if signed:
        out[2] &= ~mav2.MAVLINK_IFLAG_SIGNED & 0xFF
    crc = mav2.x25crc(out[1:])
    crc.accumulate(bytes([extra]))
    out += crc.crc.to_bytes(2, "little")
    return bytes(out)


class Encoder:
    """Packs messages as the companion component, with one sequence counter per link."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self._seq: dict[str, int] = {}

    @property
    def sysid(self) -> int:
        return int(self.mav.srcSystem)

    @sysid.setter
    def sysid(self, value: int) -> None:
        self.mav.srcSystem = value

    @property
    def compid(self) -> int:
        return int(self.mav.srcComponent)

    def pack(self, msg: Any, link: str = "") -> bytes:
        """``msg`` packed with ``link``'s next sequence number. A receiver counts lost packets per sender from
        the gaps in its sequence, so a message sent on one link only must not advance the other's (a 30 Hz
        estimate stream to the autopilot would show as 20 % loss on the GCS link)."""
        seq = self._seq.get(link, 0)
        self.mav.seq = seq
        buf: bytes = msg.pack(self.mav)
        self._seq[link] = (seq + 1) % 256  # pack() does not advance it (protocols.md 1.7)
        return buf

    # -- builders (return the message object; pack with .pack) ------------------------------
    def heartbeat(self, status: int = mav2.MAV_STATE_ACTIVE) -> Any:
        return self.mav.heartbeat_encode(
            mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0, status
        )

    def statustext(self, severity: int, text: str) -> list[Any]:
        """STATUSTEXT, split into 50-byte chunks sharing an id when longer (MAVLink 2 chunking)."""
        raw = text.encode("utf-8", "replace")
        if len(raw) <= 50:
            return [self.mav.statustext_encode(severity, raw)]
        self._text_id = getattr(self, "_text_id", 0) % 65535 + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)][:255]
        return [self.mav.statustext_encode(severity, c, self._text_id, n) for n, c in enumerate(chunks)]

    def named_value_float(self, time_boot_ms: int, name: str, value: float) -> Any:
        return self.mav.named_value_float_encode(time_boot_ms & 0xFFFFFFFF, name.encode()[:10], float(value))

    def command_long(self, target_sys: int, target_comp: int, command: int, confirmation: int,
                     *params: float) -> Any:
        p = [*params, *([0.0] * (7 - len(params)))][:7]
        return self.mav.command_long_encode(target_sys, target_comp, command, confirmation, *p)

    def set_message_interval(self, target_sys: int, target_comp: int, msg_id: int, rate_hz: float) -> Any:
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        return self.command_long(target_sys, target_comp, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                 float(msg_id), interval_us)

    def request_message(self, target_sys: int, target_comp: int, msg_id: int) -> Any:
        return self.command_long(target_sys, target_comp, mav2.MAV_CMD_REQUEST_MESSAGE, 0, float(msg_id))

    def set_gps_global_origin(self, target_sys: int, origin: Origin, t_us: int = 0) -> Any:
        return self.mav.set_gps_global_origin_encode(
            target_sys,
            round(math.degrees(origin.lat_rad) * 1e7),
            round(math.degrees(origin.lon_rad) * 1e7),
            round(origin.alt_m * 1000),
            t_us,
        )

    def timesync(self, tc1: int, ts1: int) -> Any:
        return self.mav.timesync_encode(tc1, ts1)

    def param_value(self, param_id: str, value: float, param_type: int, count: int, index: int) -> Any:
        return self.mav.param_value_encode(param_id.encode()[:16], float(value), param_type, count, index)

    def command_ack(self, command: int, result: int, target_sys: int, target_comp: int) -> Any:
        return self.mav.command_ack_encode(command, result, 0, 0, target_sys, target_comp)

    def ftp(self, target_sys: int, target_comp: int, payload: bytes) -> Any:
        """FILE_TRANSFER_PROTOCOL with a 251-byte payload (companion.ftp)."""
        return self.mav.file_transfer_protocol_encode(0, target_sys, target_comp, list(payload))

    def estimate(self, state: NavState, reset_counter: int, out: Outputs, quality: int = 100) -> list[Any]:
        """VISION_POSITION_ESTIMATE / VISION_SPEED_ESTIMATE / ODOMETRY for one state (usec = state.t_us)."""
        msgs: list[Any] = []
        rc = reset_counter % 256
        pos = state.pos_ned_m
        vel = state.vel_ned_mps
        q = np.asarray(state.q_ned_from_body_wxyz, dtype=float)
        cov6 = pose_cov6(state, out.att_sigma_floor_rad)
        if out.vision_position:
            roll, pitch, yaw = euler_from_q_wxyz(q)
            msgs.append(
                self.mav.vision_position_estimate_encode(
                    state.t_us, float(pos[0]), float(pos[1]), float(pos[2]), roll, pitch, yaw, urt21(cov6), rc
                )
            )
        if out.vision_speed:
            vcov = 0.5 * (state.vel_cov_ned_m2ps2 + state.vel_cov_ned_m2ps2.T)
            msgs.append(
                self.mav.vision_speed_estimate_encode(
                    state.t_us, float(vel[0]), float(vel[1]), float(vel[2]),
                    [float(v) for v in vcov.reshape(-1)], rc,
                )
            )
        if out.odometry:
            rot = rot_ned_from_body(q)
            vel_body = rot.T @ vel
            vcov_body = rot.T @ state.vel_cov_ned_m2ps2 @ rot
            tw = np.zeros((6, 6))
            tw[:3, :3] = 0.5 * (vcov_body + vcov_body.T)
            tw[3:, 3:] = np.eye(3) * 1e-4
            rates = state.gyro_body_radps
            if out.autopilot == "ardupilot":  # GCS_MAVLINK::handle_odometry drops anything else
                frame, child = mav2.MAV_FRAME_LOCAL_FRD, mav2.MAV_FRAME_BODY_FRD
            else:  # PX4: pose in LOCAL_NED, twist in BODY_FRD (both accepted by its receiver)
                frame, child = mav2.MAV_FRAME_LOCAL_NED, mav2.MAV_FRAME_BODY_FRD
            msgs.append(
                self.mav.odometry_encode(
                    state.t_us, frame, child, float(pos[0]), float(pos[1]), float(pos[2]),
                    [float(v) for v in q], float(vel_body[0]), float(vel_body[1]), float(vel_body[2]),
                    float(rates[0]), float(rates[1]), float(rates[2]), urt21(cov6), urt21(tw), rc,
                    mav2.MAV_ESTIMATOR_TYPE_VIO, max(1, min(100, quality)),
                )
            )
        return msgs
