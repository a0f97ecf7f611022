"""Pure-numerics navigation estimator: the UKF of Lau, Liu & Lin (GNSS-outage robust GPS/IMU).

No I/O, no clock, no asyncio, no logging. See ``estimator.types`` for frame/unit conventions and
``docs/estimator.md`` for the equation map.
"""

from estimator.types import (
    AttitudeSample,
    FixType,
    FusionReport,
    GnssFix,
    GnssGeodetic,
    ImuSample,
    Mode,
    NavState,
)

__all__ = ["AttitudeSample", "FixType", "FusionReport", "GnssFix", "GnssGeodetic", "ImuSample", "Mode", "NavState"]
