"""``sitl simulate SCENARIO [--seed N] [--out DIR]``: write a simulated flight's truth and sensor streams.

Files written to DIR (default ``out/simulate/SCENARIO-seedN``; one row per sample, ``t_us`` in the
autopilot time base):

- ``truth.csv``: t_us, pos_n/e/d_m, vel_n/e/d_mps, q_w/x/y/z, acc_x/y/z_mps2 (noise-free specific force),
  gyro_x/y/z_radps (noise-free, Earth rate included), roll/pitch/yaw_rad;
- ``imu.csv``: t_us, acc_x/y/z_mps2, gyro_x/y/z_radps (instantaneous samples, body FRD);
- ``ahrs.csv``: t_us, q_w/x/y/z (q_ned_from_body);
- ``gnss.csv``: t_us, lat_deg, lon_deg, alt_m, vel_n/e/d_mps, fix_type, hdop, vdop, h_acc_m, v_acc_m,
  vel_acc_mps, num_sats, age_s (what the receiver reported; silent epochs are absent);
- ``baro.csv``: t_us, alt_m (ISA pressure altitude, up), press_hpa (the float32 hPa of SCALED_PRESSURE): the
  autopilot's barometer, which runs through the outages (no rows when the scenario's ``[baro]`` is disabled);
- ``outages.csv``: start_us, end_us (GNSS denied in [start, end)), on the same sensor clock: a scenario's
  ``start_s`` is flight time, so ``start_s = 60`` with the default ``start_time_s = 10`` is 70 000 000 here,
  and 70.0 s in ``sitl replay``'s score;
- ``flight.npz``: the same arrays plus the origin, and ``meta.json`` (scenario, seed, origin, counts).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario name (sitl/scenarios/NAME.toml) or path to a TOML file")
    parser.add_argument("--seed", type=int, default=None, help="sensor-noise seed (default: the scenario's)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder, created (default: out/simulate/SCENARIO-seedN in the current folder)")


def default_out(scenario_name: str, seed: int) -> Path:
    """Where ``sitl simulate`` writes without ``--out`` (next to ``sitl replay``'s out/replay)."""
    return Path("out") / "simulate" / f"{scenario_name}-seed{seed}"


def flight_arrays(flight: object) -> dict[str, object]:
    """The flight's streams as named numpy arrays (what ``flight.npz`` holds)."""
    import numpy as np

    from sitl.sim import SimFlight

    assert isinstance(flight, SimFlight)
    tr = flight.truth
    nan3 = np.full(3, np.nan)
    g = flight.gnss
    return {
        "truth_t_us": tr.t_us,
        "truth_pos_ned_m": tr.pos_ned_m,
        "truth_vel_ned_mps": tr.vel_ned_mps,
        "truth_q_ned_from_body_wxyz": tr.q_ned_from_body_wxyz,
        "truth_acc_body_mps2": tr.acc_body_mps2,
        "truth_gyro_body_radps": tr.gyro_body_radps,
        "truth_euler_rad": tr.euler_rad,
        "imu_t_us": np.array([s.t_us for s in flight.imu], dtype=np.int64),
        "imu_acc_body_mps2": np.array([s.acc_body_mps2 for s in flight.imu]),
        "imu_gyro_body_radps": np.array([s.gyro_body_radps for s in flight.imu]),
        "ahrs_t_us": np.array([s.t_us for s in flight.ahrs], dtype=np.int64),
        "ahrs_q_ned_from_body_wxyz": np.array([s.q_ned_from_body_wxyz for s in flight.ahrs]),
        "gnss_t_us": np.array([r.t_us for r in g], dtype=np.int64),
        "gnss_lat_lon_deg": np.array([[r.lat_deg, r.lon_deg] for r in g]).reshape(-1, 2),
        "gnss_alt_m": np.array([r.alt_m for r in g]),
        "gnss_vel_ned_mps": np.array([nan3 if r.vel_ned_mps is None else r.vel_ned_mps for r in g]).reshape(-1, 3),
        "gnss_fix_type": np.array([int(r.fix_type) for r in g], dtype=np.int64),
        "gnss_hdop_vdop": np.array([[r.hdop, r.vdop] for r in g]).reshape(-1, 2),
        "gnss_acc_h_v_vel_m": np.array([[r.h_acc_m, r.v_acc_m, r.vel_acc_mps] for r in g]).reshape(-1, 3),
        "gnss_num_sats": np.array([r.num_sats for r in g], dtype=np.int64),
        "gnss_age_s": np.array([r.age_s for r in g]),
        "baro_t_us": np.array([b.t_us for b in flight.baro], dtype=np.int64),
        "baro_alt_m": np.array([b.alt_m for b in flight.baro], dtype=np.float64),
        "outages_us": np.array(flight.outages, dtype=np.int64).reshape(-1, 2),
        "origin_lat_lon_rad_alt_m": np.array([flight.origin.lat_rad, flight.origin.lon_rad, flight.origin.alt_m]),
        "lever_arm_body_m": flight.lever_arm_body_m,
    }


def _write_csv(path: Path, header: list[str], columns: list[object]) -> None:
    import numpy as np

    cols = [np.asarray(c) for c in columns]
    # (N, k) without -1, which numpy refuses for N = 0 (a disabled barometer, a flight without outages)
    cols = [c.reshape(c.shape[0], int(np.prod(c.shape[1:]))) for c in cols]
    n = cols[0].shape[0] if cols else 0
    with path.open("w", encoding="utf-8") as fh:
        fh.write(",".join(header) + "\n")
        for i in range(n):
            parts: list[str] = []
            for c in cols:
                for v in c[i]:
                    parts.append(str(int(v)) if np.issubdtype(c.dtype, np.integer) else repr(float(v)))
            fh.write(",".join(parts) + "\n")


def clock_note(start_time_s: float) -> str:
    """How a scenario's flight time (its [[outages]] start_s) maps onto the sensor clock every output uses."""
    return f"= the scenario's flight time + start_time_s {start_time_s:g} s"


def write_flight(flight: object, out: Path) -> dict[str, int]:
    """Write the CSV/NPZ/JSON files of a flight into ``out``; returns row counts."""
    import numpy as np

    from estimator.baro import pressure_pa
    from sitl.sim import SimFlight

    assert isinstance(flight, SimFlight)
    out.mkdir(parents=True, exist_ok=True)
    a = flight_arrays(flight)
    np.savez_compressed(out / "flight.npz", **a)  # type: ignore[arg-type]
    xyz = ["x", "y", "z"]
    ned = ["n", "e", "d"]
    _write_csv(out / "truth.csv",
               ["t_us"] + [f"pos_{c}_m" for c in ned] + [f"vel_{c}_mps" for c in ned]
               + [f"q_{c}" for c in "wxyz"] + [f"acc_{c}_mps2" for c in xyz] + [f"gyro_{c}_radps" for c in xyz]
               + ["roll_rad", "pitch_rad", "yaw_rad"],
               [a["truth_t_us"], a["truth_pos_ned_m"], a["truth_vel_ned_mps"], a["truth_q_ned_from_body_wxyz"],
                a["truth_acc_body_mps2"], a["truth_gyro_body_radps"], a["truth_euler_rad"]])
    _write_csv(out / "imu.csv", ["t_us"] + [f"acc_{c}_mps2" for c in xyz] + [f"gyro_{c}_radps" for c in xyz],
               [a["imu_t_us"], a["imu_acc_body_mps2"], a["imu_gyro_body_radps"]])
    _write_csv(out / "ahrs.csv", ["t_us", "q_w", "q_x", "q_y", "q_z"],
               [a["ahrs_t_us"], a["ahrs_q_ned_from_body_wxyz"]])
    _write_csv(out / "gnss.csv",
               ["t_us", "lat_deg", "lon_deg", "alt_m", "vel_n_mps", "vel_e_mps", "vel_d_mps", "fix_type", "hdop",
                "vdop", "h_acc_m", "v_acc_m", "vel_acc_mps", "num_sats", "age_s"],
               [a["gnss_t_us"], a["gnss_lat_lon_deg"], a["gnss_alt_m"], a["gnss_vel_ned_mps"], a["gnss_fix_type"],
                a["gnss_hdop_vdop"], a["gnss_acc_h_v_vel_m"], a["gnss_num_sats"], a["gnss_age_s"]])
    press_hpa = np.array([np.float32(pressure_pa(b.alt_m) / 100.0) for b in flight.baro], dtype=np.float64)
    _write_csv(out / "baro.csv", ["t_us", "alt_m", "press_hpa"], [a["baro_t_us"], a["baro_alt_m"], press_hpa])
    _write_csv(out / "outages.csv", ["start_us", "end_us"], [a["outages_us"]])
    counts = {"truth": len(flight.truth.t_us), "imu": len(flight.imu), "ahrs": len(flight.ahrs),
              "gnss": len(flight.gnss), "baro": len(flight.baro), "outages": len(flight.outages)}
    sc = flight.scenario
    meta = {
        "scenario": sc.name,
        "source": sc.source,
        "description": sc.description,
        "seed": flight.seed,
        "duration_s": sc.duration_s,
        "origin": {"lat_deg": sc.origin.lat_deg, "lon_deg": sc.origin.lon_deg, "alt_m": sc.origin.alt_m},
        "imu_rate_hz": sc.imu.rate_hz,
        "gnss_rate_hz": sc.gnss.rate_hz,
        "baro_rate_hz": sc.baro.rate_hz if sc.baro.enabled else 0.0,
        "imu_convention": "instantaneous specific force and rate at t_us, body FRD",
        "time_axis": f"every t_us, start_us and end_us is on the sensor clock (the autopilot's boot time, "
                     f"{clock_note(sc.start_time_s)})",
        "start_time_s": sc.start_time_s,
        "outages_s": [[a / 1e6, b / 1e6] for a, b in flight.outages],
        "counts": counts,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return counts


def run(args: argparse.Namespace) -> int:
    import sys

    from sitl.scenario import ScenarioError, load_scenario
    from sitl.sim import simulate

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    flight = simulate(sc, args.seed)
    out = args.out if args.out is not None else default_out(sc.name, flight.seed)
    counts = write_flight(flight, out)
    outs = ", ".join(f"[{a / 1e6:g}, {b / 1e6:g})" for a, b in flight.outages)
    outs = f"{outs} s on the sensor clock ({clock_note(sc.start_time_s)})" if outs else "none"
    print(f"{sc.name} seed {flight.seed}: {sc.duration_s:g} s, " + ", ".join(f"{v} {k}" for k, v in counts.items())
          + f"; outages {outs}; written to {out}")
    return 0
