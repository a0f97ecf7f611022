"""Missions for the real-ArduPilot harness (``sitl ardupilot``): TOML files in ``sitl/scenarios/ardupilot``.

A mission is a take-off and a list of steps; each step may set autopilot parameters (the simulator's
GNSS faults: ``SIM_GPS1_ENABLE``, ``SIM_GPS1_JAM``, ``SIM_GPS1_GLTCH_*``, ``SIM_GPS1_VERR_*``, sensor
biases, wind), send a position target, then wait (``for_s`` seconds of simulation time, or until the
EKF says the vehicle arrived). Exactly one step opens the scored window (``window = "start"``) and a later
one closes it (``window = "end"``)::

    name = "ap-loss30"
    takeoff_alt_m = 15.0
    [params]                      # set at boot (a defaults file), both with and without the companion
    SIM_WIND_SPD = 2.0
    [companion]                   # `companion run --set` overrides for this mission
    "filter.fuse_attitude" = false
    [[steps]]
    goto_ned_m = [40.0, 0.0, -15.0]
    until = "arrived"
    hold_s = 5.0
    [[steps]]
    set = { SIM_GPS1_ENABLE = 0 }
    window = "start"
    goto_ned_m = [40.0, 40.0, -15.0]
    for_s = 30.0

Unknown keys are errors (a typo must not silently change the mission). ``yaw_deg`` (ArduPilot only) sends
the position target with a heading to hold, degrees from north in the local frame (a yaw in a hover:
``ap-loss30-yaw``); without it ArduPilot chooses (WP_YAW_BEHAVIOR: it faces the way it flies).

The PX4 harness (``sitl px4``, missions in ``sitl/scenarios/px4``) reads the same format
(``load_px4_scenario``) with one more step key, ``inject = "gps off"`` / ``"gps ok"`` (MAV_CMD_INJECT_FAILURE:
unit and type by name, all instances), and PX4 parameter names (``SIM_GPS_USED``, ``EKF2_*``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

AP_SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios" / "ardupilot"
PX4_SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios" / "px4"
# MAV_CMD_INJECT_FAILURE by name: FAILURE_UNIT and FAILURE_TYPE (MAVLink common.xml)
FAILURE_UNITS = {"gyro": 0, "accel": 1, "mag": 2, "baro": 3, "gps": 4, "optical_flow": 5, "vio": 6,
                 "distance_sensor": 7, "airspeed": 8}
FAILURE_TYPES = {"ok": 0, "off": 1, "stuck": 2, "garbage": 3, "wrong": 4, "slow": 5, "delayed": 6,
                 "intermittent": 7}


class ApScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class Step:
    set_params: dict[str, float] = field(default_factory=dict)
    goto_ned_m: tuple[float, float, float] | None = None
    for_s: float = 0.0
    until_arrived: bool = False
    hold_s: float = 0.0
    window: str = ""  # "", "start" or "end"
    note: str = ""
    inject: tuple[int, int] | None = None  # PX4 only: (FAILURE_UNIT, FAILURE_TYPE) of MAV_CMD_INJECT_FAILURE
    # ArduPilot only: the heading to hold at goto_ned_m (deg from north, the local NED frame); None = the
    # autopilot's own choice (WP_YAW_BEHAVIOR: it faces the way it flies)
    yaw_deg: float | None = None


@dataclass(frozen=True)
class Limits:
    """What the CI test asserts for this mission (the issue's "must" figures, kept beside the mission)."""

    failsafe: bool = False  # True: the autopilot must fail safe (the forced-wrong-estimator mission)
    rms_m: float | None = None
    end_from_waypoint_m: float | None = None
    return_jump_m: float | None = None
    max_m: float | None = None
    failsafe_before_error_m: float | None = None
    # with failsafe: the largest error the EKF may report as a good horizontal position before it fails safe
    healthy_max_error_m: float = 50.0
    # a failsafe after the window (at the GNSS return) is reported, not counted: an open problem ([ci] only)
    failsafe_after_window_ok: bool = False
    # a failsafe, and the EKF without a good position, anywhere are reported, not counted ([ci] only: for a
    # mission the service does not fly through yet, where CI holds what is true today)
    failsafe_ok: bool = False
    # the autopilot's EKF over the 20 s before the GNSS event (GNSS healthy): fusing our estimate must not spoil it
    pre_window_rms_m: float | None = None


@dataclass(frozen=True)
class ApScenario:
    name: str
    description: str
    takeoff_alt_m: float
    steps: tuple[Step, ...]
    params: dict[str, float]
    companion: dict[str, Any]
    limits: Limits  # the "must" figures (printed as met or missed by `sitl ardupilot`)
    ci_limits: Limits  # what the CI test asserts today ([ci]; the [limits] when absent): see the mission's note
    sim_timeout_s: float
    source: str


_AUTOPILOTS = {"ardupilot": ("ArduPilot", AP_SCENARIO_DIR), "px4": ("PX4", PX4_SCENARIO_DIR)}


def list_ap_scenarios(autopilot: str = "ardupilot") -> list[str]:
    return sorted(p.stem for p in _AUTOPILOTS[autopilot][1].glob("*.toml"))


def list_px4_scenarios() -> list[str]:
    return list_ap_scenarios("px4")


def load_ap_scenario(name_or_path: str | Path, autopilot: str = "ardupilot") -> ApScenario:
    label, folder = _AUTOPILOTS[autopilot]
    p = Path(name_or_path)
    if not p.suffix:
        p = folder / f"{name_or_path}.toml"
    if not p.exists():
        raise ApScenarioError(f"{label} mission {str(name_or_path)!r} not found "
                              f"(known: {', '.join(list_ap_scenarios(autopilot))})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ApScenarioError(f"{p}: {exc}") from exc
    return parse_ap_scenario(data, str(p), autopilot)


def load_px4_scenario(name_or_path: str | Path) -> ApScenario:
    return load_ap_scenario(name_or_path, "px4")


def _keys(d: dict[str, Any], allowed: set[str], where: str) -> None:
    bad = sorted(set(d) - allowed)
    if bad:
        raise ApScenarioError(f"{where}: unknown key(s) {', '.join(bad)} (allowed: {', '.join(sorted(allowed))})")


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ApScenarioError(f"{where}: expected a number, got {v!r}")
    return float(v)


def _params(d: Any, where: str, label: str = "ArduPilot") -> dict[str, float]:
    if not isinstance(d, dict):
        raise ApScenarioError(f"{where}: expected a table of NAME = value")
    out = {}
    for k, v in d.items():
        if not k.isupper() or len(k) > 16:
            article = "an" if label[0] in "AEIOU" else "a"
            raise ApScenarioError(f"{where}: {k!r} is not {article} {label} parameter name")
        out[k] = _num(v, f"{where}.{k}")
    return out


def _limits(lim: Any, where: str) -> Limits:
    if not isinstance(lim, dict):
        raise ApScenarioError(f"{where}: expected a table")
    lim = {k: v for k, v in lim.items() if k != "note"}
    _keys(lim, {"failsafe", "rms_m", "end_from_waypoint_m", "return_jump_m", "max_m", "failsafe_before_error_m",
                "healthy_max_error_m", "failsafe_after_window_ok", "pre_window_rms_m", "failsafe_ok"}, where)
    flags = ("failsafe", "failsafe_after_window_ok", "failsafe_ok")
    return Limits(failsafe=bool(lim.get("failsafe", False)),
                  failsafe_after_window_ok=bool(lim.get("failsafe_after_window_ok", False)),
                  failsafe_ok=bool(lim.get("failsafe_ok", False)),
                  **{k: _num(v, f"{where}.{k}") for k, v in lim.items() if k not in flags})


def _inject(v: Any, where: str) -> tuple[int, int]:
    parts = v.split() if isinstance(v, str) else []
    if len(parts) != 2 or parts[0] not in FAILURE_UNITS or parts[1] not in FAILURE_TYPES:
        raise ApScenarioError(f"{where}: expected \"UNIT TYPE\" (units: {', '.join(FAILURE_UNITS)}; types: "
                              f"{', '.join(FAILURE_TYPES)}), got {v!r}")
    return FAILURE_UNITS[parts[0]], FAILURE_TYPES[parts[1]]


def parse_ap_scenario(data: dict[str, Any], source: str = "<mission>", autopilot: str = "ardupilot") -> ApScenario:
    label = _AUTOPILOTS[autopilot][0]
    step_keys = {"set", "goto_ned_m", "for_s", "until", "hold_s", "window", "note"}
    if autopilot == "px4":
        step_keys.add("inject")
    else:
        step_keys.add("yaw_deg")
    _keys(data, {"name", "description", "takeoff_alt_m", "params", "companion", "steps", "limits", "ci",
                 "sim_timeout_s"}, source)
    steps: list[Step] = []
    for i, raw in enumerate(data.get("steps", [])):
        where = f"{source}: steps[{i}]"
        if not isinstance(raw, dict):
            raise ApScenarioError(f"{where}: expected a table")
        _keys(raw, step_keys, where)
        goto = raw.get("goto_ned_m")
        if goto is not None:
            if not isinstance(goto, list) or len(goto) != 3:
                raise ApScenarioError(f"{where}.goto_ned_m: expected [north, east, down] in metres")
            goto = tuple(_num(v, f"{where}.goto_ned_m") for v in goto)
        until = raw.get("until", "")
        if until not in ("", "arrived"):
            raise ApScenarioError(f"{where}.until: expected \"arrived\", got {until!r}")
        if until and goto is None:
            raise ApScenarioError(f"{where}: until = \"arrived\" needs goto_ned_m")
        window = raw.get("window", "")
        if window not in ("", "start", "end"):
            raise ApScenarioError(f"{where}.window: expected \"start\" or \"end\", got {window!r}")
        inject = _inject(raw["inject"], f"{where}.inject") if "inject" in raw else None
        yaw = _num(raw["yaw_deg"], f"{where}.yaw_deg") if "yaw_deg" in raw else None
        if yaw is not None and goto is None:
            raise ApScenarioError(f"{where}: yaw_deg needs goto_ned_m (the position to hold while turning)")
        steps.append(Step(set_params=_params(raw.get("set", {}), f"{where}.set", label), goto_ned_m=goto,
                          for_s=_num(raw.get("for_s", 0.0), f"{where}.for_s"), until_arrived=bool(until),
                          hold_s=_num(raw.get("hold_s", 0.0), f"{where}.hold_s"), window=window,
                          note=str(raw.get("note", "")), inject=inject, yaw_deg=yaw))
    windows = [s.window for s in steps if s.window]
    if windows != ["start", "end"]:
        raise ApScenarioError(f"{source}: exactly one step with window = \"start\" and a later one with "
                              f"window = \"end\" are needed, got {windows}")
    limits = _limits(data.get("limits", {}), f"{source}: limits")
    ci_limits = _limits(data["ci"], f"{source}: ci") if "ci" in data else limits
    comp = data.get("companion", {})
    if not isinstance(comp, dict):
        raise ApScenarioError(f"{source}: companion: expected a table of \"section.key\" = value")
    return ApScenario(
        name=str(data.get("name", Path(source).stem)), description=str(data.get("description", "")),
        takeoff_alt_m=_num(data.get("takeoff_alt_m", 15.0), f"{source}: takeoff_alt_m"), steps=tuple(steps),
        params=_params(data.get("params", {}), f"{source}: params", label), companion=dict(comp), limits=limits,
        ci_limits=ci_limits,
        sim_timeout_s=_num(data.get("sim_timeout_s", 400.0), f"{source}: sim_timeout_s"), source=source)
