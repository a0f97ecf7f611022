"""Scenario files: a flight, its sensors and its GNSS outages, read from TOML and validated.

A scenario is found by name in ``sitl/scenarios/NAME.toml`` or by path. Every table accepts only
the keys listed in the dataclasses below (an unknown key is an error, so a misspelt parameter never
silently falls back to its default); sensor tables start from a class preset (``class = "mti"``,
``"rt2"``, ``"autopilot"``) whose values the other keys override. Errors are :class:`ScenarioError`
with the file, the key, the value and what was expected.

Layout (all times in seconds from the flight start, angles in degrees at this edge only)::

    name = "cruise-jam15"          # must match the file name when loaded by name
    description = "..."
    seed = 1                       # default seed of the sensor noise (simulate(seed=...) overrides)
    start_time_s = 10.0            # t_us of the first sample = start_time_s * 1e6 (autopilot boot time)
    [origin]   lat_deg, lon_deg, alt_m (MSL)
    [vehicle]  start_ned_m = [0, 0, -30], heading_deg, lever_arm_body_m (GNSS antenna from the IMU,
               body FRD), wander_m (hover/pilot wander amplitude), wander_yaw_deg, wander_seed,
               max_tilt_deg
    [[segments]] kind = "hover" | "straight" | "turn"; duration_s; speed_mps; climb_mps (up positive);
               turn_rate_dps or heading_change_deg (turn); yaw_rate_dps (hover); ramp_s
    [imu]      class, rate_hz, noise/bias/quantisation/range per sensor (see ImuConfig)
    [imu.vibration]  rotor and engine harmonics, rpm jitter, isolator (see VibrationConfig)
    [ahrs]     rate_hz and error model (see AhrsConfig)
    [gnss]     class, rate_hz, error model and reported quality (see GnssConfig)
    [baro]     enabled, rate_hz and the error model of the autopilot's barometer (see BaroConfig)
    [[outages]] start_s, duration_s, profile = "repeat" | "silence" | "zeros", degrade_s, dop_peak,
               recovery_s, jump_m, jump_tau_s, repeat_fix_type
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

SEGMENT_KINDS = ("hover", "straight", "turn")
OUTAGE_PROFILES = ("repeat", "silence", "zeros")


class ScenarioError(ValueError):
    """A scenario file is missing, malformed or physically impossible; the message says where."""


# ---- configuration records ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Origin:
    lat_deg: float = 22.3193
    lon_deg: float = 114.1694
    alt_m: float = 60.0


@dataclass(frozen=True, slots=True)
class Vehicle:
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, -30.0)
    heading_deg: float = 0.0
    lever_arm_body_m: tuple[float, float, float] = (0.0, 0.0, -0.35)
    wander_m: float = 0.0
    wander_yaw_deg: float = 0.0
    wander_seed: int = 7
    max_tilt_deg: float = 40.0


@dataclass(frozen=True, slots=True)
class Segment:
    kind: str
    duration_s: float
    speed_mps: float | None = None  # straight/turn: target ground speed (None keeps the previous)
    climb_mps: float = 0.0  # vertical speed, up positive
    turn_rate_dps: float | None = None  # turn: course rate (positive = clockwise seen from above)
    heading_change_deg: float | None = None  # turn: alternative to turn_rate_dps
    yaw_rate_dps: float = 0.0  # hover: pirouette rate
    ramp_s: float | None = None  # length of the smooth transition at the segment start


@dataclass(frozen=True, slots=True)
class VibrationConfig:
    """Two-stroke engine and rotor vibration at the IMU, before the isolators.

    Harmonic amplitudes are per axis (x, y, z) in m/s^2 (accelerometer) and rad/s (gyro). The
    engine is geared to the rotor (``engine_ratio``), so one rpm jitter process drives all lines.
    """

    enabled: bool = True
    rotor_rpm: float = 1550.0
    rotor_1rev_acc_mps2: tuple[float, float, float] = (0.35, 0.35, 0.6)
    rotor_2rev_acc_mps2: tuple[float, float, float] = (0.6, 0.6, 1.5)
    tail_ratio: float = 4.6
    tail_acc_mps2: tuple[float, float, float] = (0.4, 1.2, 0.4)
    engine_ratio: float = 8.6
    engine_1x_acc_mps2: tuple[float, float, float] = (12.0, 12.0, 20.0)
    engine_2x_acc_mps2: tuple[float, float, float] = (6.0, 6.0, 10.0)
    rotor_1rev_gyro_radps: tuple[float, float, float] = (0.008, 0.008, 0.004)
    rotor_2rev_gyro_radps: tuple[float, float, float] = (0.012, 0.012, 0.004)
    tail_gyro_radps: tuple[float, float, float] = (0.004, 0.004, 0.01)
    engine_1x_gyro_radps: tuple[float, float, float] = (0.3, 0.3, 0.2)
    engine_2x_gyro_radps: tuple[float, float, float] = (0.15, 0.15, 0.1)
    rpm_jitter_frac: float = 0.01  # 1-sigma relative rpm variation (first-order Gauss-Markov)
    rpm_jitter_tau_s: float = 2.0
    broadband_acc_mps2_rthz: float = 0.05  # airframe random vibration density before the isolators
    broadband_gyro_radps_rthz: float = 0.002
    broadband_highpass_hz: float = 8.0  # vibration is bounded motion: no content near DC (2nd-order high-pass)
    isolator_fn_hz: float = 18.0  # wire-rope isolators as a 2nd-order low-pass
    isolator_zeta: float = 0.2
    internal_rate_hz: float = 2000.0  # rate at which the broadband part is generated and filtered


@dataclass(frozen=True, slots=True)
class ImuConfig:
    """Accelerometer and gyro error model (per axis, independent). Noise densities are root-PSDs."""

    cls: str = "mti"
    rate_hz: float = 100.0
    acc_noise_density_mps2_rthz: float = 0.002  # velocity random walk, m/s^2/sqrt(Hz)
    acc_turn_on_bias_mps2: float = 0.02  # 1-sigma constant bias per power-up
    acc_bias_rw_mps2_rts: float = 2.0e-4  # rate random walk, m/s^2/sqrt(s)
    acc_bias_instability_mps2: float = 0.002  # 1-sigma of a first-order Gauss-Markov bias
    acc_bias_tau_s: float = 60.0
    acc_quant_mps2: float = 0.0015  # output resolution (LSB)
    acc_range_mps2: float = 50.0  # saturation
    gyro_noise_density_radps_rthz: float = 8.7e-4  # angle random walk (0.05 deg/s/sqrt(Hz))
    gyro_turn_on_bias_radps: float = 0.003
    gyro_bias_rw_radps_rts: float = 1.0e-5
    gyro_bias_instability_radps: float = 1.0e-4  # about 20 deg/h
    gyro_bias_tau_s: float = 100.0
    gyro_quant_radps: float = 1.0e-4
    gyro_range_radps: float = 5.24  # 300 deg/s
    vibration: VibrationConfig = field(default_factory=VibrationConfig)


@dataclass(frozen=True, slots=True)
class AhrsConfig:
    """The IMU's orientation output: its own accelerometer-bias tilt, constant, slowly varying
    (Gauss-Markov), white and dynamic errors (see ``sitl.imu_model``)."""

    rate_hz: float = 0.0  # 0 = the IMU rate
    roll_pitch_const_deg: float = 0.4  # calibration/alignment of the AHRS frame (per power-up)
    roll_pitch_gm_deg: float = 0.05  # what varies apart from the accelerometer-bias tilt (temperature)
    roll_pitch_tau_s: float = 60.0
    level_tau_s: float = 5.0  # time constant with which the AHRS levels to its accelerometer (bias tilt)
    roll_pitch_white_deg: float = 0.05
    heading_const_deg: float = 0.6
    heading_gm_deg: float = 0.5
    heading_tau_s: float = 120.0
    heading_white_deg: float = 0.1
    dynamic_gain: float = 0.03  # fraction of the manoeuvre tilt the AHRS wrongly takes as level
    dynamic_tau_s: float = 10.0


@dataclass(frozen=True, slots=True)
class GnssConfig:
    """Receiver error model and the quality figures it reports (1-sigma values)."""

    cls: str = "rt2"
    rate_hz: float = 20.0
    latency_s: float = 0.0  # reports stamped this long after the solution time (age_s)
    pos_gm_h_m: float = 0.008  # correlated (Gauss-Markov) position error
    pos_gm_v_m: float = 0.015
    pos_tau_s: float = 60.0
    pos_white_h_m: float = 0.005
    pos_white_v_m: float = 0.01
    vel_white_h_mps: float = 0.02
    vel_white_v_mps: float = 0.03
    hdop: float = 0.8
    vdop: float = 1.3
    dop_wobble_frac: float = 0.08  # slow variation of DOP with the satellite geometry
    num_sats: int = 15
    fix_type: int = 6  # MAVLink GPS_FIX_TYPE when healthy (6 RTK fixed, 3 3D fix)
    acc_scale: float = 1.2  # reported h_acc/v_acc/vel_acc relative to the true 1-sigma


@dataclass(frozen=True, slots=True)
class BaroConfig:
    """The autopilot's barometer as ISA pressure altitude (m, up); the model is ``sitl.baro_model``."""

    enabled: bool = True
    rate_hz: float = 20.0  # SCALED_PRESSURE as ArduPilot streams it (SRn_RAW_SENS, 5-20 Hz)
    noise_m: float = 0.3  # white noise, 1-sigma per sample (an MS5611 in a helicopter's downwash)
    bias_rw_m_rts: float = 0.02  # random walk of the bias (weather, temperature), m/sqrt(s)
    offset_sigma_m: float = 5.0  # 1-sigma of the constant offset to the true height, drawn per seed
    # static-port error: the altitude reads high by this x horizontal speed^2 (m per (m/s)^2; 1 m at 10 m/s)
    speed_coef_m_per_mps_sq: float = 0.01


@dataclass(frozen=True, slots=True)
class Outage:
    start_s: float
    duration_s: float
    profile: str = "repeat"
    degrade_s: float = 3.0  # DOP rising and noise growing before the loss
    dop_peak: float = 6.0  # HDOP reached at the loss
    recovery_s: float = 5.0  # DOP falling back after the outage
    jump_m: float = 0.0  # horizontal position offset of the first fix after the outage
    jump_tau_s: float = 5.0  # how fast that offset decays
    repeat_fix_type: int = 1  # fix type of the frozen reports of the "repeat" profile

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    description: str
    seed: int
    start_time_s: float
    origin: Origin
    vehicle: Vehicle
    segments: tuple[Segment, ...]
    imu: ImuConfig
    ahrs: AhrsConfig
    gnss: GnssConfig
    outages: tuple[Outage, ...]
    baro: BaroConfig = field(default_factory=BaroConfig)
    source: str = ""

    @property
    def duration_s(self) -> float:
        return float(sum(s.duration_s for s in self.segments))

    @property
    def ahrs_rate_hz(self) -> float:
        return self.ahrs.rate_hz if self.ahrs.rate_hz > 0 else self.imu.rate_hz


# ---- sensor class presets ----------------------------------------------------------------------------

IMU_CLASSES: dict[str, dict[str, Any]] = {
    # Xsens MTi (the paper's unit): 100 Hz, MEMS-grade noise and biases (defaults of ImuConfig)
    "mti": {},
    # an autopilot's own MEMS IMU as streamed over MAVLink (noisier, coarser, ArduPilot-style 50 Hz)
    "autopilot": {
        "rate_hz": 50.0,
        "acc_noise_density_mps2_rthz": 0.003,
        "acc_turn_on_bias_mps2": 0.05,
        "acc_bias_instability_mps2": 0.004,
        "acc_quant_mps2": 0.0024,
        "acc_range_mps2": 156.0,
        "gyro_noise_density_radps_rthz": 1.2e-3,
        "gyro_turn_on_bias_radps": 0.005,
        "gyro_bias_instability_radps": 2.0e-4,
        "gyro_quant_radps": 1.1e-3,
        "gyro_range_radps": 34.9,
    },
    # a tactical-grade reference, for checks that want small errors
    "tactical": {
        "acc_noise_density_mps2_rthz": 3.0e-4,
        "acc_turn_on_bias_mps2": 0.002,
        "acc_bias_rw_mps2_rts": 1.0e-5,
        "acc_bias_instability_mps2": 2.0e-4,
        "acc_quant_mps2": 1.0e-4,
        "gyro_noise_density_radps_rthz": 5.0e-5,
        "gyro_turn_on_bias_radps": 5.0e-5,
        "gyro_bias_rw_radps_rts": 5.0e-7,
        "gyro_bias_instability_radps": 5.0e-6,
        "gyro_quant_radps": 1.0e-5,
    },
}

GNSS_CLASSES: dict[str, dict[str, Any]] = {
    # NovAtel RT2-class RTK receiver (the paper's): cm-level, 20 Hz
    "rt2": {},
    # an autopilot's u-blox class receiver: metre-level correlated error, 5-10 Hz
    "autopilot": {
        "rate_hz": 5.0,
        "pos_gm_h_m": 0.8,
        "pos_gm_v_m": 1.5,
        "pos_tau_s": 120.0,
        "pos_white_h_m": 0.15,
        "pos_white_v_m": 0.3,
        "vel_white_h_mps": 0.08,
        "vel_white_v_mps": 0.12,
        "hdop": 0.9,
        "vdop": 1.4,
        "num_sats": 12,
        "fix_type": 3,
        "acc_scale": 1.5,
    },
}


# ---- loading and validation ----------------------------------------------------------------------------


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``sitl/scenarios``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario by name (``sitl/scenarios/NAME.toml``) or by file path."""
    p = Path(name_or_path)
    by_name = False
    if not (p.suffix == ".toml" or p.exists() or len(p.parts) > 1):
        p = SCENARIO_DIR / f"{name_or_path}.toml"
        by_name = True
    if not p.is_file():
        known = ", ".join(list_scenarios())
        raise ScenarioError(f"scenario {str(name_or_path)!r} not found (known scenarios: {known})")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc
    sc = parse_scenario(data, source=str(p))
    if by_name and sc.name != p.stem:
        raise ScenarioError(f"{p}: name: expected {p.stem!r} (the file name), got {sc.name!r}")
    return sc


class _Reader:
    """Typed access to one TOML table that records which keys were used."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(f"{where}: expected a table, got {_show(data)}")
        self.data = data
        self.where = where

    def fail(self, key: str, value: Any, expected: str) -> ScenarioError:
        return ScenarioError(f"{self.where}: {key}: expected {expected}, got {_show(value)}")

    def check_keys(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise ScenarioError(
                f"{self.where}: unknown key {unknown[0]!r} (allowed keys: {', '.join(sorted(allowed))})"
            )

    def number(self, key: str, default: float | None, *, min_value: float | None = None,
               positive: bool = False, max_value: float | None = None) -> float:
        if key not in self.data:
            if default is None:
                raise ScenarioError(f"{self.where}: {key}: required key is missing")
            return default
        v = self.data[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise self.fail(key, v, "a finite number")
        fv = float(v)
        if positive and fv <= 0.0:
            raise self.fail(key, v, "a number > 0")
        if min_value is not None and fv < min_value:
            raise self.fail(key, v, f"a number >= {min_value:g}")
        if max_value is not None and fv > max_value:
            raise self.fail(key, v, f"a number <= {max_value:g}")
        return fv

    def opt_number(self, key: str, **kw: Any) -> float | None:
        return self.number(key, None, **kw) if key in self.data else None

    def integer(self, key: str, default: int, *, min_value: int | None = None) -> int:
        if key not in self.data:
            return default
        v = self.data[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, v, "an integer")
        if min_value is not None and v < min_value:
            raise self.fail(key, v, f"an integer >= {min_value}")
        return int(v)

    def string(self, key: str, default: str | None, choices: tuple[str, ...] | None = None) -> str:
        if key not in self.data:
            if default is None:
                raise ScenarioError(f"{self.where}: {key}: required key is missing")
            return default
        v = self.data[key]
        if not isinstance(v, str):
            raise self.fail(key, v, "a string")
        if choices is not None and v not in choices:
            raise self.fail(key, v, "one of " + ", ".join(repr(c) for c in choices))
        return v

    def boolean(self, key: str, default: bool) -> bool:
        if key not in self.data:
            return default
        v = self.data[key]
        if not isinstance(v, bool):
            raise self.fail(key, v, "true or false")
        return v

    def vec3(self, key: str, default: tuple[float, float, float], *, min_value: float | None = None
             ) -> tuple[float, float, float]:
        if key not in self.data:
            return default
        v = self.data[key]
        ok = isinstance(v, list) and len(v) == 3 and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(float(x)) for x in v
        )
        if not ok:
            raise self.fail(key, v, "a list of 3 finite numbers")
        if min_value is not None and any(float(x) < min_value for x in v):
            raise self.fail(key, v, f"3 numbers >= {min_value:g}")
        return (float(v[0]), float(v[1]), float(v[2]))


def _show(v: Any) -> str:
    text = repr(v)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({type(v).__name__})"


def _read_record(cls: type, r: _Reader, base: Any, *, nonneg: bool = True,
                 positive: tuple[str, ...] = (), skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """Read every field of dataclass ``cls`` present in ``r`` with the type of ``base``'s value."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = getattr(base, f.name)
        if isinstance(default, bool):
            out[f.name] = r.boolean(f.name, default)
        elif isinstance(default, int):
            out[f.name] = r.integer(f.name, default, min_value=0 if nonneg else None)
        elif isinstance(default, float):
            out[f.name] = r.number(f.name, default, min_value=0.0 if nonneg else None,
                                   positive=f.name in positive)
        elif isinstance(default, tuple):
            out[f.name] = r.vec3(f.name, default, min_value=0.0 if nonneg else None)
        elif isinstance(default, str):
            out[f.name] = r.string(f.name, default)
    return out


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document and build the :class:`Scenario`."""
    top = _Reader(data, source)
    top.check_keys({"name", "description", "seed", "start_time_s", "origin", "vehicle", "segments",
                    "imu", "ahrs", "gnss", "baro", "outages"})
    name = top.string("name", None)
    description = top.string("description", "")
    seed = top.integer("seed", 0, min_value=0)
    start_time_s = top.number("start_time_s", 10.0, min_value=0.0)

    ro = _Reader(data.get("origin", {}), f"{source}: [origin]")
    ro.check_keys({"lat_deg", "lon_deg", "alt_m"})
    origin = Origin(
        lat_deg=ro.number("lat_deg", None, min_value=-89.0, max_value=89.0),
        lon_deg=ro.number("lon_deg", None, min_value=-180.0, max_value=180.0),
        alt_m=ro.number("alt_m", 0.0, min_value=-500.0, max_value=9000.0),
    )

    rv = _Reader(data.get("vehicle", {}), f"{source}: [vehicle]")
    rv.check_keys({f.name for f in dataclasses.fields(Vehicle)})
    vdef = Vehicle()
    vehicle = Vehicle(
        start_ned_m=rv.vec3("start_ned_m", vdef.start_ned_m),
        heading_deg=rv.number("heading_deg", 0.0),
        lever_arm_body_m=rv.vec3("lever_arm_body_m", vdef.lever_arm_body_m),
        wander_m=rv.number("wander_m", 0.0, min_value=0.0, max_value=20.0),
        wander_yaw_deg=rv.number("wander_yaw_deg", 0.0, min_value=0.0, max_value=45.0),
        wander_seed=rv.integer("wander_seed", 7, min_value=0),
        max_tilt_deg=rv.number("max_tilt_deg", 40.0, positive=True, max_value=80.0),
    )

    segs_raw = data.get("segments")
    if not isinstance(segs_raw, list) or not segs_raw:
        raise ScenarioError(f"{source}: segments: expected a non-empty array of tables [[segments]], "
                            f"got {_show(segs_raw)}")
    segments = tuple(_read_segment(s, f"{source}: segments[{i}]") for i, s in enumerate(segs_raw))

    imu = _read_imu(data.get("imu", {}), f"{source}: [imu]")
    ra = _Reader(data.get("ahrs", {}), f"{source}: [ahrs]")
    ra.check_keys({f.name for f in dataclasses.fields(AhrsConfig)})
    ahrs = AhrsConfig(**_read_record(AhrsConfig, ra, AhrsConfig(), positive=("roll_pitch_tau_s",
                      "heading_tau_s", "dynamic_tau_s", "level_tau_s")))
    gnss = _read_gnss(data.get("gnss", {}), f"{source}: [gnss]")
    baro = _read_baro(data.get("baro", {}), f"{source}: [baro]")

    outs_raw = data.get("outages", [])
    if not isinstance(outs_raw, list):
        raise ScenarioError(f"{source}: outages: expected an array of tables [[outages]], got {_show(outs_raw)}")
    outages = tuple(_read_outage(o, f"{source}: outages[{i}]") for i, o in enumerate(outs_raw))

    sc = Scenario(name=name, description=description, seed=seed, start_time_s=start_time_s, origin=origin,
                  vehicle=vehicle, segments=segments, imu=imu, ahrs=ahrs, gnss=gnss, outages=outages,
                  baro=baro, source=source)
    _check_outages(sc)
    _check_rates(sc)
    _check_dynamics(sc)
    return sc


def _read_segment(raw: Any, where: str) -> Segment:
    r = _Reader(raw, where)
    kind = r.string("kind", None, SEGMENT_KINDS)
    allowed = {"kind", "duration_s", "ramp_s", "climb_mps"}
    allowed |= {"yaw_rate_dps"} if kind == "hover" else {"speed_mps"}
    if kind == "turn":
        allowed |= {"turn_rate_dps", "heading_change_deg"}
    r.check_keys(allowed)
    duration = r.number("duration_s", None, positive=True)
    ramp = r.opt_number("ramp_s", positive=True)
    if ramp is not None and ramp > duration:
        raise r.fail("ramp_s", raw["ramp_s"], f"a number <= duration_s ({duration:g})")
    turn_rate = r.opt_number("turn_rate_dps", min_value=-90.0, max_value=90.0)
    change = r.opt_number("heading_change_deg", min_value=-3600.0, max_value=3600.0)
    if kind == "turn" and (turn_rate is None) == (change is None):
        raise ScenarioError(f"{where}: a turn needs exactly one of turn_rate_dps or heading_change_deg")
    return Segment(
        kind=kind,
        duration_s=duration,
        speed_mps=0.0 if kind == "hover" else r.opt_number("speed_mps", min_value=0.0, max_value=60.0),
        climb_mps=r.number("climb_mps", 0.0, min_value=-10.0, max_value=10.0),
        turn_rate_dps=turn_rate,
        heading_change_deg=change,
        yaw_rate_dps=r.number("yaw_rate_dps", 0.0, min_value=-90.0, max_value=90.0),
        ramp_s=ramp,
    )


def _read_imu(raw: Any, where: str) -> ImuConfig:
    r = _Reader(raw, where)
    r.check_keys({f.name for f in dataclasses.fields(ImuConfig) if f.name != "cls"} | {"class"})
    cls_name = r.string("class", "mti", tuple(IMU_CLASSES))
    base = dataclasses.replace(ImuConfig(), cls=cls_name, **IMU_CLASSES[cls_name])
    vals = _read_record(ImuConfig, r, base, positive=("rate_hz", "acc_range_mps2", "gyro_range_radps",
                        "acc_bias_tau_s", "gyro_bias_tau_s"), skip=("cls", "vibration"))
    rvib = _Reader(raw.get("vibration", {}) if isinstance(raw, dict) else {}, f"{where}.vibration")
    rvib.check_keys({f.name for f in dataclasses.fields(VibrationConfig)})
    vib = VibrationConfig(**_read_record(VibrationConfig, rvib, base.vibration, positive=(
        "rotor_rpm", "tail_ratio", "engine_ratio", "rpm_jitter_tau_s", "isolator_fn_hz", "isolator_zeta",
        "internal_rate_hz", "broadband_highpass_hz")))
    out = dataclasses.replace(base, **vals, vibration=vib)
    if vib.enabled and vib.internal_rate_hz < 2.0 * out.rate_hz:
        raise rvib.fail("internal_rate_hz", vib.internal_rate_hz, f"at least twice rate_hz ({out.rate_hz:g})")
    return out


def _read_gnss(raw: Any, where: str) -> GnssConfig:
    r = _Reader(raw, where)
    r.check_keys({f.name for f in dataclasses.fields(GnssConfig) if f.name != "cls"} | {"class"})
    cls_name = r.string("class", "rt2", tuple(GNSS_CLASSES))
    base = dataclasses.replace(GnssConfig(), cls=cls_name, **GNSS_CLASSES[cls_name])
    vals = _read_record(GnssConfig, r, base, positive=("rate_hz", "pos_tau_s", "hdop", "vdop"), skip=("cls",))
    if not 2 <= vals["fix_type"] <= 8:
        raise r.fail("fix_type", vals["fix_type"], "a MAVLink fix type of a valid fix (2..8)")
    if vals["num_sats"] < 4:
        raise r.fail("num_sats", vals["num_sats"], "an integer >= 4")
    return dataclasses.replace(base, **vals)


def _read_baro(raw: Any, where: str) -> BaroConfig:
    r = _Reader(raw, where)
    r.check_keys({f.name for f in dataclasses.fields(BaroConfig)})
    base = BaroConfig()
    return BaroConfig(
        enabled=r.boolean("enabled", base.enabled),
        rate_hz=r.number("rate_hz", base.rate_hz, positive=True, max_value=100.0),
        noise_m=r.number("noise_m", base.noise_m, min_value=0.0),
        bias_rw_m_rts=r.number("bias_rw_m_rts", base.bias_rw_m_rts, min_value=0.0),
        offset_sigma_m=r.number("offset_sigma_m", base.offset_sigma_m, min_value=0.0),
        # either sign: a static port may read high or low in forward flight
        speed_coef_m_per_mps_sq=r.number("speed_coef_m_per_mps_sq", base.speed_coef_m_per_mps_sq,
                                         min_value=-0.1, max_value=0.1),
    )


def _read_outage(raw: Any, where: str) -> Outage:
    r = _Reader(raw, where)
    r.check_keys({f.name for f in dataclasses.fields(Outage)})
    base = Outage(start_s=0.0, duration_s=1.0)
    return Outage(
        start_s=r.number("start_s", None, min_value=0.0),
        duration_s=r.number("duration_s", None, positive=True),
        profile=r.string("profile", "repeat", OUTAGE_PROFILES),
        degrade_s=r.number("degrade_s", base.degrade_s, min_value=0.0),
        dop_peak=r.number("dop_peak", base.dop_peak, positive=True),
        recovery_s=r.number("recovery_s", base.recovery_s, min_value=0.0),
        jump_m=r.number("jump_m", base.jump_m, min_value=0.0),
        jump_tau_s=r.number("jump_tau_s", base.jump_tau_s, positive=True),
        repeat_fix_type=_fix_type_in(r, "repeat_fix_type", base.repeat_fix_type),
    )


def _fix_type_in(r: _Reader, key: str, default: int) -> int:
    v = r.integer(key, default, min_value=0)
    if v > 8:
        raise r.fail(key, v, "a MAVLink fix type 0..8")
    return v


def _check_outages(sc: Scenario) -> None:
    dur = sc.duration_s
    prev_end = -math.inf
    for i, o in enumerate(sorted(sc.outages, key=lambda o: o.start_s)):
        where = f"{sc.source}: outages[{sc.outages.index(o)}]"
        if o.end_s > dur + 1e-9:
            raise ScenarioError(f"{where}: start_s + duration_s: expected <= the flight duration "
                                f"({dur:g} s), got {o.end_s:g} (the outage ends outside the flight)")
        if o.start_s - o.degrade_s < 0.0:
            raise ScenarioError(f"{where}: start_s - degrade_s: expected >= 0 (degradation starts before "
                                f"the flight), got {o.start_s - o.degrade_s:g}")
        if i and o.start_s - o.degrade_s < prev_end:
            raise ScenarioError(f"{where}: start_s: expected after the previous outage and its recovery "
                                f"(>= {prev_end + o.degrade_s:g}), got {o.start_s:g}")
        prev_end = o.end_s + o.recovery_s


def _check_rates(sc: Scenario) -> None:
    if sc.imu.rate_hz > 2000.0:
        raise ScenarioError(f"{sc.source}: [imu] rate_hz: expected <= 2000, got {sc.imu.rate_hz:g}")
    if sc.gnss.rate_hz > 100.0:
        raise ScenarioError(f"{sc.source}: [gnss] rate_hz: expected <= 100, got {sc.gnss.rate_hz:g}")
    if sc.ahrs_rate_hz > sc.imu.rate_hz:
        raise ScenarioError(f"{sc.source}: [ahrs] rate_hz: expected <= the IMU rate ({sc.imu.rate_hz:g}), "
                            f"got {sc.ahrs.rate_hz:g}")


def _check_dynamics(sc: Scenario) -> None:
    """The flight must be one a helicopter can fly: tilt below max_tilt_deg, thrust always positive."""
    import numpy as np

    from sitl.sim import build_trajectory

    traj = build_trajectory(sc)
    t = np.arange(0.0, sc.duration_s, 0.05)
    kin = traj.at(t)
    cos_tilt = kin.rot_ned_from_body[:, 2, 2]
    tilt = np.degrees(np.arccos(np.clip(cos_tilt, -1.0, 1.0)))
    k = int(np.argmax(tilt))
    if tilt[k] > sc.vehicle.max_tilt_deg:
        raise ScenarioError(
            f"{sc.source}: segments: the flight needs {tilt[k]:.1f} deg of tilt at t = {t[k]:.1f} s, more than "
            f"[vehicle] max_tilt_deg = {sc.vehicle.max_tilt_deg:g} (slower turns or longer ramps)"
        )
