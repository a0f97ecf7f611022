"""Fault injection for ``sitl replay --fault NAME[:ARGS]`` (repeatable), on the scripted autopilot's side.

Three layers, each applied where the fault happens in a real installation:

- **link** faults wrap the UDP datagram transport of :class:`sitl.replay.ScriptedAutopilot`
  (:class:`FaultyTransport`): what the autopilot sends is lost (random or in bursts), duplicated,
  reordered, delayed with jitter or has bytes corrupted; ``linkdown`` stops sending *and* drops what
  is received for a while (a cable or radio link lost and back). Online only.
- **timeline** faults transform the autopilot's message stream (:meth:`FaultPlan.apply_timeline`):
  IMU stream gaps, time stamps jumping backwards or forwards, an autopilot reboot (silence, then the
  time base restarting from zero). The play time (pacing) is unchanged; the time fields inside the
  messages (HIGHRES_IMU/GPS_RAW_INT ``time_usec``, ATTITUDE_QUATERNION/SYSTEM_TIME ``time_boot_ms``)
  carry the fault. :meth:`FaultPlan.restore_times` maps the service's estimates back onto the flight's
  time so they are scored against the same reference.
- **GNSS** faults transform ``ReplayInput.gnss`` (:meth:`FaultPlan.apply_input`) with the reference
  unchanged: a fix of zeros, a sudden position jump with good DOP (spoofing), a slow pull-off with
  good DOP, a frozen fix that keeps reporting a 3-D fix, a jamming profile on any window.

Arguments are ``:``- or ``,``-separated numbers; times are seconds from the first IMU sample.

========================  ==========================================================================
``loss:P[:BURST]``        drop a fraction P (<= 0.3) of datagrams; BURST > 1: in bursts of that mean
                          length (Gilbert-Elliott two-state channel with the same mean loss)
``dup:P``                 send a fraction P of datagrams twice
``reorder:P[:DEPTH]``     hold a fraction P of datagrams back behind the next DEPTH (default 3)
``jitter:MS``             delay every datagram by uniform 0..MS ms of sensor time (reorders too)
``corrupt:P[:NBYTES]``    flip 1..NBYTES (default 3) random bytes in a fraction P of datagrams
``linkdown:START:DUR``    the link is lost for DUR s: nothing sent, everything received dropped
``imugap:START:DUR``      no IMU (HIGHRES_IMU, ATTITUDE_QUATERNION) for DUR s (0.1-5 s)
``timejump:START:DELTA``  every time stamp from START on jumps by DELTA s (negative: backwards)
``reboot:START[:SILENT]`` the autopilot goes silent for SILENT s (default 3) and comes back with its
                          boot clock restarted from zero at START
``zeros:START:DUR``       GNSS reports lat = lon = alt = 0 with a 3-D fix and good DOP
``spoof:START:METRES``    the reported position jumps METRES north-east at START and stays off
``pulloff:START:MPS``     the reported position is pulled north-east at MPS m/s from START (good DOP)
``freeze:START:DUR``      the fix at START is repeated (3-D fix, good DOP, fresh time) for DUR s
``jam:START:DUR``         the jamming profile of ``sitl.replay_source.jam_reports`` on that window
========================  ==========================================================================
"""

from __future__ import annotations

import asyncio
import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from estimator.types import FixType, GnssGeodetic
from sitl.replay_source import ReplayInput, jam_reports

LINK_FAULTS = ("loss", "dup", "reorder", "jitter", "corrupt", "linkdown")
TIMELINE_FAULTS = ("imugap", "timejump", "reboot")
GNSS_FAULTS = ("zeros", "spoof", "pulloff", "freeze", "jam")
# name -> (minimum, maximum number of arguments)
ARITY: dict[str, tuple[int, int]] = {
    "loss": (1, 2), "dup": (1, 1), "reorder": (1, 2), "jitter": (1, 1), "corrupt": (1, 2), "linkdown": (2, 2),
    "imugap": (2, 2), "timejump": (2, 2), "reboot": (1, 2),
    "zeros": (2, 2), "spoof": (2, 2), "pulloff": (2, 2), "freeze": (2, 2), "jam": (2, 2),
}
IMU_MESSAGES = ("HIGHRES_IMU", "ATTITUDE_QUATERNION")


@dataclass(frozen=True, slots=True)
class Fault:
    name: str
    args: tuple[float, ...]

    @property
    def spec(self) -> str:
        return ":".join([self.name, *(f"{a:g}" for a in self.args)])

    @property
    def window_s(self) -> tuple[float, float] | None:
        """(start, end) in seconds from the flight start for the faults that have one."""
        if self.name in ("linkdown", "imugap", "zeros", "freeze", "jam"):
            return self.args[0], self.args[0] + self.args[1]
        if self.name in ("timejump", "spoof", "pulloff"):
            return self.args[0], math.inf
        if self.name == "reboot":
            return self.args[0], self.args[0] + (self.args[1] if len(self.args) > 1 else 3.0)
        return None


def parse_fault(text: str) -> Fault:
    """``NAME[:ARGS]`` -> :class:`Fault` (ValueError with the reason when it does not fit)."""
    parts = [p for p in text.replace(",", ":").split(":") if p != ""]
    if not parts or parts[0] not in ARITY:
        raise ValueError(f"--fault {text!r}: unknown fault; expected one of {', '.join(ARITY)}")
    name = parts[0]
    try:
        args = tuple(float(p) for p in parts[1:])
    except ValueError as exc:
        raise ValueError(f"--fault {text!r}: arguments must be numbers") from exc
    lo, hi = ARITY[name]
    if not lo <= len(args) <= hi:
        raise ValueError(f"--fault {text!r}: {name} takes {lo}{'' if lo == hi else f'-{hi}'} argument(s)")
    if not all(math.isfinite(a) for a in args):
        raise ValueError(f"--fault {text!r}: arguments must be finite")
    if name in ("loss", "dup", "reorder", "corrupt") and not 0.0 <= args[0] <= 1.0:
        raise ValueError(f"--fault {text!r}: the fraction must be in [0, 1]")
    if name == "loss" and args[0] > 0.3:
        raise ValueError(f"--fault {text!r}: packet loss is modelled up to 30 %")
    if name in ("linkdown", "imugap", "zeros", "freeze", "jam") and (args[0] < 0 or args[1] <= 0):
        raise ValueError(f"--fault {text!r}: needs START >= 0 and DURATION > 0")
    if name in ("jitter",) and args[0] < 0:
        raise ValueError(f"--fault {text!r}: the jitter must be >= 0 ms")
    if len(args) > 1 and name in ("loss", "reorder", "corrupt") and args[1] < 1:
        raise ValueError(f"--fault {text!r}: the second argument must be >= 1")
    return Fault(name, args)


# ============================================================================ GNSS faults
_M_PER_DEG = 111_320.0


def _offset(g: GnssGeodetic, north_m: float, east_m: float) -> GnssGeodetic:
    dlat = north_m / _M_PER_DEG
    dlon = east_m / (_M_PER_DEG * max(math.cos(math.radians(g.lat_deg)), 0.01))
    return replace(g, lat_deg=g.lat_deg + dlat, lon_deg=g.lon_deg + dlon)


def _good_quality(g: GnssGeodetic) -> GnssGeodetic:
    """The report with the quality figures of a healthy RTK-class solution."""
    return replace(g, fix_type=max(FixType(int(g.fix_type)), FixType.FIX_3D), hdop=0.8, vdop=1.2,
                   h_acc_m=0.05 if not math.isfinite(g.h_acc_m) else min(g.h_acc_m, 0.5),
                   v_acc_m=0.1 if not math.isfinite(g.v_acc_m) else min(g.v_acc_m, 0.8),
                   vel_acc_mps=0.1 if not math.isfinite(g.vel_acc_mps) else min(g.vel_acc_mps, 0.3),
                   num_sats=max(g.num_sats, 14))


def gnss_fault(gnss: list[GnssGeodetic], f: Fault, t0_us: int, seed: int = 0) -> list[GnssGeodetic]:
    """One GNSS fault applied to the receiver's reports (the reference is not touched)."""
    start = t0_us + int(f.args[0] * 1e6)
    if f.name == "jam":
        end = start + int(f.args[1] * 1e6)
        return jam_reports(gnss, [(start, end)], seed=seed)
    out: list[GnssGeodetic] = []
    frozen: GnssGeodetic | None = None
    bearing = math.radians(45.0)
    for g in gnss:
        t = g.t_us
        if t < start:
            out.append(g)
            continue
        if f.name == "zeros":
            if t < start + int(f.args[1] * 1e6):
                g = _good_quality(replace(g, lat_deg=0.0, lon_deg=0.0, alt_m=0.0, vel_ned_mps=np.zeros(3)))
        elif f.name == "spoof":
            g = _good_quality(_offset(g, f.args[1] * math.cos(bearing), f.args[1] * math.sin(bearing)))
        elif f.name == "pulloff":
            d = f.args[1] * (t - start) / 1e6
            g = _good_quality(_offset(g, d * math.cos(bearing), d * math.sin(bearing)))
        elif f.name == "freeze" and t < start + int(f.args[1] * 1e6):
            frozen = frozen or g
            g = _good_quality(replace(frozen, t_us=t))
        out.append(g)
    return out


# ============================================================================ timeline faults
_TIME_FIELDS = {"HIGHRES_IMU": ("time_usec", 1), "GPS_RAW_INT": ("time_usec", 1),
                "ATTITUDE_QUATERNION": ("time_boot_ms", 1000), "SYSTEM_TIME": ("time_boot_ms", 1000)}


@dataclass(frozen=True, slots=True)
class Segment:
    """Play times [start_us, end_us) are sent with time stamps t + delta_us."""

    start_us: int
    end_us: int
    delta_us: int


def _retime(msg: Any, delta_us: int) -> Any:
    kind = msg.get_type()
    spec = _TIME_FIELDS.get(kind)
    if spec is None or delta_us == 0:
        return msg
    name, unit_us = spec
    m = _copy_message(msg)
    v = int(getattr(m, name)) * unit_us + delta_us
    setattr(m, name, max(0, v) // unit_us)
    return m


def _copy_message(msg: Any) -> Any:
    return copy.copy(msg)


@dataclass(slots=True)
class LinkStats:
    sent: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    corrupted: int = 0
    down_dropped_tx: int = 0
    down_dropped_rx: int = 0


class FaultyTransport:
    """A datagram transport that applies the link faults to what the scripted autopilot sends."""

    def __init__(self, inner: Any, faults: list[Fault], *, now_us: Callable[[], int], t0_us: int,
                 speed: float = 1.0, seed: int = 0) -> None:
        self.inner = inner
        self.faults = faults
        self.now_us = now_us
        self.t0_us = t0_us
        self.speed = speed
        self.rng = np.random.default_rng(seed)
        self.stats = LinkStats()
        self._held: list[list[Any]] = []  # [datagram, datagrams still to pass before it goes]
        self._burst_bad = False
        self._loop: asyncio.AbstractEventLoop | None = None
        with_loop = any(f.name == "jitter" for f in faults)
        if with_loop:
            self._loop = asyncio.get_running_loop()

    def _arg(self, name: str) -> tuple[float, ...] | None:
        return next((f.args for f in self.faults if f.name == name), None)

    def link_down(self) -> bool:
        t_s = (self.now_us() - self.t0_us) / 1e6
        return any(f.name == "linkdown" and f.args[0] <= t_s < f.args[0] + f.args[1] for f in self.faults)

    def rx_allowed(self, data: bytes) -> bool:
        """For ScriptedAutopilot.rx_filter: what the service sends is lost while the link is down."""
        if self.link_down():
            self.stats.down_dropped_rx += 1
            return False
        return True

    def is_closing(self) -> bool:
        return bool(self.inner.is_closing())

    def close(self) -> None:
        for item in self._held:
            self._out(item[0])
        self._held.clear()
        self.inner.close()

    def _lost(self) -> bool:
        a = self._arg("loss")
        if a is None or a[0] <= 0:
            return False
        p = a[0]
        burst = a[1] if len(a) > 1 else 1.0
        if burst <= 1.0:
            return bool(self.rng.random() < p)
        # Gilbert-Elliott: bad state loses everything, mean bad run = burst, stationary loss = p
        p_exit = 1.0 / burst
        p_enter = p * p_exit / max(1e-9, 1.0 - p)
        if self._burst_bad:
            self._burst_bad = bool(self.rng.random() >= p_exit)
        else:
            self._burst_bad = bool(self.rng.random() < p_enter)
        return self._burst_bad

    def _corrupt(self, data: bytes) -> bytes:
        a = self._arg("corrupt")
        if a is None or self.rng.random() >= a[0] or not data:
            return data
        n_max = int(a[1]) if len(a) > 1 else 3
        buf = bytearray(data)
        for _ in range(int(self.rng.integers(1, n_max + 1))):
            i = int(self.rng.integers(0, len(buf)))
            buf[i] ^= int(self.rng.integers(1, 256))
        self.stats.corrupted += 1
        return bytes(buf)

    def _out(self, data: bytes) -> None:
        if self.inner.is_closing():
            return
        a = self._arg("jitter")
        if a is not None and a[0] > 0 and self._loop is not None:
            delay_s = float(self.rng.uniform(0.0, a[0])) / 1e3 / self.speed
            self.stats.delayed += 1
            self._loop.call_later(delay_s, self._send_now, data)
            return
        self._send_now(data)

    def _send_now(self, data: bytes) -> None:
        if not self.inner.is_closing():
            self.inner.sendto(data)
            self.stats.sent += 1

    def sendto(self, data: bytes, addr: Any = None) -> None:
        if self.link_down():
            self.stats.down_dropped_tx += 1
            return
        # datagrams held back for reordering go out after DEPTH later ones
        release = []
        for item in self._held:
            item[1] -= 1
            if item[1] <= 0:
                release.append(item)
        if self._lost():
            self.stats.dropped += 1
        else:
            data = self._corrupt(bytes(data))
            r = self._arg("reorder")
            if r is not None and self.rng.random() < r[0]:
                self._held.append([data, int(r[1]) if len(r) > 1 else 3])
                self.stats.reordered += 1
            else:
                self._out(data)
                d = self._arg("dup")
                if d is not None and self.rng.random() < d[0]:
                    self._out(data)
                    self.stats.duplicated += 1
        for item in release:
            self._held.remove(item)
            self._out(item[0])


# ============================================================================ the plan
@dataclass(slots=True)
class FaultPlan:
    faults: list[Fault]
    seed: int = 0
    t0_us: int = 0
    segments: list[Segment] = field(default_factory=list)
    transport: FaultyTransport | None = None

    @classmethod
    def parse(cls, specs: list[str], seed: int = 0) -> FaultPlan:
        return cls([parse_fault(s) for s in specs], seed=seed)

    @property
    def link_faults(self) -> list[Fault]:
        return [f for f in self.faults if f.name in LINK_FAULTS]

    @property
    def needs_transport(self) -> bool:
        return bool(self.link_faults)

    def __bool__(self) -> bool:
        return bool(self.faults)

    # -- GNSS -----------------------------------------------------------------------------
    def apply_input(self, inp: ReplayInput) -> ReplayInput:
        """The input with the GNSS faults applied to what the receiver reports (reference unchanged)."""
        self.t0_us = inp.span_us[0]
        gnss = list(inp.gnss)
        for i, f in enumerate(self.faults):
            if f.name in GNSS_FAULTS:
                gnss = gnss_fault(gnss, f, self.t0_us, seed=self.seed + i)
        if gnss == inp.gnss:
            return inp
        from sitl.replay_source import _gnss_as_ned

        return replace(inp, gnss=gnss, gnss_input_ned_m=_gnss_as_ned(inp.origin, gnss, inp.convention))

    # -- timeline ---------------------------------------------------------------------------
    def apply_timeline(self, timeline: list[tuple[int, Any]], t0_us: int | None = None) -> list[tuple[int, Any]]:
        """The autopilot's stream with IMU gaps, time jumps and reboots (play times kept).

        ``t0_us``: the flight's first IMU time, from which fault times count (default: the first message).
        """
        if not timeline:
            return timeline
        t0 = t0_us if t0_us is not None else (self.t0_us or timeline[0][0])
        self.t0_us = t0
        end = timeline[-1][0] + 1
        # piecewise time offsets, in play order
        cuts: list[tuple[int, str, float]] = []
        drops: list[tuple[int, int, tuple[str, ...] | None]] = []
        for f in self.faults:
            s = t0 + int(f.args[0] * 1e6) if f.name in TIMELINE_FAULTS else 0
            if f.name == "imugap":
                drops.append((s, s + int(f.args[1] * 1e6), IMU_MESSAGES))
            elif f.name == "timejump":
                cuts.append((s, "jump", f.args[1]))
            elif f.name == "reboot":
                silent_us = int((f.args[1] if len(f.args) > 1 else 3.0) * 1e6)
                drops.append((s, s + silent_us, None))
                cuts.append((s, "reboot", 0.0))
        cuts.sort()
        segs: list[Segment] = []
        start, delta = timeline[0][0], 0
        for s, kind, v in cuts:
            segs.append(Segment(start, s, delta))
            delta = delta + int(v * 1e6) if kind == "jump" else -(s - 0)  # reboot: boot clock from zero at s
            start = s
        segs.append(Segment(start, end, delta))
        self.segments = [sg for sg in segs if sg.end_us > sg.start_us]
        out: list[tuple[int, Any]] = []
        k = 0
        for t, msg in timeline:
            if any(a <= t < b and (kinds is None or msg.get_type() in kinds) for a, b, kinds in drops):
                continue
            while k + 1 < len(self.segments) and t >= self.segments[k].end_us:
                k += 1
            out.append((t, _retime(msg, self.segments[k].delta_us)))
        return out

    def restore_times(self, t_us: np.ndarray) -> np.ndarray:
        """Estimate time stamps (service's view, arrival order) -> flight time; -1 where none fits."""
        if len(self.segments) <= 1 and not (self.segments and self.segments[0].delta_us):
            return np.asarray(t_us, dtype=np.int64)
        tol = 200_000
        out = np.full(len(t_us), -1, dtype=np.int64)
        k, prev = 0, -(1 << 62)
        for i, t in enumerate(np.asarray(t_us, dtype=np.int64).tolist()):
            for j in range(k, len(self.segments)):
                sg = self.segments[j]
                tp = t - sg.delta_us
                if sg.start_us - tol <= tp < sg.end_us + tol and tp >= prev - tol:
                    out[i], k, prev = tp, j, tp
                    break
        return out

    # -- link ---------------------------------------------------------------------------------
    def wrap(self, inner: Any, proto: Any, *, speed: float = 1.0) -> Any:
        """Wrap the autopilot's transport with the link faults (returns ``inner`` when there are none)."""
        if not self.needs_transport:
            return inner
        self.t0_us = self.t0_us or proto.inp.span_us[0]
        self.transport = FaultyTransport(inner, self.link_faults, now_us=lambda: int(proto.now_us),
                                         t0_us=self.t0_us, speed=speed, seed=self.seed)
        proto.rx_filter = self.transport.rx_allowed
        return self.transport

    def describe(self) -> str:
        return ", ".join(f.spec for f in self.faults) or "none"
