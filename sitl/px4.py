"""``sitl px4``: fly PX4's own firmware (SIH quadrotor, real EKF2) through a GNSS loss, closed loop.

It extracts ``../shared/px4-sitl/px4-sitl.tar.gz`` (``--sitl-tar``, else ``$PX4_SITL``) into a scratch
folder, boots the SIH airframe 10040 with a free instance number N (``-i N``: the firmware's system id is
then N + 1), sets the parameters docs/autopilot-setup.md tells a user to set for the companion
(``EKF2_EV_CTRL``, ``EKF2_EV_NOISE_MD``, ``EKF2_HGT_REF``, ``EKF2_EV_DELAY``) plus the mission's, over MAVLink
PARAM_SET with INT32 values encoded bytewise (PX4's MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE: the int's
four bytes in the float field), reboots it (``EKF2_EV_DELAY`` takes effect only at boot; in SITL a reboot is
stop and start on the same working folder), starts ``companion run --autopilot udpin:127.0.0.1:<14540+N>``
(PX4's onboard link sends to UDP 14540 + N) unless ``--baseline``, and flies the mission from
``sitl/scenarios/px4/NAME.toml`` as a ground station on UDP: PX4's ground-station link listens on
18570 + N and answers the port the *first* message came from (before that it sends to 14550, for every
instance), so the pilot sends first from its own socket and never binds 14550.

Flying: arm, MAV_CMD_NAV_TAKEOFF, then position targets by MAV_CMD_DO_REPOSITION (COMMAND_INT, lat/lon in
degE7 so no float32 rounding, AMSL altitude): PX4's Hold mode flies there on its own smooth trajectory,
which is what a ground station's "go here" does. Offboard would need a setpoint stream of at least 2 Hz
whose loss is itself a failsafe (COM_OF_LOSS_T), so a harness stalled by a loaded machine would fail the
flight for the wrong reason. The GNSS event is a PARAM_SET (``SIM_GPS_USED 0``: below 4 satellites the
simulated receiver has no fix) or MAV_CMD_INJECT_FAILURE (GPS off / ok; ``SYS_FAILURE_EN 1``).

One clock and one frame: scoring reads the firmware's own ULog after the flight (pyulog). Every topic is
stamped with PX4's boot time (µs, the lockstep simulation clock; the MAVLink ``time_boot_ms`` the pilot
stamps events with is the same clock). Truth is ``vehicle_global_position_groundtruth`` (SIH's rigid body),
projected into EKF2's local frame with PX4's own map projection (azimuthal equidistant on a sphere of
6 371 000 m about EKF2's origin, ``vehicle_local_position.ref_lat/ref_lon``: ``ne_from_latlon_px4``).
EKF2's belief is ``vehicle_local_position`` (the position the controllers fly on) with its ``xy_valid``
flag; our estimate is ``vehicle_visual_odometry``, i.e. what PX4's MAVLink receiver made of what the
companion sent, at the sample time PX4 assigned to it (``timestamp_sample``, after its TIMESYNC mapping:
what EKF2 fuses it as). The lag PX4 saw between that sample time and the message's arrival is reported.
Failsafes and modes come from the live MAVLink stream (HEARTBEAT, STATUSTEXT).

The scoring and the starvation check are sitl/ardupilot.py's (``score_tracks``, ``check_limits``,
``companion_timing``, ``FlightScore.starved``). SIH runs in lockstep with PX4's own scheduler at
``PX4_SIM_SPEED_FACTOR`` (``--speedup``, default 1: real time); the companion is not in the lockstep, so a
sped-up flight is checked for starvation as on ArduPilot.

Every process it starts is stopped on every exit path (normal end, error, Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import shutil
import socket
import struct
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl.ap_scenario import ApScenario, Step, list_px4_scenarios, load_px4_scenario
from sitl.ardupilot import (
    FlightResult,
    HarnessError,
    Live,
    Pilot,
    Processes,
    Track,
    _scratch,
    _toml_value,
    companion_timing,
    figure,
    limits_text,
    say_if_starved,
    score_tracks,
    table,
)

ROOT = Path(__file__).resolve().parents[1]
TAR_NAME = "px4-sitl.tar.gz"
AIRFRAME_SIH_QUADX = 10040
# PX4 src/lib/geo: the local frame is an azimuthal equidistant projection on a sphere of this radius
PX4_EARTH_RADIUS_M = 6371000.0
# docs/autopilot-setup.md, "PX4 (EKF2)": what a user sets for the companion (baseline: none of them)
COMPANION_PARAMS = {"EKF2_EV_CTRL": 5, "EKF2_EV_NOISE_MD": 0, "EKF2_HGT_REF": 0, "EKF2_EV_DELAY": 0}
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
MAV_CMD_INJECT_FAILURE = 420
MAV_CMD_DO_REPOSITION = 192
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
PX4_AUTO_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 7: "RTGS",
                  8: "FOLLOW", 9: "PRECLAND"}
# a mode the vehicle is put in by a failsafe, not by the pilot (the pilot only takes off and repositions)
FAILSAFE_MODES = ("AUTO.RTL", "AUTO.LAND", "ALTCTL", "STABILIZED", "MANUAL", "AUTO.PRECLAND")


def find_tarball(arg: str | None = None) -> Path | None:
    """The firmware tarball: ``arg``, else ``$PX4_SITL`` (the tarball or its folder), else ../shared."""
    for cand in (arg, os.environ.get("PX4_SITL"), str(ROOT.parent / "shared" / "px4-sitl")):
        if not cand:
            continue
        p = Path(cand)
        if p.is_dir():
            p = p / TAR_NAME
        if p.is_file():
            return p.resolve()
    return None


def extract(tarball: Path, into: Path) -> Path:
    """The firmware binary, extracted under ``into`` (never next to the tarball)."""
    binary = into / "px4-sitl" / "bin" / "px4"
    if not binary.exists():
        with tarfile.open(tarball) as tf:
            tf.extractall(into, filter="data")
    if not os.access(binary, os.X_OK):
        raise HarnessError(f"{tarball}: no executable px4-sitl/bin/px4 in it")
    return binary


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def udp_ports(instance: int) -> dict[str, int]:
    """PX4 SITL's MAVLink UDP ports for instance N in 0..9 (px4-rc.mavlink): the pilot sends to ``gcs``, the
    companion listens on ``onboard``."""
    if not 0 <= instance <= 9:
        raise HarnessError(f"PX4 SITL instance {instance}: only 0..9 have their own onboard port")
    return {"gcs": 18570 + instance, "onboard_local": 14580 + instance, "onboard": 14540 + instance}


def free_px4_instance() -> int:
    """A free instance number in 1..9: from 10 on px4-rc.mavlink sends every onboard link to 14549, and 0 is
    the instance a user starts by hand (its onboard port 14540 is the one the docs name)."""
    for k in range(9):
        n = 1 + (os.getpid() + k) % 9
        if all(_udp_free(p) for p in udp_ports(n).values()):
            return n
    raise HarnessError("no free PX4 SITL instance number 1..9 (UDP 18570 + N, 14580 + N, 14540 + N all taken)")


# ==================================================================== PX4's local frame
def ne_from_latlon_px4(origin: tuple[float, float], lat_deg: Any, lon_deg: Any) -> tuple[Any, Any]:
    """North/east (m) of a point in PX4's local frame about ``origin`` (deg): MapProjection::project."""
    lat0, lon0 = np.radians(origin[0]), np.radians(origin[1])
    lat, lon = np.radians(np.asarray(lat_deg, dtype=float)), np.radians(np.asarray(lon_deg, dtype=float))
    cos_dlon = np.cos(lon - lon0)
    arg = np.clip(np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * cos_dlon, -1.0, 1.0)
    c = np.arccos(arg)
    k = np.where(np.abs(c) > 0, c / np.where(np.abs(c) > 0, np.sin(c), 1.0), 1.0)
    n = k * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * cos_dlon) * PX4_EARTH_RADIUS_M
    e = k * np.cos(lat) * np.sin(lon - lon0) * PX4_EARTH_RADIUS_M
    return n, e


def latlon_from_ne_px4(origin: tuple[float, float], n_m: float, e_m: float) -> tuple[float, float]:
    """The inverse (MapProjection::reproject): latitude and longitude (deg) of a north/east point."""
    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    x, y = n_m / PX4_EARTH_RADIUS_M, e_m / PX4_EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c == 0.0:
        return origin
    lat = math.asin(math.cos(c) * math.sin(lat0) + x * math.sin(c) * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * math.sin(c), c * math.cos(lat0) * math.cos(c) - x * math.sin(lat0) * math.sin(c))
    return math.degrees(lat), math.degrees(lon)


def param_float(value: float, param_type: int) -> float:
    """The PARAM_SET float field for ``value`` (PX4: bytewise; an INT32 carries the int's four bytes)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        if not float(value).is_integer():
            raise HarnessError(f"{value!r} is not an integer (INT32 parameter)")
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def param_value(raw: float, param_type: int) -> float:
    """The value a PARAM_VALUE carries (the inverse of ``param_float``)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


def px4_mode_name(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main, str(main))
    return f"AUTO.{PX4_AUTO_MODES.get(sub, str(sub))}" if main == 4 else name


# ==================================================================== processes
class Px4Processes(Processes):
    """PX4 SITL (SIH) and (optionally) the companion, stopped on every exit path (``Processes.stop``)."""

    autopilot_name = "px4"
    autopilot_out = "px4.out"

    def start_autopilot(self) -> None:
        run = self.work / "run"
        run.mkdir(exist_ok=True)
        env = dict(os.environ, PX4_SYS_AUTOSTART=str(AIRFRAME_SIH_QUADX), PX4_SIM_MODEL="sihsim_quadx",
                   PX4_SIMULATOR="sihsim", HEADLESS="1", PX4_SIM_SPEED_FACTOR=f"{self.speedup:g}")
        cmd = [str(self.binary), "-d", "-i", str(self.instance), "-w", str(run),
               str(self.binary.parent.parent / "etc")]
        with (self.work / self.autopilot_out).open("ab") as out:
            self.ap = subprocess.Popen(cmd, cwd=run, stdout=out, stderr=subprocess.STDOUT, env=env,
                                       stdin=subprocess.DEVNULL, start_new_session=True)

    def stop_autopilot(self) -> None:
        """Stop PX4 alone (the reboot after setting parameters); the companion is not running yet."""
        comp, self.companion = self.companion, None
        self.stop()
        self.companion = comp
        self.ap = None

    def shell(self, command: str) -> str:
        """A PX4 shell command on the running instance through its client (``bin/px4-<module> --instance N
        ARGS``); ``{onboard_local}`` / ``{gcs}`` stand for the instance's link ports. Returns the output."""
        words = command.format(**udp_ports(self.instance)).split()
        client = self.binary.with_name(f"px4-{words[0]}")
        if not client.exists():
            raise HarnessError(f"no PX4 module {words[0]!r} in {self.binary.parent}")
        out = subprocess.run([str(client), "--instance", str(self.instance), *words[1:]], cwd=self.work / "run",
                             capture_output=True, timeout=20, stdin=subprocess.DEVNULL)
        text = (out.stdout + out.stderr).decode(errors="replace").strip()
        if out.returncode != 0:
            raise HarnessError(f"PX4 shell {command!r} failed ({out.returncode}): {text}")
        return text

    @property
    def companion_url(self) -> str:
        return f"udpin:127.0.0.1:{udp_ports(self.instance)['onboard']}"


# ==================================================================== the pilot (a scripted ground station)
class Px4Pilot(Pilot):
    """sitl/ardupilot.py's pilot (I/O pump, waits, mission steps) with PX4's link, modes and commands."""

    def __init__(self, instance: int, live: Live, procs: Processes, timeout_wall_s: float) -> None:
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.live = live
        self.procs = procs
        # udpout: we send first (PX4 then answers this socket's port for the rest of its life)
        self.m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp_ports(instance)['gcs']}", source_system=255,
                                            source_component=190)
        self.mav = self.m.mav
        self.sysid = instance + 1  # px4-rc: MAV_SYS_ID = instance + 1
        self.t_s = 0.0
        self.mode = -1
        self.mode_name = ""
        self.armed = False
        self.pos_ned_m: np.ndarray | None = None
        self.truth_ned_m: np.ndarray | None = None
        self.origin: tuple[float, float] | None = None
        self.origin_alt_m = math.nan
        self.ekf_flags = 0
        self._next_hb = 0.0
        self._next_status = 0.0
        self._wall_deadline = time.monotonic() + timeout_wall_s
        self.texts: list[str] = []
        self.params: dict[str, tuple[float, int]] = {}  # name: (value, MAV_PARAM_TYPE) as PX4 last said
        self.acks: dict[int, int] = {}  # command: MAV_RESULT of its last COMMAND_ACK

    # ---------------------------------------------------------------- I/O
    def _send_periodic(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID

    def _on(self, msg: Any) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() != self.sysid:
            return
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & 128)
            if armed != self.armed:
                self.armed = armed
                self.live.add(self.t_s, "armed", "armed" if armed else "disarmed")
            if msg.custom_mode != self.mode:
                name = px4_mode_name(msg.custom_mode)
                if self.mode >= 0:
                    self.live.add(self.t_s, "mode", name)
                    if name in FAILSAFE_MODES and self.live.window and self.live.failsafe_t_s is None:
                        self.live.add(self.t_s, "failsafe", f"mode {name}")
                self.mode, self.mode_name = msg.custom_mode, name
        elif kind == "STATUSTEXT":
            msg.text = msg.text.rstrip("\x00").rstrip()  # PX4 ends its texts with a tab
            super()._on(msg)
        elif kind == "PARAM_VALUE":
            name = msg.param_id.rstrip("\x00")
            self.params[name] = (param_value(msg.param_value, msg.param_type), int(msg.param_type))
        elif kind == "HIL_STATE_QUATERNION" and self.origin is not None:
            self.truth_ned_m = np.array([*ne_from_latlon_px4(self.origin, msg.lat * 1e-7, msg.lon * 1e-7), 0.0])
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif kind == "GLOBAL_POSITION_INT" and self.pos_ned_m is not None:
            # the AMSL altitude of EKF2's local z = 0 (GPS_GLOBAL_ORIGIN's altitude can read 0 early on)
            self.origin_alt_m = msg.alt * 1e-3 + float(self.pos_ned_m[2])
        elif kind == "COMMAND_ACK":
            self.acks[int(msg.command)] = int(msg.result)
        elif kind == "ESTIMATOR_STATUS":
            if msg.flags != self.ekf_flags:
                self.live.ekf_flags.append((self.t_s, int(msg.flags)))
            self.ekf_flags = int(msg.flags)
        else:
            super()._on(msg)  # time_boot_ms, LOCAL_POSITION_NED

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.mav.command_long_send(self.sysid, 1, cmd, 0, *p)

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET with PX4's bytewise encoding, in the type PX4 says the parameter has; checked."""
        if name not in self.params:
            self.wait_until(lambda: self._read_param(name), 20, f"the type of parameter {name}")
        ptype = self.params[name][1]
        self.params.pop(name)
        deadline = [0.0]

        def confirmed() -> bool:
            if name in self.params:
                return True
            if self.t_s >= deadline[0]:
                deadline[0] = self.t_s + 1.0
                self.mav.param_set_send(self.sysid, 1, name.encode(), param_float(value, ptype), ptype)
            return False

        self.wait_until(confirmed, 20, f"PX4 to confirm {name} = {value:g}")
        if self.params[name][0] != (value if ptype != MAV_PARAM_TYPE_REAL32 else np.float32(value)):
            raise HarnessError(f"PX4 took {name} = {self.params[name][0]:g}, not {value:g}")

    def ensure_params(self, params: dict[str, float]) -> None:
        """After the reboot: each parameter as set, else set again (once, PX4 lost a parameters.bson write
        on a SIGTERM shortly after the sets; EKF2_EV_CTRL and the others take effect at run time)."""
        for name, value in params.items():
            self.params.pop(name, None)
            self.wait_until(functools.partial(self._read_param, name), 20, f"parameter {name}")
            got, ptype = self.params[name]
            if got != (value if ptype != MAV_PARAM_TYPE_REAL32 else np.float32(value)):
                self.live.add(self.t_s, "param", f"{name} was {got:g} after the reboot: set again")
                self.set_param(name, value)

    def _read_param(self, name: str) -> bool:
        if name in self.params:
            return True
        if int(time.monotonic() * 2) % 2 == 0:
            self.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
        return False

    def goto(self, ned: tuple[float, float, float], yaw_deg: float | None = None) -> None:
        """MAV_CMD_DO_REPOSITION to the lat/lon of a point of EKF2's local frame (Hold mode flies there). No
        heading: a PX4 mission has no ``yaw_deg`` (the parser refuses it), so ``yaw_deg`` is always None."""
        assert self.origin is not None and yaw_deg is None
        if self.live.failsafe_t_s is not None:
            return  # the harness does not take the vehicle back from PX4's failsafe (a pilot's decision)
        lat, lon = latlon_from_ne_px4(self.origin, ned[0], ned[1])
        self.mav.command_int_send(self.sysid, 1, 0, MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, math.nan,
                                  round(lat * 1e7), round(lon * 1e7), self.origin_alt_m - ned[2])

    def _status(self) -> None:
        if self.t_s < self._next_status or self.pos_ned_m is None:
            return
        self._next_status = self.t_s + 5.0
        err = ""
        if self.truth_ned_m is not None:
            err = f"  EKF2 error {float(np.linalg.norm(self.pos_ned_m[:2] - self.truth_ned_m[:2])):6.2f} m"
        p = self.pos_ned_m
        print(f"[{self.t_s:7.1f} s] status   {self.mode_name:10s} EKF2 N {p[0]:7.1f} E {p[1]:7.1f} D {p[2]:6.1f}"
              f"{err}  flags 0x{self.ekf_flags:03x}", flush=True)

    # ---------------------------------------------------------------- the flight
    def boot(self) -> None:
        self.pump(0.5)
        self.wait_until(lambda: self.t_s > 0, 60, "the autopilot's clock")

    def set_params(self, params: dict[str, float]) -> None:
        for name, value in params.items():
            self.set_param(name, value)
            kind = "INT32" if self.params[name][1] == MAV_PARAM_TYPE_INT32 else "REAL32"
            self.live.add(self.t_s, "param", f"{name} = {value:g} ({kind})", echo=False)

    def fly(self, sc: ApScenario, with_companion: bool) -> None:
        self.boot()
        for msg_id, hz in ((32, 20), (115, 10), (230, 2), (253, 0)):
            if hz:
                self.interval(msg_id, hz)
        self.wait_until(lambda: (self.origin is not None and math.isfinite(self.origin_alt_m)) or self._ask_origin(),
                        120, "the EKF origin")
        self.live.add(self.t_s, "origin", f"{self.origin} {self.origin_alt_m:.1f} m")
        next_arm = [0.0]

        def try_arm() -> bool:
            if self.armed:
                return True
            if self.t_s >= next_arm[0]:
                next_arm[0] = self.t_s + 3.0
                self.command(400, 1)  # MAV_CMD_COMPONENT_ARM_DISARM
            return False

        self.wait_until(try_arm, 120, "arming")
        self.command(22, 0, 0, 0, math.nan, math.nan, math.nan, self.origin_alt_m + sc.takeoff_alt_m)
        self.live.add(self.t_s, "takeoff", f"to {sc.takeoff_alt_m:g} m")
        self.wait_until(lambda: self.pos_ned_m is not None and -self.pos_ned_m[2] > sc.takeoff_alt_m - 1.0,
                        90, "the take-off altitude")
        self.wait_sim(3.0)
        goto: tuple[float, float, float] | None = None
        for i, step in enumerate(sc.steps):
            goto = self._step(i, step, goto)
        self.live.completed = True

    def _step(self, i: int, step: Step, goto: tuple[float, float, float] | None) -> Any:
        if step.inject is not None:
            self.inject(*step.inject)
        return super()._step(i, step, goto)

    def inject(self, unit: int, kind: int, wait_s: float = 3.0) -> None:
        """MAV_CMD_INJECT_FAILURE, which must be acknowledged as accepted: a firmware that ignores it (this
        SIH build logs the command and never answers) would otherwise fly a mission without its GNSS event."""
        self.acks.pop(MAV_CMD_INJECT_FAILURE, None)
        self.command(MAV_CMD_INJECT_FAILURE, unit, kind, 0)
        self.live.add(self.t_s, "set", f"MAV_CMD_INJECT_FAILURE unit {unit} type {kind}")
        end = self.t_s + wait_s
        while MAV_CMD_INJECT_FAILURE not in self.acks and self.t_s < end:
            self.pump()
        result = self.acks.get(MAV_CMD_INJECT_FAILURE)
        if result != 0:  # MAV_RESULT_ACCEPTED
            raise HarnessError("PX4 did not accept MAV_CMD_INJECT_FAILURE "
                               f"({'no COMMAND_ACK' if result is None else f'MAV_RESULT {result}'} in {wait_s:g} s; "
                               "needs SYS_FAILURE_EN 1 and a simulator that implements the failure)")


# ==================================================================== the ULog and the score
def read_ulog(path: Path) -> tuple[dict[str, Track], dict[str, Any]]:
    """truth, ekf2 and companion tracks in EKF2's local frame, PX4 boot seconds; and per ekf2 sample whether
    EKF2 said its horizontal position is valid; plus diagnostics (EKF2's fusion flags, stamps)."""
    from pyulog import ULog

    topics = ["vehicle_local_position", "vehicle_global_position_groundtruth", "vehicle_visual_odometry",
              "estimator_status_flags", "estimator_aid_src_ev_pos"]
    u = ULog(str(path), topics)
    data = {d.name: d.data for d in u.data_list if d.multi_id == 0}
    params_at_boot = {k: u.initial_parameters.get(k) for k in (*COMPANION_PARAMS, "SIM_GPS_USED", "SYS_FAILURE_EN")}
    if "vehicle_local_position" not in data or "vehicle_global_position_groundtruth" not in data:
        raise HarnessError(f"{path}: no vehicle_local_position or ground truth in the log")
    lp = data["vehicle_local_position"]
    valid_ref = np.flatnonzero(lp["xy_global"] > 0)
    if not len(valid_ref):
        raise HarnessError(f"{path}: EKF2 never had a global origin")
    i0 = valid_ref[0]
    origin = (float(lp["ref_lat"][i0]), float(lp["ref_lon"][i0]))
    gt = data["vehicle_global_position_groundtruth"]
    n, e = ne_from_latlon_px4(origin, gt["lat"], gt["lon"])
    t_gt = gt["timestamp"] * 1e-6
    tracks = {"truth": Track(t_gt, np.column_stack([n, e, -(gt["alt"] - gt["alt"][0])])),
              "ekf2": Track(lp["timestamp"] * 1e-6, np.column_stack([lp["x"], lp["y"], lp["z"]]))}
    diag: dict[str, Any] = {"params_at_boot": params_at_boot, "ekf2_origin_deg": origin,
                            "ekf2_origin_changes": int(np.sum(np.diff(lp["ref_lat"][i0:]) != 0)),
                            "ekf2_xy_resets": int(lp["xy_reset_counter"][-1] - lp["xy_reset_counter"][i0])}
    ok = lp["xy_valid"] > 0
    vo = data.get("vehicle_visual_odometry")
    if vo is not None and len(vo["timestamp"]):
        sig = np.sqrt(np.maximum(0.0, 0.5 * (vo["position_variance[0]"] + vo["position_variance[1]"])))
        tracks["companion"] = Track(vo["timestamp_sample"] * 1e-6,
                                    np.column_stack([vo[f"position[{k}]"] for k in range(3)]), sig)
        # uint64 in the log: a sample time mapped before boot (a wrong TIMESYNC offset) wraps round
        lag = (vo["timestamp"].astype(np.uint64) - vo["timestamp_sample"].astype(np.uint64)).view(np.int64) * 1e-3
        wild = np.abs(lag) > 1000.0
        sane = lag[~wild] if (~wild).any() else np.array([math.nan])
        diag["ev_stamp_lag_ms"] = {"p50": float(np.median(sane)), "min": float(np.min(sane)),
                                   "max": float(np.max(sane)), "off_by_over_1s": int(wild.sum()), "n": len(lag)}
        diag["ev_pose_frame"] = int(vo["pose_frame"][-1])
    ef = data.get("estimator_status_flags")
    if ef is not None:
        diag["flags_t_s"] = ef["timestamp"] * 1e-6
        for k in ("cs_gnss_pos", "cs_ev_pos", "cs_ev_vel", "cs_inertial_dead_reckoning"):
            if k in ef:
                diag[k] = ef[k]
    ev = data.get("estimator_aid_src_ev_pos")
    if ev is not None:
        diag["ev_pos_t_s"] = ev["timestamp"] * 1e-6
        diag["ev_pos_test_ratio"] = np.maximum(ev["test_ratio[0]"], ev["test_ratio[1]"])
        diag["ev_pos_rejected"] = ev["innovation_rejected"] > 0
    diag["ekf2_ok"] = ok
    return tracks, diag


def window_diagnostics(diag: dict[str, Any], w0: float, w1: float) -> dict[str, float]:
    """What EKF2 was fusing before and during the GNSS event: fraction of time per flag, EV test ratios."""
    out: dict[str, float] = {}
    for span, (a, b) in (("pre", (w0 - 20.0, w0)), ("window", (w0, w1))):
        if "flags_t_s" in diag:
            t = diag["flags_t_s"]
            m = (t >= a) & (t < b)
            for k in ("cs_gnss_pos", "cs_ev_pos", "cs_ev_vel", "cs_inertial_dead_reckoning"):
                if k in diag and m.any():
                    out[f"{span}_{k}"] = round(float(np.mean(diag[k][m])), 2)
        if "ev_pos_t_s" in diag:
            t = diag["ev_pos_t_s"]
            m = (t >= a) & (t < b)
            if m.any():
                out[f"{span}_ev_pos_test_ratio_p50"] = round(float(np.median(diag["ev_pos_test_ratio"][m])), 2)
                out[f"{span}_ev_pos_rejected"] = round(float(np.mean(diag["ev_pos_rejected"][m])), 2)
    return out


def pre_window_rms_m(tracks: dict[str, Track], name: str, w0: float, span_s: float = 20.0) -> float:
    """The track's horizontal RMS error over the ``span_s`` before the GNSS event (GNSS healthy)."""
    from sitl.ardupilot import horizontal_error

    if name not in tracks:
        return math.nan
    tr = tracks[name]
    m = (tr.t_s >= w0 - span_s) & (tr.t_s < w0)
    if not m.any():
        return math.nan
    return float(np.sqrt(np.mean(horizontal_error(tracks["truth"], tr)[m] ** 2)))


# ==================================================================== one flight
@dataclass
class Px4FlightResult(FlightResult):
    diagnostics: dict[str, Any]


def fly(sc: ApScenario, *, binary: Path, baseline: bool = False, speedup: float = 1.0,
        sets: list[str] | None = None, work: Path | None = None, instance: int | None = None,
        px4_shell: list[str] | None = None) -> Px4FlightResult:
    """Fly one mission; ``binary`` is the firmware tarball (extracted in the scratch folder ``work``, kept,
    or a temporary one, removed). ``px4_shell``: PX4 shell commands run after the flight boot, before the
    companion starts (experiments, e.g. ``mavlink stream -u {onboard_local} -s TIMESYNC -r 0``)."""
    with _scratch(work) as wd:
        wd = wd.resolve()
        px4 = extract(binary, wd)
        params = {**({} if baseline else COMPANION_PARAMS), **sc.params}
        procs = Px4Processes(px4, wd, instance if instance is not None else free_px4_instance(), speedup, params)
        live = Live()
        wall_limit = 60.0 + (sc.sim_timeout_s + 120.0) / max(speedup, 0.1) * 1.5
        try:
            if params:  # set as a user would, then reboot: EKF2_EV_DELAY is read at boot only
                procs.start_autopilot()
                pilot = Px4Pilot(procs.instance, live, procs, 120.0)
                try:
                    pilot.boot()
                    pilot.set_params(params)
                    pilot.wait_sim(3.0)  # PX4 saves parameters.bson shortly after a change
                finally:
                    pilot.m.close()
                procs.stop_autopilot()
                live.add(0.0, "reboot", "parameters set, PX4 restarted")
            procs.start_autopilot()
            if px4_shell:
                time.sleep(8.0)  # the instance's shell server is up once its start-up script has run
                for cmd in px4_shell:
                    live.add(0.0, "shell", f"{cmd}: {procs.shell(cmd)[-200:]}")
            if not baseline:
                comp_sets = [f"{k}={_toml_value(v)}" for k, v in sc.companion.items()] + list(sets or [])
                procs.start_companion(comp_sets, wd / "records")
            pilot = Px4Pilot(procs.instance, live, procs, wall_limit)
            try:
                pilot.boot()
                pilot.ensure_params(params)
                pilot.fly(sc, with_companion=not baseline)
            except HarnessError as exc:
                live.abort_reason = str(exc)
                live.add(pilot.t_s, "abort", str(exc))
            finally:
                with contextlib.suppress(Exception):
                    pilot.m.close()
        finally:
            procs.stop()
        logs = sorted((wd / "run" / "log").glob("*/*.ulg"), key=lambda p: p.stat().st_mtime)
        if not logs:
            raise HarnessError(f"the autopilot wrote no ULog in {wd}/run/log ({live.abort_reason})")
        tracks, diag = read_ulog(logs[-1])
        ok = diag.pop("ekf2_ok")
        s = score_tracks(sc, live, tracks["truth"], tracks["ekf2"], tracks.get("companion"), ok, baseline=baseline,
                         speedup=speedup, ekf_name="EKF2")
        if not baseline:
            s.companion_timing = companion_timing(wd / "companion.log")
        w0, w1 = s.window_s
        summary: dict[str, Any] = {k: v for k, v in diag.items() if not isinstance(v, np.ndarray)}
        summary.update(window_diagnostics(diag, w0, w1))
        summary["ekf2_pre_window_rms_m"] = s.ekf3_pre_window_rms_m
        summary["companion_pre_window_rms_m"] = pre_window_rms_m(tracks, "companion", w0)
        return Px4FlightResult(s, tracks, wd, summary)


# ==================================================================== command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="px4-loss30",
                        help=f"mission name or TOML path (known: {', '.join(list_px4_scenarios())})")
    parser.add_argument("--baseline", action="store_true", help="fly without the companion: EKF2 alone")
    parser.add_argument("--speedup", type=float, default=1.0,
                        help="PX4_SIM_SPEED_FACTOR (default 1: real time)")
    parser.add_argument("--sitl-tar", help=f"the firmware tarball or its folder (default $PX4_SITL, else "
                                           f"../shared/px4-sitl/{TAR_NAME})")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="extra `companion run --set` override (repeatable)")
    parser.add_argument("--param", metavar="NAME=VALUE", action="append", default=[],
                        help="extra PX4 parameter set before the reboot (repeatable)")
    parser.add_argument("--px4-shell", metavar="CMD", action="append", default=[],
                        help="PX4 shell command run on the instance after boot (repeatable; {onboard_local} and "
                             "{gcs} are its link ports), e.g. 'mavlink stream -u {onboard_local} -s TIMESYNC -r 0'")
    parser.add_argument("--out", default="out/px4", help="folder for the score JSON, the table and the plot "
                                                         "(default out/px4)")
    parser.add_argument("--keep", action="store_true", help="keep the scratch folder (firmware, ULog, "
                                                            "companion log and record) under --out")
    parser.add_argument("--no-plot", action="store_true", help="no PNG")
    parser.add_argument("--instance", type=int, help="SITL instance number (default: a free one)")


def diagnostics_text(d: dict[str, Any]) -> str:
    def f(k: str) -> str:
        v = d.get(k)
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}"

    rows = [f"before the GNSS event (20 s): EKF2 {f('ekf2_pre_window_rms_m')} m RMS, companion "
            f"{f('companion_pre_window_rms_m')} m RMS; EKF2 fusing GNSS {f('pre_cs_gnss_pos')}, EV position "
            f"{f('pre_cs_ev_pos')}, EV velocity {f('pre_cs_ev_vel')} of the time; EV position test ratio p50 "
            f"{f('pre_ev_pos_test_ratio_p50')}, rejected {f('pre_ev_pos_rejected')}",
            f"in the window: EKF2 fusing GNSS {f('window_cs_gnss_pos')}, EV position {f('window_cs_ev_pos')}, "
            f"EV velocity {f('window_cs_ev_vel')}, dead reckoning {f('window_cs_inertial_dead_reckoning')}; EV "
            f"position test ratio p50 {f('window_ev_pos_test_ratio_p50')}, rejected {f('window_ev_pos_rejected')}",
            f"EKF2 origin changes {d.get('ekf2_origin_changes')}, xy resets {d.get('ekf2_xy_resets')}"]
    if "ev_stamp_lag_ms" in d:
        lag = d["ev_stamp_lag_ms"]
        rows.append(f"EV sample time PX4 assigned vs arrival: p50 {lag['p50']:.1f} ms (min {lag['min']:.1f}, "
                    f"max {lag['max']:.1f}); {lag['off_by_over_1s']} of {lag['n']} stamped more than 1 s off "
                    f"(a TIMESYNC offset applied to a stamp already in PX4's clock); "
                    f"pose frame {d.get('ev_pose_frame')}")
    return "\n".join(rows)


def _param_args(items: list[str]) -> dict[str, float]:
    out = {}
    for it in items:
        name, _, value = it.partition("=")
        if not name.isupper() or not value:
            raise ValueError(f"--param {it!r}: expected NAME=VALUE")
        out[name] = float(value)
    return out


def run(args: argparse.Namespace) -> int:
    tarball = find_tarball(args.sitl_tar)
    if tarball is None:
        print(f"no PX4 SITL firmware: pass --sitl-tar, or set PX4_SITL to {TAR_NAME} or its folder "
              "(see ../shared/px4-sitl/README.md)", file=sys.stderr)
        return 2
    try:
        sc = load_px4_scenario(args.scenario)
        extra = _param_args(args.param)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    if extra:
        sc = ApScenario(**{**sc.__dict__, "params": {**sc.params, **extra}})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{sc.name}{'-baseline' if args.baseline else ''}"
    work = out / f"{stem}.work" if args.keep else None
    if work is not None and work.exists():
        shutil.rmtree(work)
    print(f"flying {sc.name} ({'EKF2 alone' if args.baseline else 'with the companion'}) on {tarball}, "
          f"speed-up {args.speedup:g}", flush=True)
    try:
        res = fly(sc, binary=tarball, baseline=args.baseline, speedup=args.speedup, sets=args.set, work=work,
                  instance=args.instance, px4_shell=args.px4_shell)
    except HarnessError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    text = table(res.score) + "\n" + diagnostics_text(res.diagnostics)
    text += "\n" + limits_text(res.score, sc)
    print(text)
    import json

    (out / f"{stem}.score.json").write_text(json.dumps({**json.loads(res.score.to_json()),
                                                         "diagnostics": res.diagnostics}, indent=2, default=float))
    (out / f"{stem}.table.md").write_text(text + "\n")
    if not args.no_plot:
        with contextlib.suppress(ImportError):
            print(f"plot: {figure(out / f'{stem}.png', res.score, res.tracks)}")
    print(f"score: {out / f'{stem}.score.json'}")
    if say_if_starved(res.score):
        return 1
    return 0 if res.score.completed else 1
