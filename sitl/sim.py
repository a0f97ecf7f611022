"""Simulate one scenario: truth, IMU, AHRS, GNSS and barometer streams in the autopilot's time base.

``simulate(load_scenario("cruise-jam15"), seed=3)`` returns a :class:`SimFlight`. The trajectory
(truth) depends only on the scenario; ``seed`` draws the sensor errors (turn-on biases, noise,
vibration phases, GNSS errors, barometer offset and noise), so runs over seeds share one flight path.

Time base: sample ``k`` of the IMU is at ``t_us = round((start_time_s + k / rate_hz) * 1e6)``;
the truth arrays share the IMU's time stamps; barometer sample ``k`` is at ``k / baro.rate_hz`` after the
first IMU sample; outage windows are ``[start_us, end_us)`` in the same base. IMU samples are
**instantaneous** values at ``t_us`` (see ``sitl.trajectory``).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from estimator.geodesy import Origin, geodetic_from_ned
from estimator.types import AttitudeSample, BaroSample, GnssGeodetic, ImuSample
from sitl.baro_model import BaroTruth, simulate_baro
from sitl.gnss_model import GnssTruth, simulate_gnss
from sitl.imu_model import ImuErrors, simulate_ahrs, simulate_imu
from sitl.scenario import Scenario
from sitl.trajectory import (
    Kinematics,
    SmoothCommand,
    Step,
    Trajectory,
    Wander,
    make_continuous,
    quat_from_rot,
    rot_from_quat,
)

FloatArray = npt.NDArray[np.float64]

DEFAULT_RAMP_S = 4.0


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at the IMU sample times (IMU position and body frame)."""

    t_us: npt.NDArray[np.int64]
    pos_ned_m: FloatArray
    vel_ned_mps: FloatArray
    q_ned_from_body_wxyz: FloatArray  # sign-continuous along the flight
    acc_body_mps2: FloatArray  # noise-free specific force (a perfect accelerometer)
    gyro_body_radps: FloatArray  # noise-free omega_ib^b, Earth rate included (a perfect gyro)
    acc_ned_mps2: FloatArray  # kinematic acceleration d(vel_ned)/dt
    euler_rad: FloatArray  # roll, pitch, yaw (ZYX)
    pos_ant_ned_m: FloatArray  # GNSS antenna position


@dataclass(slots=True)
class SimFlight:
    scenario: Scenario
    seed: int
    origin: Origin
    truth: Truth
    imu: list[ImuSample]
    ahrs: list[AttitudeSample]
    gnss: list[GnssGeodetic]
    outages: list[tuple[int, int]]
    trajectory: Trajectory
    imu_errors: ImuErrors
    ahrs_err_rad: FloatArray  # (N_ahrs, 3) roll/pitch/yaw error of the AHRS output
    gnss_truth: GnssTruth
    lever_arm_body_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    # the autopilot's barometer (ISA pressure altitude); it runs through the GNSS outages
    baro: list[BaroSample] = field(default_factory=list)
    baro_truth: BaroTruth | None = None
    # the GNSS reports' geodetic positions are the exact WGS84 tangent-plane inverse of the truth
    convention: str = "wgs84"

    @property
    def t0_us(self) -> int:
        return round(self.scenario.start_time_s * 1e6)

    def flight_s(self, t_us: int | npt.ArrayLike) -> FloatArray:
        """Seconds since the flight start of time stamp(s) ``t_us``."""
        out: FloatArray = (np.asarray(t_us, dtype=np.float64) - self.t0_us) * 1e-6
        return out

    def kinematics(self, t_us: int | npt.ArrayLike) -> Kinematics:
        return self.trajectory.at(self.flight_s(t_us))

    def truth_at(self, t_us: int | npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Exact truth (pos_ned_m, vel_ned_mps, q_ned_from_body_wxyz) at any time(s) in the flight.

        A scalar ``t_us`` gives arrays (3,), (3,), (4,); an array of N times gives (N, 3), (N, 3), (N, 4).
        Evaluated from the analytic trajectory (no interpolation error).
        """
        scalar = np.ndim(t_us) == 0
        k = self.kinematics(np.atleast_1d(np.asarray(t_us)))
        if scalar:
            return k.pos_ned_m[0], k.vel_ned_mps[0], k.q_ned_from_body_wxyz[0]
        return k.pos_ned_m, k.vel_ned_mps, k.q_ned_from_body_wxyz

    def in_outage(self, t_us: int) -> bool:
        return any(a <= t_us < b for a, b in self.outages)


def build_trajectory(sc: Scenario) -> Trajectory:
    """The analytic trajectory of a scenario's segments (smooth command steps at segment starts)."""
    speed_steps: list[Step] = []
    rate_steps: list[Step] = []
    climb_steps: list[Step] = []
    t = 0.0
    prev_speed, prev_rate, prev_climb = 0.0, 0.0, 0.0
    segs = sc.segments
    ramps = [min(s.ramp_s if s.ramp_s is not None else DEFAULT_RAMP_S, s.duration_s) for s in segs]
    for i, s in enumerate(segs):
        ramp = ramps[i]
        speed = prev_speed if s.speed_mps is None else s.speed_mps
        if s.kind == "hover":
            rate_dps = s.yaw_rate_dps
        elif s.kind == "turn":
            if s.turn_rate_dps is not None:
                rate_dps = s.turn_rate_dps
            else:
                # total course change contributed by this segment's rate: r (T - ramp/2 + next_ramp/2)
                next_ramp = ramps[i + 1] if i + 1 < len(segs) else 0.0
                rate_dps = (s.heading_change_deg or 0.0) / (s.duration_s - 0.5 * ramp + 0.5 * next_ramp)
        else:
            rate_dps = 0.0
        rate = math.radians(rate_dps)
        speed_steps.append(Step(t, ramp, speed - prev_speed))
        rate_steps.append(Step(t, ramp, rate - prev_rate))
        climb_steps.append(Step(t, ramp, s.climb_mps - prev_climb))
        prev_speed, prev_rate, prev_climb = speed, rate, s.climb_mps
        t += s.duration_s
    v = sc.vehicle
    wander = None
    if v.wander_m > 0.0 or v.wander_yaw_deg > 0.0:
        wander = Wander.make(v.wander_m, math.radians(v.wander_yaw_deg), v.wander_seed)
    start = np.array(v.start_ned_m, dtype=float)
    return Trajectory(
        duration_s=sc.duration_s,
        start_pos_ned_m=start,
        heading0_rad=math.radians(v.heading_deg),
        speed=SmoothCommand(0.0, speed_steps),
        course_rate=SmoothCommand(0.0, rate_steps),
        climb=SmoothCommand(0.0, climb_steps),
        wander=wander,
        lat_rad=math.radians(sc.origin.lat_deg),
        alt_m=sc.origin.alt_m - float(start[2]),
    )


def euler_from_rot(rot: FloatArray) -> FloatArray:
    """Roll, pitch, yaw (rad, ZYX aerospace sequence) of C_b^n matrices (N, 3, 3)."""
    roll = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    pitch = -np.arcsin(np.clip(rot[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    out: FloatArray = np.stack([roll, pitch, yaw], axis=-1)
    return out


def rot_from_euler(euler_rad: FloatArray) -> FloatArray:
    """C_b^n (N, 3, 3) of roll, pitch, yaw (ZYX)."""
    r, p, y = euler_rad[:, 0], euler_rad[:, 1], euler_rad[:, 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        [
            np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], axis=-1),
            np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], axis=-1),
            np.stack([-sp, sr * cp, cr * cp], axis=-1),
        ],
        axis=-2,
    )


def simulate(scenario: Scenario, seed: int | None = None) -> SimFlight:
    """Fly ``scenario`` once; ``seed`` (default: the scenario's) draws every sensor error."""
    sc = scenario
    seed = sc.seed if seed is None else int(seed)
    # the scenario name enters the seed so two scenarios with one seed draw independent errors
    root = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(sc.name.encode())]))
    # the barometer draws from a 4th child: spawn(4) gives the same first three children as spawn(3) did, so
    # the IMU, AHRS and GNSS streams are what they were before the barometer existed
    r_imu, r_ahrs, r_gnss, r_baro = root.spawn(4)
    traj = build_trajectory(sc)
    origin = Origin.from_deg(sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    t0_us = round(sc.start_time_s * 1e6)

    n_imu = int(math.floor(sc.duration_s * sc.imu.rate_hz + 1e-9)) + 1
    t_us = t0_us + np.rint(np.arange(n_imu) * (1e6 / sc.imu.rate_hz)).astype(np.int64)
    t_s = (t_us - t0_us) * 1e-6
    kin = traj.at(t_s)
    lever = np.array(sc.vehicle.lever_arm_body_m, dtype=float)
    pos_ant = kin.pos_ned_m + np.einsum("nij,j->ni", kin.rot_ned_from_body, lever)
    euler = euler_from_rot(kin.rot_ned_from_body)
    truth = Truth(
        t_us=t_us,
        pos_ned_m=kin.pos_ned_m,
        vel_ned_mps=kin.vel_ned_mps,
        q_ned_from_body_wxyz=make_continuous(kin.q_ned_from_body_wxyz),
        acc_body_mps2=kin.acc_body_mps2,
        gyro_body_radps=kin.gyro_body_radps,
        acc_ned_mps2=kin.acc_ned_mps2,
        euler_rad=euler,
        pos_ant_ned_m=pos_ant,
    )

    acc, gyro, errors = simulate_imu(r_imu, sc.imu, t_s, kin.acc_body_mps2, kin.gyro_body_radps)
    imu = [ImuSample(int(t_us[k]), acc[k], gyro[k]) for k in range(n_imu)]

    # AHRS on a subset of the IMU instants (every m-th sample)
    step = max(1, round(sc.imu.rate_hz / sc.ahrs_rate_hz))
    idx = np.arange(0, n_imu, step)
    eul_ahrs, ahrs_err = simulate_ahrs(r_ahrs, sc.ahrs, t_s[idx], euler[idx], errors.acc_bias_mps2[idx],
                                       float(traj.g_ned_mps2[2]))
    q_ahrs = make_continuous(quat_from_rot(rot_from_euler(eul_ahrs)))
    ahrs = [AttitudeSample(int(t_us[i]), q_ahrs[j]) for j, i in enumerate(idx)]

    def antenna_truth(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        k = traj.at(t)
        p = k.pos_ned_m + np.einsum("nij,j->ni", k.rot_ned_from_body, lever)
        # Lau et al. eq. (22): v_ant = v + C_b^n (omega_nb^b x r)
        v = k.vel_ned_mps + np.einsum("nij,nj->ni", k.rot_ned_from_body,
                                      np.cross(k.omega_nb_body_radps, lever))
        return p, v

    gnss, gnss_truth = simulate_gnss(r_gnss, sc.gnss, sc.outages, sc.duration_s, sc.start_time_s, origin,
                                     antenna_truth)

    def imu_truth(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        k = traj.at(t)
        return k.pos_ned_m, k.vel_ned_mps

    # the barometer sits with the IMU in the autopilot; jamming does not touch it (no outages passed)
    baro, baro_truth = simulate_baro(r_baro, sc.baro, sc.duration_s, sc.start_time_s, origin, imu_truth)
    outages = [(t0_us + round(o.start_s * 1e6), t0_us + round(o.end_s * 1e6)) for o in sc.outages]
    return SimFlight(
        scenario=sc,
        seed=seed,
        origin=origin,
        truth=truth,
        imu=imu,
        ahrs=ahrs,
        gnss=gnss,
        outages=outages,
        trajectory=traj,
        imu_errors=errors,
        ahrs_err_rad=ahrs_err,
        gnss_truth=gnss_truth,
        lever_arm_body_m=lever,
        baro=baro,
        baro_truth=baro_truth,
    )


__all__ = ["SimFlight", "Truth", "build_trajectory", "geodetic_from_ned", "rot_from_quat", "simulate"]
