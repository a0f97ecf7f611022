"""A small, self-contained truth + sensor generator for the estimator's own tests (no sitl import).

The truth is integrated with the filter's own discrete process model (``estimator.model.propagate``)
from noise-free IMU signals, so the filter model is exact and any inconsistency is the filter's.
Sensors: IMU = truth + constant bias + white noise (per-sample sigma = density / sqrt(dt)); GNSS
antenna position/velocity (eqs. (21)-(22) with a lever arm) + white noise; AHRS attitude = truth
rotated by a white small-angle error (and optionally by a constant offset, body frame).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimator import model as M
from estimator.filter import NavFilter
from estimator.quaternion import quat_exp, quat_multiply
from estimator.types import AttitudeSample, GnssFix, ImuSample

G_NED = np.array([0.0, 0.0, 9.80665])


@dataclass
class SimData:
    t_us: np.ndarray  # (N,) IMU times
    pos: np.ndarray  # (N, 3) truth IMU position NED
    vel: np.ndarray
    quat: np.ndarray  # (N, 4)
    imu: list[ImuSample]
    gnss: dict[int, GnssFix]  # keyed by IMU index
    att: dict[int, AttitudeSample]
    acc_bias: np.ndarray
    gyro_bias: np.ndarray


def simulate(
    seed: int,
    duration_s: float = 60.0,
    *,
    moving: bool = True,
    acc_bias: tuple[float, float, float] = (0.05, -0.04, 0.06),
    gyro_bias: tuple[float, float, float] = (0.002, -0.001, 0.0015),
    acc_density: float = 0.02,
    gyro_density: float = 0.002,
    gnss_every: int = 10,
    att_every: int = 10,
    pos_sigma: tuple[float, float, float] = (1.0, 1.0, 2.0),
    vel_sigma: float = 0.2,
    att_sigma: tuple[float, float, float] = (0.0175, 0.0175, 0.035),
    lever_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    vel_present: bool = True,
    att_offset_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> SimData:
    rng = np.random.default_rng(seed)
    dt = 0.01
    n = int(round(duration_s / dt))
    lever = np.array(lever_body_m)
    ab, wb = np.array(acc_bias), np.array(gyro_bias)
    x = np.zeros((1, M.N_STATE))
    x[0, M.QUAT] = [1.0, 0.0, 0.0, 0.0]
    if moving:
        x[0, M.VEL] = [5.0, 0.0, 0.0]
    t_us = np.arange(n + 1, dtype=np.int64) * 10_000
    pos, vel, quat = np.zeros((n + 1, 3)), np.zeros((n + 1, 3)), np.zeros((n + 1, 4))
    imu: list[ImuSample] = []
    gnss: dict[int, GnssFix] = {}
    att: dict[int, AttitudeSample] = {}
    sa, sg = acc_density / np.sqrt(dt), gyro_density / np.sqrt(dt)
    q_off = quat_exp(np.array(att_offset_rad))  # the unit reports q ⊗ exp(o)
    for k in range(n + 1):
        pos[k], vel[k], quat[k] = x[0, M.POS], x[0, M.VEL], x[0, M.QUAT]
        t = k * dt
        if moving:
            w_true = np.array([0.2 * np.sin(0.5 * t), 0.15 * np.cos(0.4 * t), 0.1 + 0.05 * np.sin(0.2 * t)])
            a_des = np.array([0.8 * np.cos(0.3 * t), 0.8 * np.sin(0.25 * t), 0.3 * np.sin(0.5 * t)])
        else:
            w_true = np.zeros(3)
            a_des = np.zeros(3)
        f_true = M.rotate_batch(M.normalize_rows(x[:, M.QUAT] * np.array([1.0, -1, -1, -1])), a_des - G_NED)[0]
        if k > 0:
            imu.append(
                ImuSample(
                    int(t_us[k]),
                    f_true + ab + sa * rng.standard_normal(3),
                    w_true + wb + sg * rng.standard_normal(3),
                )
            )
        if k > 0 and k % gnss_every == 0:
            ant_p = pos[k] + M.rotate_batch(quat[k][None], lever)[0]
            ant_v = vel[k] + M.rotate_batch(quat[k][None], M.cross_batch(w_true, lever))[0]
            gnss[k] = GnssFix(
                int(t_us[k]),
                ant_p + np.array(pos_sigma) * rng.standard_normal(3),
                (ant_v + vel_sigma * rng.standard_normal(3)) if vel_present else None,
                hdop=0.9,
                vdop=1.4,
            )
        if k > 0 and k % att_every == 5 % att_every:
            dq = quat_exp(np.array(att_sigma) * rng.standard_normal(3))
            att[k] = AttitudeSample(int(t_us[k]), quat_multiply(quat_multiply(quat[k], q_off), dq))
        if k < n:
            x = M.propagate(x, f_true, w_true, dt, G_NED)
    return SimData(t_us, pos, vel, quat, imu, gnss, att, ab, wb)


def fly(f: NavFilter, sim: SimData, after_step: Callable[[int], None] | None = None) -> None:
    """Feed ``f`` the simulated streams in time order: at each step k the IMU sample that ends at it, then
    the step's GNSS fix and attitude (when there are); ``after_step(k)`` after each step."""
    for k in range(1, len(sim.t_us)):
        f.predict(sim.imu[k - 1])
        if k in sim.gnss:
            f.update_gnss(sim.gnss[k])
        if k in sim.att:
            f.update_attitude(sim.att[k])
        if after_step is not None:
            after_step(k)
