"""The MAVLink streams the service asks the autopilot for, and asks again when one goes silent. A part of the
service core (companion/service.py), sans-I/O like it.

What is wanted (``wanted``): the IMU and attitude messages (unless a direct MTi gives them), the GPS (unless a
direct receiver does; ``inputs.gps_instance`` 2 asks for GPS2_RAW), the barometer (SCALED_PRESSURE, when
``baro_wanted``) and SYSTEM_TIME at 1 Hz, each with
MAV_CMD_SET_MESSAGE_INTERVAL at its configured rate. With ``inputs.imu_message = "auto"`` the IMU asked for
is the first of the autopilot's preference (Core._imu_preference: PX4's raw SCALED_IMU, else HIGHRES_IMU),
and any IMU message flowing counts as the stream flowing, except on PX4, where only the preferred one does.

When (``request``): at the first HEARTBEAT and when the IMU stream stopped (``force``: every stream once),
and from the ticker for a stream silent for ``inputs.stream_timeout_s``, again with a backoff that doubles up
to 30 s; a stream that flows again is asked about promptly after its next silence. Counter
``stream_rerequest`` and the log event ``stream_request`` say when a silent stream was asked again.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from companion.config import Config
from companion.mavio import ATT_TYPES, MSG_ID, Encoder

__all__ = ["StreamRequests", "baro_source", "baro_wanted"]

_NEVER = -(1 << 62)


def baro_wanted(cfg: Config) -> bool:
    """Whether the barometer is asked for and fused (``inputs.baro``; auto: with the product's preset only,
    the paper's method and its benchmark have none)."""
    use = cfg["inputs.baro"]
    return bool(use == "on" or (use == "auto" and cfg["filter.preset"] == "default"))


def baro_source(cfg: Config) -> str:
    """The barometer fused: "autopilot" (SCALED_PRESSURE), "imu" (a direct MTi's BaroPressure) or "" (none;
    ``inputs.baro_source``, auto = the MTi's when the IMU is one)."""
    if not baro_wanted(cfg):
        return ""
    src = str(cfg["inputs.baro_source"])
    if src == "auto":
        return "autopilot" if cfg["inputs.imu"] == "mavlink" else "imu"
    return src


MAX_BACKOFF_US = 30_000_000


class StreamRequests:
    """Stream requests with backoff (module docstring). ``seen_host_us``: when each message kind was last
    received (host µs), fed by the core for every message of the autopilot's."""

    def __init__(self, cfg: Config, enc: Encoder, *, emit: Callable[[str, Any], None], log: Any,
                 counters: Any) -> None:  # fmt: skip
        self._cfg = cfg
        self._enc = enc
        self._emit = emit
        self._log = log
        self._counters = counters
        self.seen_host_us: dict[str, int] = {}
        self._requested_host_us: dict[str, int] = {}
        self._backoff_us: dict[str, int] = {}

    def forget(self) -> None:
        """The autopilot restarted: nothing seen, nothing asked (the dicts are cleared in place)."""
        self.seen_host_us.clear()
        self._requested_host_us.clear()
        self._backoff_us.clear()

    def wanted(self, *, imu_preference: tuple[str, ...], imu_family: tuple[str, ...], direct_imu: bool,
               direct_gps: bool) -> list[tuple[str, tuple[str, ...], float]]:  # fmt: skip
        """(message asked for, the messages that count as it flowing, rate Hz)."""
        cfg = self._cfg
        out: list[tuple[str, tuple[str, ...], float]] = []
        if not direct_imu:
            imu, att = cfg["inputs.imu_message"], cfg["inputs.attitude_message"]
            out.append((imu_preference[0] if imu == "auto" else imu, imu_family if imu == "auto" else (imu,),
                        float(cfg["inputs.imu_rate_hz"])))
            out.append(("ATTITUDE_QUATERNION" if att == "auto" else att,
                        ATT_TYPES if att == "auto" else (att,), float(cfg["inputs.attitude_rate_hz"])))
        if not direct_gps:
            gps = "GPS_RAW_INT" if int(cfg["inputs.gps_instance"]) == 1 else "GPS2_RAW"
            out.append((gps, (gps,), float(cfg["inputs.gps_rate_hz"])))
        if baro_source(cfg) == "autopilot":
            out.append(("SCALED_PRESSURE", ("SCALED_PRESSURE",), float(cfg["inputs.baro_rate_hz"])))
        out.append(("SYSTEM_TIME", ("SYSTEM_TIME",), 1.0))
        return out

    def request(self, host_us: int, target: tuple[int, int],
                wanted: list[tuple[str, tuple[str, ...], float]], force: bool = False) -> None:  # fmt: skip
        """Ask the autopilot ``target`` (sysid, compid) for every wanted stream that is due."""
        timeout_us = int(self._cfg["inputs.stream_timeout_s"] * 1e6)
        for name, family, rate in wanted:
            seen = max((self.seen_host_us.get(k, _NEVER) for k in family), default=_NEVER)
            last_req = self._requested_host_us.get(name)
            if host_us - seen <= timeout_us:
                self._backoff_us.pop(name, None)  # flowing: the next silence is asked about promptly
                if not (force and last_req is None):
                    continue
            elif last_req is not None and host_us - last_req < self._backoff_us.get(name, timeout_us):
                continue  # silent, but asked recently: ask again with backoff (2x, up to 30 s)
            self._requested_host_us[name] = host_us
            if last_req is not None:
                self._backoff_us[name] = min(2 * self._backoff_us.get(name, timeout_us), MAX_BACKOFF_US)
                self._counters["stream_rerequest"] += 1
                self._log.info("stream_request", message=name, rate_hz=rate)
            self._emit("autopilot", self._enc.set_message_interval(target[0], target[1], MSG_ID[name], rate))
