"""Barometric altitude: the ISA pressure-altitude conversion (pure numerics, no state).

The International Standard Atmosphere troposphere (ICAO Doc 7488, below 11 km): sea-level pressure
101 325 Pa, temperature 288.15 K, lapse rate 6.5 K/km. Only differences of pressure altitude matter to the
filter (the offset to the NED origin is a state, docs/estimator.md "Barometer"), so the standard
atmosphere is enough: a real atmosphere 15 K warmer than ISA scales height differences by 5 %, 0.5 m over a
10 m climb, within the barometer's own noise.
"""

from __future__ import annotations

import math

ISA_P0_PA = 101_325.0
ISA_T0_K = 288.15
ISA_LAPSE_K_PER_M = 0.0065
ISA_G_MPS2 = 9.80665
ISA_R_J_PER_KG_K = 287.05287
_EXP = ISA_R_J_PER_KG_K * ISA_LAPSE_K_PER_M / ISA_G_MPS2  # 0.190263
PRESSURE_MIN_PA = 10_000.0  # about 16 km: below this (or above the max) a reading is rejected
PRESSURE_MAX_PA = 120_000.0  # about -1.6 km


def pressure_altitude_m(press_pa: float) -> float:
    """ISA pressure altitude (m, up) of a static pressure; NaN for a pressure outside 10-120 kPa or NaN."""
    if not (PRESSURE_MIN_PA <= press_pa <= PRESSURE_MAX_PA):
        return math.nan
    return float(ISA_T0_K / ISA_LAPSE_K_PER_M * (1.0 - (press_pa / ISA_P0_PA) ** _EXP))


def pressure_pa(alt_m: float) -> float:
    """The inverse of :func:`pressure_altitude_m`: the ISA static pressure at a pressure altitude."""
    return float(ISA_P0_PA * (1.0 - ISA_LAPSE_K_PER_M * alt_m / ISA_T0_K) ** (1.0 / _EXP))
