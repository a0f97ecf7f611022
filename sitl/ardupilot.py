"""``sitl ardupilot``: fly ArduPilot's own TradHeli firmware (real EKF3) through a GNSS event, closed loop.

It starts ``arducopter-heli`` (``--sitl-bin``, else ``$ARDUPILOT_SITL``, else ``../shared/ardupilot-sitl``)
in a scratch folder with its own eeprom and a free instance number, starts ``companion run`` on the
autopilot's SERIAL1 (TCP 5762 + 10 N) unless ``--baseline``, and flies a mission from
``sitl/scenarios/ardupilot/NAME.toml`` as a ground station on SERIAL0 (TCP 5760 + 10 N): GUIDED, arm,
rotor run-up, take-off, position targets, parameter events (``SIM_GPS1_ENABLE``, ``SIM_GPS1_JAM``, ...).

Scoring reads the autopilot's own DataFlash log after the flight, so truth, EKF3 and our estimate share
one clock: truth is the simulator's ``SIM`` record (the vehicle's real latitude and longitude), EKF3's
belief is LOCAL_POSITION_NED as the ground station received it (stamped ``time_boot_ms``, the log's clock:
the position the vehicle flies on, also while EKF3 has lost it, when the log's ``POS`` stops and ``XKF1``
holds a constant-position fallback), our estimate is ``VISP`` (what AP_VisualOdom received), all in
ArduPilot's own local frame (its flat-earth offsets from the EKF origin, ``ORGN``). Failsafes, modes and
EKF health come from the live MAVLink stream (STATUSTEXT, HEARTBEAT, EKF_STATUS_REPORT).

Every process it starts is stopped on every exit path (normal end, error, Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.clitools import entry_point
from sitl.ap_scenario import ApScenario, Limits, Step, list_ap_scenarios, load_ap_scenario

ROOT = Path(__file__).resolve().parents[1]
BIN_NAME = "arducopter-heli"
HOME = "-35.363261,149.165230,584,353"
# ArduPilot AP_Common/Location.cpp: metres per 1e-7 degree of latitude (its flat-earth local frame)
LOCATION_SCALING_FACTOR = 0.011131884502145034
# what every flight needs; VISO_* and the source sets only with the companion (docs/autopilot-setup.md)
BOOT_PARAMS = {"LOG_DISARMED": 1, "LOG_FILE_DSRMROT": 0}
COMPANION_PARAMS = {"VISO_TYPE": 1, "EK3_SRC2_POSXY": 6, "EK3_SRC2_VELXY": 6, "EK3_SRC2_POSZ": 1,
                    "EK3_SRC2_VELZ": 0, "EK3_SRC2_YAW": 1, "EK3_SRC_OPTIONS": 0}
COPTER_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS"}
EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128
RETURN_WINDOW_S = 20.0
PRE_WINDOW_S = 20.0
# a companion whose IMU-to-estimate latency p99 (wall clock) passes this did not keep up with the simulator;
# on an idle 2-core machine at speed-up 5 it is 3-11 ms
STARVED_P99_MS = 50.0
RADIUS_99_PER_SIGMA = math.sqrt(2.0 * math.log(100.0))  # 99 % radius of a 2-D Gaussian, per-axis sigmas: 3.03


class HarnessError(RuntimeError):
    pass


def find_binary(arg: str | None = None) -> Path | None:
    """The SITL binary: ``arg``, else ``$ARDUPILOT_SITL`` (the binary or its folder), else ../shared."""
    for cand in (arg, os.environ.get("ARDUPILOT_SITL"), str(ROOT.parent / "shared" / "ardupilot-sitl")):
        if not cand:
            continue
        p = Path(cand)
        if p.is_dir():
            p = p / BIN_NAME
        if p.is_file() and os.access(p, os.X_OK):
            return p.resolve()
    return None


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(start: int = 1) -> int:
    """An instance number whose TCP ports (5760..5763 + 10 N) and simulator UDP ports are free."""
    for n in range(start + os.getpid() % 20, start + os.getpid() % 20 + 60):
        if all(_port_free(p + 10 * n) for p in (5760, 5762, 5763)):
            return n
    raise HarnessError("no free ArduPilot SITL instance number (ports 5760 + 10 N all taken)")


# ==================================================================== flight record
@dataclass
class Event:
    t_s: float
    kind: str  # "text", "mode", "armed", "set", "window", "failsafe", "goto"
    text: str


@dataclass
class Live:
    """What the ground station saw during the flight (simulation time, s)."""

    events: list[Event] = field(default_factory=list)
    ekf_flags: list[tuple[float, int]] = field(default_factory=list)
    local_ned: list[tuple[float, float, float, float]] = field(default_factory=list)  # (t_s, N, E, D)
    window: list[float] = field(default_factory=list)  # [start, end]
    window_goto_ned_m: tuple[float, float, float] | None = None
    completed: bool = False
    abort_reason: str = ""

    def add(self, t_s: float, kind: str, text: str, echo: bool = True) -> None:
        self.events.append(Event(round(t_s, 2), kind, text))
        if echo:
            print(f"[{t_s:7.1f} s] {kind:8s} {text}", flush=True)

    @property
    def failsafe_t_s(self) -> float | None:
        for e in self.events:
            if e.kind == "failsafe":
                return e.t_s
        return None


# ==================================================================== processes
class Processes:
    """ArduPilot SITL and (optionally) the companion, stopped on every exit path."""

    def __init__(self, binary: Path, work: Path, instance: int, speedup: float, params: dict[str, float]) -> None:
        self.binary, self.work, self.instance, self.speedup = binary, work, instance, speedup
        self.params = params
        self.ap: subprocess.Popen[bytes] | None = None
        self.companion: subprocess.Popen[bytes] | None = None

    @property
    def gcs_port(self) -> int:
        return 5760 + 10 * self.instance

    @property
    def companion_port(self) -> int:
        return 5762 + 10 * self.instance

    def start_autopilot(self) -> None:
        extra = self.work / "harness.parm"
        extra.write_text("".join(f"{k} {v:g}\n" for k, v in self.params.items()))
        defaults = f"{self.binary.parent / 'copter-heli.parm'},{extra}"
        cmd = [str(self.binary), "-w", "--model", "heli", "--speedup", f"{self.speedup:g}", f"-I{self.instance}",
               "--defaults", defaults, "--home", HOME]
        with (self.work / self.autopilot_out).open("wb") as out:
            self.ap = subprocess.Popen(cmd, cwd=self.work, stdout=out, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, start_new_session=True)

    # what the companion's link URL, the autopilot's name and its output file are (Px4Processes overrides them)
    autopilot_name = BIN_NAME
    autopilot_out = "arducopter.out"

    @property
    def companion_url(self) -> str:
        return f"tcp:127.0.0.1:{self.companion_port}"

    def start_companion(self, sets: list[str], record_dir: Path) -> None:
        record_dir.mkdir(parents=True, exist_ok=True)
        cmd = [*entry_point("companion"), "run", "--autopilot", self.companion_url, "--record-dir", str(record_dir)]
        for s in sets:
            cmd += ["--set", s]
        env = dict(os.environ, COMPANION_LOG_FORMAT="json")
        with (self.work / "companion.log").open("wb") as out:
            self.companion = subprocess.Popen(cmd, cwd=self.work, stdout=out, stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, env=env, start_new_session=True)

    def check_alive(self) -> None:
        if self.ap is not None and self.ap.poll() is not None:
            raise HarnessError(f"{self.autopilot_name} exited with {self.ap.returncode} "
                               f"(see {self.work}/{self.autopilot_out})")
        if self.companion is not None and self.companion.poll() is not None:
            raise HarnessError(f"companion exited with {self.companion.returncode} (see {self.work}/companion.log)")

    def stop(self) -> None:
        for p in (self.companion, self.ap):
            if p is None or p.poll() is not None:
                continue
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()


# ==================================================================== the pilot (a scripted ground station)
class Pilot:
    # the heading of the last position target (None: the autopilot's own); a class default, so that a subclass
    # with its own __init__ (sitl.px4.Px4Pilot) has it too
    last_yaw_deg: float | None = None

    def __init__(self, port: int, live: Live, procs: Processes, timeout_wall_s: float) -> None:
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.live = live
        self.procs = procs
        deadline = time.monotonic() + 20.0
        while True:  # the binary opens its port a moment after start
            try:
                self.m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                                    source_component=190, autoreconnect=False)
                break
            except OSError:
                procs.check_alive()
                if time.monotonic() > deadline:
                    raise HarnessError(f"could not connect to the autopilot on TCP {port}") from None
                time.sleep(0.2)
        self.mav = self.m.mav
        self.t_s = 0.0  # simulation time (time_boot_ms of the autopilot)
        self.mode = -1
        self.armed = False
        self.pos_ned_m: np.ndarray | None = None
        self.truth_ned_m: np.ndarray | None = None
        self.origin: tuple[float, float] | None = None
        self.ekf_flags = 0
        self.ch8 = 1000
        self._next_hb = 0.0
        self._next_rc = 0.0
        self._next_status = 0.0
        self._wall_deadline = time.monotonic() + timeout_wall_s
        self.texts: list[str] = []

    # ---------------------------------------------------------------- I/O
    def _send_periodic(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
        if now >= self._next_rc:
            self._next_rc = now + 0.1
            self.mav.rc_channels_override_send(1, 1, 0, 0, 0, 0, 0, 0, 0, self.ch8)

    def pump(self, wall_s: float = 0.05) -> None:
        """Send what is due, then read everything that arrives for up to ``wall_s``."""
        self._send_periodic()
        self.procs.check_alive()
        if time.monotonic() > self._wall_deadline:
            raise HarnessError("the flight took longer than its wall-clock limit")
        end = time.monotonic() + wall_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if msg is None:
                break
            self._on(msg)
            if time.monotonic() >= end:
                break

    def _on(self, msg: Any) -> None:
        kind = msg.get_type()
        if hasattr(msg, "time_boot_ms") and msg.get_srcComponent() == 1:
            self.t_s = max(self.t_s, msg.time_boot_ms / 1000.0)
        if kind == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & 128)
            if armed != self.armed:
                self.armed = armed
                self.live.add(self.t_s, "armed", "armed" if armed else "disarmed")
            if msg.custom_mode != self.mode:
                if self.mode >= 0:
                    self.live.add(self.t_s, "mode", COPTER_MODES.get(msg.custom_mode, str(msg.custom_mode)))
                    if msg.custom_mode in (6, 9) and self.live.window:
                        self.live.add(self.t_s, "failsafe", f"mode {COPTER_MODES.get(msg.custom_mode)}")
                self.mode = msg.custom_mode
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00")
            src = "companion" if msg.get_srcComponent() != 1 else "autopilot"
            self.texts.append(text)
            self.live.add(self.t_s, "text", f"{src}: {text}")
            if "ailsafe" in text and self.live.failsafe_t_s is None and self.armed:
                self.live.add(self.t_s, "failsafe", text)
        elif kind == "LOCAL_POSITION_NED":
            self.pos_ned_m = np.array([msg.x, msg.y, msg.z])
            self.live.local_ned.append((msg.time_boot_ms / 1000.0, msg.x, msg.y, msg.z))
        elif kind == "SIM_STATE" and self.origin is not None:
            self.truth_ned_m = np.array([*ne_from_latlon(self.origin, msg.lat * 1e-7 if abs(msg.lat) > 1e3
                                                         else msg.lat, msg.lon * 1e-7 if abs(msg.lon) > 1e3
                                                         else msg.lon), 0.0])
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif kind == "EKF_STATUS_REPORT":
            if msg.flags != self.ekf_flags:
                self.live.ekf_flags.append((self.t_s, int(msg.flags)))
            self.ekf_flags = int(msg.flags)

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.mav.command_long_send(1, 1, cmd, 0, *p)

    def interval(self, msg_id: int, hz: float) -> None:
        self.command(511, msg_id, 1e6 / hz)

    def set_param(self, name: str, value: float) -> None:
        self.mav.param_set_send(1, 1, name.encode(), float(value), 9)

    def goto(self, ned: tuple[float, float, float], yaw_deg: float | None = None) -> None:
        # type_mask: position only (velocity, acceleration and yaw rate ignored), and the yaw too unless given
        self.last_yaw_deg = yaw_deg  # resent with the position while a step holds it
        mask = 0b110111111000 if yaw_deg is None else 0b100111111000
        yaw = 0.0 if yaw_deg is None else math.radians(yaw_deg)
        self.mav.set_position_target_local_ned_send(int(self.t_s * 1000), 1, 1, 1, mask,
                                                    ned[0], ned[1], ned[2], 0, 0, 0, 0, 0, 0, yaw, 0)

    def wait_sim(self, dt_s: float) -> None:
        end = self.t_s + dt_s
        while self.t_s < end:
            self.pump()
            self._status()

    def wait_until(self, pred: Any, sim_timeout_s: float, what: str) -> None:
        end = self.t_s + sim_timeout_s
        while not pred():
            self.pump()
            self._status()
            if self.t_s > end:
                raise HarnessError(f"timed out after {sim_timeout_s:.0f} s (sim) waiting for {what}; "
                                   f"last texts: {self.texts[-5:]}")

    def _status(self) -> None:
        if self.t_s < self._next_status or self.pos_ned_m is None:
            return
        self._next_status = self.t_s + 5.0
        err = ""
        if self.truth_ned_m is not None:
            err = f"  EKF3 error {float(np.linalg.norm(self.pos_ned_m[:2] - self.truth_ned_m[:2])):6.2f} m"
        p = self.pos_ned_m
        print(f"[{self.t_s:7.1f} s] status   {COPTER_MODES.get(self.mode, self.mode)!s:8s} "
              f"EKF3 N {p[0]:7.1f} E {p[1]:7.1f} D {p[2]:6.1f}{err}  flags 0x{self.ekf_flags:03x}", flush=True)

    # ---------------------------------------------------------------- the mission
    def fly(self, sc: ApScenario, with_companion: bool) -> None:
        self.pump(0.5)
        for msg_id, hz in ((32, 10), (108, 10), (193, 5), (2, 2), (33, 5)):
            self.interval(msg_id, hz)
        self.wait_until(lambda: self.t_s > 0, 60, "the autopilot's clock")
        self.wait_until(lambda: self.origin is not None or self._ask_origin(), 120, "the EKF origin")
        self.live.add(self.t_s, "origin", f"{self.origin}")
        self.command(176, 1, 4)  # MAV_CMD_DO_SET_MODE: custom mode GUIDED
        next_arm = [0.0]

        def try_arm() -> bool:
            if self.armed:
                return True
            if self.t_s >= next_arm[0]:
                next_arm[0] = self.t_s + 3.0
                if self.mode != 4:
                    self.command(176, 1, 4)
                self.command(400, 1)  # arm
            return False

        self.wait_until(try_arm, 180, "arming" + (" (the companion must be streaming)" if with_companion else ""))
        self.ch8 = 2000  # motor interlock: rotor on
        self.live.add(self.t_s, "rotor", "interlock on, run-up")
        self.wait_sim(20.0)
        self.command(22, 0, 0, 0, 0, 0, 0, sc.takeoff_alt_m)
        self.live.add(self.t_s, "takeoff", f"to {sc.takeoff_alt_m:g} m")
        self.wait_until(lambda: self.pos_ned_m is not None and -self.pos_ned_m[2] > sc.takeoff_alt_m - 1.0,
                        90, "the take-off altitude")
        self.wait_sim(3.0)
        goto: tuple[float, float, float] | None = None
        for i, step in enumerate(sc.steps):
            goto = self._step(i, step, goto)
        self.live.completed = True

    def _ask_origin(self) -> bool:
        if int(self.t_s * 2) % 4 == 0:
            self.command(512, 49)  # MAV_CMD_REQUEST_MESSAGE GPS_GLOBAL_ORIGIN
        return False

    def _step(self, i: int, step: Step, goto: tuple[float, float, float] | None) -> Any:
        for name, value in step.set_params.items():
            self.set_param(name, value)
            self.live.add(self.t_s, "set", f"{name} = {value:g}")
        if step.window == "start":
            self.live.window = [self.t_s]
        elif step.window == "end":
            self.live.window.append(self.t_s)
            self.live.window_goto_ned_m = goto
        if step.note:
            self.live.add(self.t_s, "note", step.note)
        if step.goto_ned_m is not None:
            goto = step.goto_ned_m
            self.goto(goto, step.yaw_deg)
            yaw_text = "" if step.yaw_deg is None else f" yaw {step.yaw_deg:g}"
            self.live.add(self.t_s, "goto", f"N {goto[0]:g} E {goto[1]:g} D {goto[2]:g}{yaw_text}")
        if step.until_arrived:
            target = np.array(goto)

            def arrived() -> bool:
                if self.t_s % 2.0 < 0.06:
                    self.goto(goto, step.yaw_deg)  # type: ignore[arg-type]
                return self.pos_ned_m is not None and float(np.linalg.norm(self.pos_ned_m - target)) < 1.5

            self.wait_until(arrived, 120, f"arrival at step {i}")
        end = self.t_s + step.for_s + step.hold_s
        while self.t_s < end:
            self.pump()
            self._status()
            if goto is not None and self.t_s % 2.0 < 0.06:
                self.goto(goto, self.last_yaw_deg)  # GUIDED keeps the last target; resent in case one was lost
        return goto


def ne_from_latlon(origin: tuple[float, float], lat_deg: Any, lon_deg: Any) -> tuple[Any, Any]:
    """ArduPilot's flat-earth north/east of a point from the EKF origin (Location::get_distance_NE)."""
    lat0, lon0 = origin
    n = (np.asarray(lat_deg) - lat0) * 1e7 * LOCATION_SCALING_FACTOR
    scale = np.maximum(np.cos(np.radians((np.asarray(lat_deg) + lat0) / 2.0)), 0.01)
    e = (np.asarray(lon_deg) - lon0) * 1e7 * LOCATION_SCALING_FACTOR * scale
    return n, e


# ==================================================================== the DataFlash log and the score
@dataclass
class Track:
    t_s: np.ndarray
    ned_m: np.ndarray
    sigma_m: np.ndarray | None = None


def read_flight_log(path: Path) -> dict[str, Track]:
    """truth (SIM) and companion (VISP) in ArduPilot's local frame, simulation seconds."""
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path), zero_time_base=True)
    try:
        return _read_tracks(r, path)
    finally:
        r.close()


def _read_tracks(r: Any, path: Path) -> dict[str, Track]:
    origin: tuple[float, float] | None = None
    sim: list[tuple[float, float, float, float]] = []
    visp: list[tuple[float, float, float, float, float]] = []
    while True:
        m = r.recv_match(type=["ORGN", "SIM", "VISP"])
        if m is None:
            break
        kind = m.get_type()
        t = m.TimeUS * 1e-6
        if kind == "ORGN" and int(m.Type) == 0 and origin is None:
            origin = (float(m.Lat), float(m.Lng))
        elif kind == "SIM":
            sim.append((t, float(m.Lat), float(m.Lng), float(m.Alt)))
        elif kind == "VISP":
            visp.append((t, float(m.PX), float(m.PY), float(m.PZ), float(m.PErr)))
    if origin is None or not sim:
        raise HarnessError(f"{path}: no EKF origin (ORGN) or no simulator state (SIM) in the log")
    s = np.array(sim)
    n, e = ne_from_latlon(origin, s[:, 1], s[:, 2])
    alt0 = s[0, 3]
    tracks = {"truth": Track(s[:, 0], np.column_stack([n, e, -(s[:, 3] - alt0)]))}
    if visp:
        v = np.array(visp)
        tracks["companion"] = Track(v[:, 0], v[:, 1:4], v[:, 4])
    return tracks


def horizontal_error(truth: Track, tr: Track) -> np.ndarray:
    tn = np.interp(tr.t_s, truth.t_s, truth.ned_m[:, 0])
    te = np.interp(tr.t_s, truth.t_s, truth.ned_m[:, 1])
    return np.hypot(tr.ned_m[:, 0] - tn, tr.ned_m[:, 1] - te)  # type: ignore[no-any-return]


@dataclass
class TrackScore:
    rms_m: float
    max_m: float
    end_m: float
    return_jump_m: float
    return_max_m: float
    sigma_end_m: float = math.nan
    # honesty of what was sent (the companion's track): share of the window's samples whose horizontal error
    # passed the 99 % radius of the sigma sent with them (3.03 sigma per axis, 2 dof; the sigma as the autopilot
    # took it: ArduPilot's VISP.PErr, PX4's visual-odometry variance); ~1 % when honest
    overconfident_share: float = math.nan
    # the vertical: the down error over the window less its mean over the PRE_WINDOW_S before it (GNSS good),
    # so the constant offset of the two frames' heights is not counted; what the outage adds (m)
    vert_drift_rms_m: float = math.nan
    vert_drift_max_m: float = math.nan


@dataclass
class FlightScore:
    scenario: str
    baseline: bool
    speedup: float
    completed: bool
    abort_reason: str
    window_s: list[float]
    failsafe_t_s: float | None
    failsafe_text: str
    ekf3_error_at_failsafe_m: float
    healthy_max_error_m: float  # the largest EKF3 error while EKF3 said "horizontal position good"
    ekf3_unhealthy_s: float  # time in the window EKF3 did not report a good horizontal position
    end_from_waypoint_m: float
    ekf3: TrackScore | None
    companion: TrackScore | None
    events: list[dict[str, Any]]
    # the companion's own account of its timing (its service_stop log line); None on a baseline flight
    companion_timing: dict[str, float] | None = None
    # the autopilot's estimator the ``ekf3*`` fields describe ("EKF3" on ArduPilot, "EKF2" on PX4)
    ekf_name: str = "EKF3"
    # its horizontal RMS error over the PRE_WINDOW_S before the GNSS event (GNSS healthy)
    ekf3_pre_window_rms_m: float = math.nan

    @property
    def starved(self) -> str:
        """Why this flight does not show the product (empty: it does). The simulator runs ``speedup`` times
        faster than real time and does not wait for the companion; on a loaded machine the companion then
        falls behind the wall clock, withholds its late estimates (output.max_latency_s) or misses IMU, and
        the autopilot flies without it. That is the machine, not the navigator: at speed-up 1 the same
        computer would have kept up."""
        t = self.companion_timing
        if t is None:
            return ""
        why = []
        if t.get("stale_estimate", 0) > 0:
            why.append(f"{t['stale_estimate']:.0f} estimates withheld as late")
        if t.get("imu_stream_stopped", 0) > 0:
            why.append(f"IMU stream stalled {t['imu_stream_stopped']:.0f} times")
        if t.get("latency_p99_ms", 0.0) > STARVED_P99_MS:
            why.append(f"latency p99 {t['latency_p99_ms']:.1f} ms > {STARVED_P99_MS:g} ms")
        return "; ".join(why)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, default=float)


def _track_score(truth: Track, tr: Track, w0: float, w1: float) -> TrackScore:
    err = horizontal_error(truth, tr)
    inw = (tr.t_s >= w0) & (tr.t_s <= w1)
    ret = (tr.t_s >= w1) & (tr.t_s <= w1 + RETURN_WINDOW_S)
    e_w = err[inw] if inw.any() else np.array([math.nan])
    # the jump at GNSS return: the largest step of the error between consecutive samples after the window
    # (a smooth convergence is not a jump; a reset to GPS is)
    idx = np.flatnonzero(ret)
    jump = float(np.max(np.abs(np.diff(err[max(idx[0] - 1, 0): idx[-1] + 1])))) if len(idx) > 1 else math.nan
    sig = over = math.nan
    if tr.sigma_m is not None and inw.any():
        sig = float(tr.sigma_m[inw][-1])
        s_w = tr.sigma_m[inw]
        ok = np.isfinite(s_w) & np.isfinite(err[inw]) & (s_w > 0)
        if ok.any():
            over = float(np.mean(err[inw][ok] > RADIUS_99_PER_SIGMA * s_w[ok]))
    v_rms = v_max = math.nan
    pre = (tr.t_s >= w0 - PRE_WINDOW_S) & (tr.t_s < w0)
    if pre.any() and inw.any():
        err_d = tr.ned_m[:, 2] - np.interp(tr.t_s, truth.t_s, truth.ned_m[:, 2])
        drift = err_d[inw] - float(np.mean(err_d[pre]))
        v_rms, v_max = float(np.sqrt(np.mean(drift ** 2))), float(np.max(np.abs(drift)))
    return TrackScore(rms_m=float(np.sqrt(np.mean(e_w ** 2))), max_m=float(np.max(e_w)),
                      end_m=float(e_w[-1]), return_jump_m=jump,
                      return_max_m=float(np.max(err[ret])) if ret.any() else math.nan, sigma_end_m=sig,
                      overconfident_share=over, vert_drift_rms_m=v_rms, vert_drift_max_m=v_max)


def score_flight(sc: ApScenario, live: Live, tracks: dict[str, Track], *, baseline: bool,
                 speedup: float) -> FlightScore:
    ekf = tracks.get("ekf3")
    ok = None
    if ekf is not None and live.ekf_flags:
        # EKF3's "horizontal position good" flag as the ground station saw it, held between reports
        ft = np.array([f[0] for f in live.ekf_flags])
        fv = np.array([f[1] for f in live.ekf_flags])
        k = np.searchsorted(ft, ekf.t_s, side="right") - 1
        cur = np.where(k >= 0, fv[np.clip(k, 0, None)], 0)
        ok = ((cur & EKF_POS_HORIZ_ABS) != 0) & ((cur & EKF_CONST_POS_MODE) == 0)
    return score_tracks(sc, live, tracks["truth"], ekf, tracks.get("companion"), ok, baseline=baseline,
                        speedup=speedup, ekf_name="EKF3")


def score_tracks(sc: ApScenario, live: Live, truth: Track, ekf_track: Track | None, companion: Track | None,
                 ekf_ok: np.ndarray | None, *, baseline: bool, speedup: float, ekf_name: str) -> FlightScore:
    """The score of one flight from its tracks (one clock, one frame) and, per sample of ``ekf_track``,
    whether the autopilot's EKF said its horizontal position was good (``ekf_ok``; None: never said)."""
    w = live.window if len(live.window) == 2 else [live.window[0] if live.window else 0.0, truth.t_s[-1]]
    w0, w1 = w
    ekf = _track_score(truth, ekf_track, w0, w1) if ekf_track is not None else None
    comp = _track_score(truth, companion, w0, w1) if companion is not None else None
    end_wp = math.nan
    if live.window_goto_ned_m is not None:
        n = float(np.interp(w1, truth.t_s, truth.ned_m[:, 0]))
        e = float(np.interp(w1, truth.t_s, truth.ned_m[:, 1]))
        end_wp = math.hypot(n - live.window_goto_ned_m[0], e - live.window_goto_ned_m[1])
    fs_t = live.failsafe_t_s
    fs_text = next((e.text for e in live.events if e.kind == "failsafe"), "")
    err_fs = math.nan
    healthy_max = 0.0
    unhealthy_s = 0.0
    pre_rms = math.nan
    if ekf_track is not None:
        err = horizontal_error(truth, ekf_track)
        t = ekf_track.t_s
        pre = (t >= w0 - PRE_WINDOW_S) & (t < w0)
        if pre.any():
            pre_rms = float(np.sqrt(np.mean(err[pre] ** 2)))
        if fs_t is not None:
            err_fs = float(np.interp(fs_t, t, err))
        if ekf_ok is not None:
            good = ekf_ok & (t >= w0)
            if fs_t is not None:
                good &= t < fs_t
            healthy_max = float(np.max(err[good])) if good.any() else 0.0
            inw = (t >= w0) & (t <= w1)
            if inw.sum() > 1:
                dt = np.diff(t[inw], append=t[inw][-1])
                unhealthy_s = float(np.sum(dt[~ekf_ok[inw]]))
    return FlightScore(scenario=sc.name, baseline=baseline, speedup=speedup, completed=live.completed,
                       abort_reason=live.abort_reason, window_s=[round(w0, 2), round(w1, 2)], failsafe_t_s=fs_t,
                       failsafe_text=fs_text, ekf3_error_at_failsafe_m=err_fs, healthy_max_error_m=healthy_max,
                       ekf3_unhealthy_s=unhealthy_s,
                       end_from_waypoint_m=end_wp, ekf3=ekf, companion=comp,
                       events=[asdict(e) for e in live.events], ekf_name=ekf_name, ekf3_pre_window_rms_m=pre_rms)


def check_limits(s: FlightScore, lim: Limits) -> list[str]:
    """The mission's "must" figures that this flight missed (empty: all met). The companion's own track is
    judged where it exists (it is what the vehicle flew on), EKF3's otherwise (a baseline flight)."""
    bad: list[str] = []
    if not s.completed:
        bad.append(f"mission not completed: {s.abort_reason}")
    tr = s.companion if s.companion is not None else s.ekf3
    if lim.pre_window_rms_m is not None and not s.ekf3_pre_window_rms_m <= lim.pre_window_rms_m:
        bad.append(f"{s.ekf_name} {s.ekf3_pre_window_rms_m:.2f} m RMS before the GNSS event "
                   f"> {lim.pre_window_rms_m:g} m")
    if lim.failsafe:
        if s.failsafe_t_s is None:
            bad.append("the autopilot did not fail safe")
        elif lim.failsafe_before_error_m is not None and not s.ekf3_error_at_failsafe_m <= lim.failsafe_before_error_m:
            bad.append(f"failsafe at {s.ekf3_error_at_failsafe_m:.1f} m of error > {lim.failsafe_before_error_m:g} m")
        if not s.healthy_max_error_m < lim.healthy_max_error_m:
            bad.append(f"{s.ekf_name} reported a good position at {s.healthy_max_error_m:.1f} m of error "
                       f"(>= {lim.healthy_max_error_m:g} m)")
        return bad
    if s.failsafe_t_s is not None and not lim.failsafe_ok and not (lim.failsafe_after_window_ok
                                                                   and s.failsafe_t_s > s.window_s[1]):
        bad.append(f"failsafe at {s.failsafe_t_s:.1f} s: {s.failsafe_text}")
    if s.ekf3_unhealthy_s > 1.0 and not lim.failsafe_ok:
        bad.append(f"{s.ekf_name} without a good horizontal position for {s.ekf3_unhealthy_s:.1f} s of the window")
    if tr is None:
        return [*bad, "no track to score"]
    for name, got, limit in (("RMS over the window", tr.rms_m, lim.rms_m), ("max over the window", tr.max_m, lim.max_m),
                             ("jump at GNSS return", tr.return_jump_m, lim.return_jump_m),
                             ("distance from the waypoint at window end", s.end_from_waypoint_m,
                              lim.end_from_waypoint_m)):
        if limit is not None and not got <= limit:
            bad.append(f"{name} {got:.2f} m > {limit:g} m")
    return bad


def table(s: FlightScore) -> str:
    def f(x: float | None) -> str:
        return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"

    rows = [f"{s.scenario} ({s.ekf_name + (' alone' if s.baseline else ' + companion')}, speed-up {s.speedup:g}); "
            f"window {s.window_s[0]:.1f}-{s.window_s[1]:.1f} s",
            "| track | RMS over window (m) | max (m) | at window end (m) | jump at return (m) | "
            "max in 20 s after (m) | sigma sent at end (m) | error beyond the sent 99 % radius | "
            "vertical drift RMS / max (m) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, t in ((s.ekf_name, s.ekf3), ("companion", s.companion)):
        if t is not None:
            over = "-" if not math.isfinite(t.overconfident_share) else f"{100 * t.overconfident_share:.0f} %"
            rows.append(f"| {name} | {f(t.rms_m)} | {f(t.max_m)} | {f(t.end_m)} | {f(t.return_jump_m)} | "
                        f"{f(t.return_max_m)} | {f(t.sigma_end_m)} | {over} | "
                        f"{f(t.vert_drift_rms_m)} / {f(t.vert_drift_max_m)} |")
    ekf = s.ekf_name
    fs = "none" if s.failsafe_t_s is None else (f"at {s.failsafe_t_s:.1f} s ({s.failsafe_t_s - s.window_s[0]:+.1f} s "
                                                f"into the window, {ekf} error {f(s.ekf3_error_at_failsafe_m)} m): "
                                                f"{s.failsafe_text}")
    rows.append(f"vehicle {f(s.end_from_waypoint_m)} m from the waypoint at window end; failsafe: {fs}; "
                f"largest {ekf} error while it reported a good horizontal position: {f(s.healthy_max_error_m)} m; "
                f"{s.ekf_name} without a good position for {s.ekf3_unhealthy_s:.1f} s of the window; "
                f"{s.ekf_name} {f(s.ekf3_pre_window_rms_m)} m RMS in the {PRE_WINDOW_S:g} s before it")
    if s.companion_timing is not None:
        ct = s.companion_timing
        rows.append(f"companion latency p50 / p99 / max {ct.get('latency_p50_ms', math.nan):.1f} / "
                    f"{ct.get('latency_p99_ms', math.nan):.1f} / {ct.get('latency_max_ms', math.nan):.1f} ms, "
                    f"{ct.get('stale_estimate', 0):.0f} estimates withheld as late, "
                    f"{ct.get('imu_stream_stopped', 0):.0f} IMU stalls")
        if s.starved:
            rows.append(f"NOT A VALID FLIGHT: the companion did not keep up with speed-up {s.speedup:g} "
                        f"({s.starved}); fly it slower")
    if not s.completed:
        rows.append(f"mission NOT completed: {s.abort_reason}")
    return "\n".join(rows)


def figure(path: Path, s: FlightScore, tracks: dict[str, Track]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = tracks["truth"]
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 10))
    ax0.plot(truth.ned_m[:, 1], truth.ned_m[:, 0], "k-", lw=1.2, label="truth (SIM)")
    colours = {"ekf3": "tab:orange", "ekf2": "tab:orange", "companion": "tab:blue"}
    for name in ("ekf3", "ekf2", "companion"):
        if name in tracks:
            tr = tracks[name]
            ax0.plot(tr.ned_m[:, 1], tr.ned_m[:, 0], "-", color=colours[name], lw=0.9, label=name)
            ax1.plot(tr.t_s, horizontal_error(truth, tr), color=colours[name], lw=0.9, label=f"{name} error")
            if tr.sigma_m is not None:
                ax1.plot(tr.t_s, 3 * tr.sigma_m, "--", color=colours[name], lw=0.6, label=f"{name} 3 sigma sent")
    w0, w1 = s.window_s
    ax1.axvspan(w0, w1, color="0.85", zorder=0, label="GNSS event")
    if s.failsafe_t_s is not None:
        ax1.axvline(s.failsafe_t_s, color="tab:red", lw=1.0, label="failsafe")
    ax0.set_xlabel("east (m)")
    ax0.set_ylabel("north (m)")
    ax0.axis("equal")
    ax0.legend(fontsize=8)
    ax1.set_xlabel("simulation time (s)")
    ax1.set_ylabel("horizontal error (m)")
    ax1.set_yscale("symlog", linthresh=1.0)
    ax1.legend(fontsize=8)
    for ax in (ax0, ax1):
        ax.grid(True, lw=0.3)
    fig.suptitle(f"{s.scenario}: {s.ekf_name + (' alone' if s.baseline else ' + companion')}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ==================================================================== one flight
@dataclass
class FlightResult:
    score: FlightScore
    tracks: dict[str, Track]
    work: Path


@contextlib.contextmanager
def _scratch(keep: Path | None) -> Iterator[Path]:
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        yield keep
        return
    d = Path(tempfile.mkdtemp(prefix="ap-sitl-"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def fly(sc: ApScenario, *, binary: Path, baseline: bool = False, speedup: float = 5.0,
        sets: list[str] | None = None, work: Path | None = None, instance: int | None = None) -> FlightResult:
    """Fly one mission; the scratch folder is ``work`` (kept) or a temporary one (removed)."""
    with _scratch(work) as wd:
        params = {**BOOT_PARAMS, **({} if baseline else COMPANION_PARAMS), **sc.params}
        procs = Processes(binary, wd, instance if instance is not None else free_instance(), speedup, params)
        live = Live()
        wall_limit = 60.0 + (sc.sim_timeout_s + 120.0) / max(speedup, 0.1) * 1.5
        try:
            procs.start_autopilot()
            if not baseline:
                comp_sets = [f"{k}={_toml_value(v)}" for k, v in sc.companion.items()] + list(sets or [])
                procs.start_companion(comp_sets, wd / "records")
            pilot = Pilot(procs.gcs_port, live, procs, wall_limit)
            try:
                pilot.fly(sc, with_companion=not baseline)
            except HarnessError as exc:
                live.abort_reason = str(exc)
                live.add(pilot.t_s, "abort", str(exc))
            finally:
                with contextlib.suppress(Exception):
                    pilot.m.close()
        finally:
            procs.stop()
        logs = sorted((wd / "logs").glob("*.BIN"), key=lambda p: p.stat().st_mtime)
        if not logs:
            raise HarnessError(f"the autopilot wrote no DataFlash log in {wd}/logs ({live.abort_reason})")
        tracks = read_flight_log(logs[-1])
        if live.local_ned:
            a = np.array(live.local_ned)
            tracks["ekf3"] = Track(a[:, 0], a[:, 1:4])
        s = score_flight(sc, live, tracks, baseline=baseline, speedup=speedup)
        if not baseline:
            s.companion_timing = companion_timing(wd / "companion.log")
        return FlightResult(s, tracks, wd)


def companion_timing(log: Path) -> dict[str, float]:
    """The timing figures of the companion's last ``service_stop`` line (JSON log): latency p50/p99/max in
    ms and the counters that say it fell behind. Missing figures read as 0; a log without the line (the
    companion was killed) reads as a stall so the flight is not taken as valid."""
    line: dict[str, Any] | None = None
    with contextlib.suppress(OSError):
        for raw in log.read_text(errors="replace").splitlines():
            if '"service_stop"' in raw:
                with contextlib.suppress(ValueError):
                    line = json.loads(raw)
    if line is None:
        return {"imu_stream_stopped": 1.0, "no_service_stop_line": 1.0}
    out = {k: float(line.get(k, 0)) for k in ("stale_estimate", "imu_stream_stopped", "estimates", "dropped")}
    for k in ("p50", "p99", "max"):
        out[f"latency_{k}_ms"] = float(line.get(f"latency_{k}_us", 0)) / 1000.0
    return out


def fly_keeping_up(sc: ApScenario, *, binary: Path, speedups: tuple[float, ...] = (5.0, 2.0, 1.0),
                   flier: Callable[..., FlightResult] | None = None, **kw: Any) -> tuple[FlightResult, list[str]]:
    """Fly at the first speed-up of ``speedups``; while the companion could not keep up with the simulator
    (``FlightScore.starved``), fly again at the next one. Returns the first flight that shows the product
    (or the last one tried) and a line per flight set aside. ``flier`` flies one mission (default: this
    module's ``fly``; ``sitl.px4.fly`` for PX4)."""
    notes: list[str] = []
    for i, sp in enumerate(speedups):
        res = (flier or fly)(sc, binary=binary, speedup=sp, **kw)
        why = res.score.starved
        if not why or i == len(speedups) - 1:
            return res, notes
        notes.append(f"speed-up {sp:g}: the companion did not keep up ({why}); flown again at {speedups[i + 1]:g}")
        print(notes[-1], flush=True)
        w = kw.get("work")
        if isinstance(w, Path) and w.exists():  # kept beside the next one, for whoever wants to see why
            w.rename(w.with_name(f"{w.name}.starved-{sp:g}"))
    raise AssertionError("unreachable")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


# ==================================================================== command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="ap-loss30",
                        help=f"mission name or TOML path (known: {', '.join(list_ap_scenarios())})")
    parser.add_argument("--baseline", action="store_true", help="fly without the companion: EKF3 alone")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulation speed-up (default 1: real time)")
    parser.add_argument("--sitl-bin", help="the arducopter-heli binary or its folder "
                                           "(default $ARDUPILOT_SITL, else ../shared/ardupilot-sitl)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="extra `companion run --set` override (repeatable)")
    parser.add_argument("--out", default="out/ardupilot", help="folder for the score JSON, the table and the plot "
                                                               "(default out/ardupilot)")
    parser.add_argument("--keep", action="store_true", help="keep the scratch folder (eeprom, DataFlash log, "
                                                            "companion log) under --out")
    parser.add_argument("--no-plot", action="store_true", help="no PNG")
    parser.add_argument("--instance", type=int, help="SITL instance number (default: a free one)")
    parser.add_argument("--repeat", type=int, default=1, metavar="N",
                        help="fly the mission N times (each its own eeprom and scratch folder) and print the "
                             "spread of the figures over the runs (issue 13 measures 3)")


def run(args: argparse.Namespace) -> int:
    binary = find_binary(args.sitl_bin)
    if binary is None:
        print("no ArduPilot SITL binary: pass --sitl-bin, or set ARDUPILOT_SITL to the folder holding "
              f"{BIN_NAME} (see ../shared/ardupilot-sitl/README.md for how it is built)", file=sys.stderr)
        return 2
    try:
        sc = load_ap_scenario(args.scenario)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.repeat < 1:
        print("--repeat must be at least 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = f"{sc.name}{'-baseline' if args.baseline else ''}"
    scores: list[FlightScore] = []
    rc = 0
    for k in range(args.repeat):
        stem = base if args.repeat == 1 else f"{base}-run{k + 1}"
        work = out / f"{stem}.work" if args.keep else None
        if work is not None and work.exists():
            shutil.rmtree(work)
        print(f"flying {sc.name} ({'EKF3 alone' if args.baseline else 'with the companion'}) on {binary}, "
              f"speed-up {args.speedup:g}" + (f", run {k + 1} of {args.repeat}" if args.repeat > 1 else ""),
              flush=True)
        try:
            res = fly(sc, binary=binary, baseline=args.baseline, speedup=args.speedup, sets=args.set, work=work,
                      instance=args.instance)
        except HarnessError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        text = table(res.score) + "\n" + limits_text(res.score, sc)
        print(text)
        (out / f"{stem}.score.json").write_text(res.score.to_json())
        (out / f"{stem}.table.md").write_text(text + "\n")
        if not args.no_plot:
            with contextlib.suppress(ImportError):
                print(f"plot: {figure(out / f'{stem}.png', res.score, res.tracks)}")
        print(f"score: {out / f'{stem}.score.json'}")
        if say_if_starved(res.score) or not res.score.completed:
            rc = 1
        scores.append(res.score)
    if args.repeat > 1:
        text = spread_table(scores, sc.limits)
        print(text)
        (out / f"{base}-runs.table.md").write_text(text + "\n")
    return rc


def limits_text(s: FlightScore, sc: ApScenario) -> str:
    """The mission's limits (and its CI limits, where they differ) this flight met or missed, for the table."""
    missed = check_limits(s, sc.limits)
    text = "mission limits: all met" if not missed else "mission limits missed: " + "; ".join(missed)
    if sc.ci_limits != sc.limits:
        ci = check_limits(s, sc.ci_limits)
        text += "\n" + ("CI limits: all met" if not ci else "CI limits missed: " + "; ".join(ci))
    return text


def say_if_starved(s: FlightScore) -> bool:
    """On stderr, when the companion did not keep up with the simulator: the flight does not count."""
    if s.starved:
        print(f"error: not a valid flight, the companion did not keep up with speed-up {s.speedup:g} "
              f"({s.starved}); fly it with a lower --speedup", file=sys.stderr)
    return bool(s.starved)


def spread_table(scores: list[FlightScore], lim: Limits) -> str:
    """One row per flight and the spread (min / mean / max) of the figures the issue's limits are about."""
    def f(x: float | None) -> str:
        return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"

    rows = [f"{scores[0].scenario}: {len(scores)} flights, speed-up {scores[0].speedup:g} "
            f"({'EKF3 alone' if scores[0].baseline else 'EKF3 + companion'}; the vehicle flies on "
            f"{'EKF3' if scores[0].baseline else 'the companion'}'s track, scored below)",
            "| run | RMS (m) | max (m) | end off the waypoint (m) | jump at return (m) | failsafe | "
            "p99 latency (ms) | mission limits |",
            "|---|---:|---:|---:|---:|---|---:|---|"]
    cols: list[list[float]] = [[], [], [], []]
    for i, s in enumerate(scores):
        tr = s.companion if s.companion is not None else s.ekf3
        vals = [tr.rms_m, tr.max_m, s.end_from_waypoint_m, tr.return_jump_m] if tr else [math.nan] * 4
        for c, v in zip(cols, vals, strict=True):
            c.append(v)
        fs = "none" if s.failsafe_t_s is None else f"{s.failsafe_t_s - s.window_s[0]:+.1f} s"
        lat = "-" if s.companion_timing is None else f(s.companion_timing.get("latency_p99_ms", math.nan))
        missed = check_limits(s, lim)
        verdict = "NOT VALID (starved)" if s.starved else ("met" if not missed else "missed: " + "; ".join(missed))
        rows.append(f"| {i + 1} | {' | '.join(f(v) for v in vals)} | {fs} | {lat} | {verdict} |")
    for name, fn in (("min", np.nanmin), ("mean", np.nanmean), ("max", np.nanmax)):
        with np.errstate(all="ignore"):
            stats = [float(fn(c)) if np.isfinite(c).any() else math.nan for c in (np.array(c) for c in cols)]
        rows.append(f"| {name} | {' | '.join(f(v) for v in stats)} | | | |")
    n_met = sum(1 for s in scores if not s.starved and not check_limits(s, lim))
    rows.append(f"mission limits met on {n_met} of {len(scores)} flights")
    return "\n".join(rows)


# ==================================================================== open-loop re-runs of a flown record
def rerun_record(work: Path, sets: list[str], transform: Callable[[Any], Any] | None = None) -> Track:
    """Feed the companion's record of a flight (every packet it received, at its receive times) into the
    service's core with other settings; the estimates it would have sent, on the same clock as the log,
    with the horizontal per-axis sigma sent with each (what ``RADIUS_99_PER_SIGMA`` takes).

    Open loop: the autopilot does not react to the new estimates, so this ranks estimator settings on
    the data of a real closed-loop flight; only a new flight shows what the loop does with them.
    ``transform``: see :func:`sitl.offline.rerun_record` (``sitl ap-outages`` cuts its outages with it).
    """
    from sitl.offline import offline_config
    from sitl.offline import rerun_record as rerun

    recs = sorted((work / "records").glob("companion-*.tlog"))
    if not recs:
        raise HarnessError(f"no companion record in {work / 'records'}")
    out: list[tuple[float, float, float, float, float]] = []

    def emit(dest: str, msg: Any) -> None:
        if msg.get_type() == "VISION_POSITION_ESTIMATE":
            c = msg.covariance  # upper triangle of the 6x6 pose covariance: [0] xx, [6] yy
            sig = math.sqrt(max(0.0, 0.5 * (c[0] + c[6]))) if math.isfinite(c[0]) and math.isfinite(c[6]) \
                else math.nan  # fmt: skip
            out.append((msg.usec * 1e-6, msg.x, msg.y, msg.z, sig))

    rerun(recs, offline_config(sets=sets), emit, transform=transform)
    a = np.array(out) if out else np.zeros((0, 5))
    return Track(a[:, 0], a[:, 1:4], a[:, 4])
