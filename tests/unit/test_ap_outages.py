"""sitl ap-outages: the virtual GNSS cut it makes in a record, and the onsets it picks (no SITL needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav2

from sitl.ap_outages import GnssCut, OutageScore, leg_starts, outage_table
from sitl.ardupilot import Track

MAV = mav2.MAVLink(None, srcSystem=1, srcComponent=1)


def _imu(t_us: int) -> object:
    return MAV.highres_imu_encode(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F)


def _gps(t_us: int, lat: int) -> object:
    return MAV.gps_raw_int_encode(t_us, 6, lat, 1491652299, 584090, 121, 200, 300, 0, 10, 0, 300, 300, 0, 0, 0)


def test_the_cut_reports_a_lost_receiver_inside_the_window_only() -> None:
    cut = GnssCut(10.0, 20.0)
    seen = []
    for k in range(0, 300):
        t = k * 100_000
        cut(_imu(t))
        m = cut(_gps(t - 80_000, -353632610 + k))
        seen.append((t, int(m.fix_type), int(m.satellites_visible), int(m.lat), int(m.time_usec)))
    inside = [s for s in seen if 10_000_000 <= s[0] < 20_000_000]
    outside = [s for s in seen if not 10_000_000 <= s[0] < 20_000_000]
    assert len(inside) == 100 and cut.cut == 100
    # as ArduPilot reports SIM_GPS1_ENABLE 0: no fix, 3 satellites, the last good fix's time and position frozen
    assert all(s[1] == 1 and s[2] == 3 for s in inside)
    assert len({(s[3], s[4]) for s in inside}) == 1
    assert inside[0][3] == seen[99][3] and inside[0][4] == seen[99][4]
    assert all(s[1] == 6 and s[2] == 10 for s in outside)
    assert seen[200][3] == -353632610 + 200  # after the window the receiver's own reports pass unchanged


def test_onsets_are_leg_starts_after_a_hover() -> None:
    t = np.arange(0.0, 60.0, 0.1)
    north = np.zeros_like(t)
    for start in (10.0, 30.0):  # two 8 s legs at 5 m/s, a hover before each
        north += np.clip(t - start, 0.0, 8.0) * 5.0
    tr = Track(t, np.column_stack([north, np.zeros_like(t), np.full_like(t, -15.0)]))
    onsets = leg_starts(tr)
    assert len(onsets) == 2
    assert abs(onsets[0] - 10.0) < 0.3 and abs(onsets[1] - 30.0) < 0.3


def test_the_table_ranks_settings_against_the_default() -> None:
    plan = [(Path("a.work"), 10.0), (Path("a.work"), 30.0)]
    variants = [("default", []), ("x=1", ["x=1"])]
    table = [[OutageScore(10.0, 4.0, 8.0, 8.0, 0.1, 0.0), OutageScore(10.0, 1.0, 2.0, 2.0, 0.1, 0.25)],
             [OutageScore(30.0, 6.0, 9.0, 9.0, 0.1, 0.0), OutageScore(30.0, 3.0, 5.0, 5.0, 0.1, 0.0)]]
    text = outage_table(plan, variants, table, 30.0)
    assert "| mean RMS | | 5.00 | 2.00 |" in text
    assert "| mean RMS / default's | | 1.00x | 0.40x |" in text
    assert "| onsets with RMS <= 2 m | | 0 | 1 |" in text
    assert "| error beyond the sent 99 % radius (mean share) | | 0.0 % | 12.5 % |" in text
    assert "| onsets where it happened | | 0 | 1 |" in text
