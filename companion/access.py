"""Who may set the companion's parameters and command it: decided by link *and* system id (issue 17).

``security.param_sysids`` lists system ids and/or ``vehicle``. A system id alone is no credential
(anyone can put any number in a header), but the link a message came in on is known for sure:

- ``vehicle`` means the autopilot link *and* the vehicle's own system id (onboard components: the
  autopilot, a companion next to it). Only the autopilot link speaks for the vehicle.
- A listed number is a ground station's id, honoured on the GCS link only. On the autopilot link only
  the vehicle's own id is taken: a GCS routed by the autopilot (sysid 255 there) is refused, so that the
  autopilot's own ports decide who reaches the companion.
- A message on the GCS link with the vehicle's own system id is refused whatever the list says: it
  claims to come from on board but came in from outside (MAVProxy ``set source_system 1``).

:func:`refusal` is pure; the service logs and announces the outcome with the sender and link. A refusal
is logged and said in a STATUSTEXT for each sender's 1st, 10th, 100th, ... refused message, and at most
:data:`NOTICE_BURST` at once and one a second on average (:class:`RefusalNotices`), so that a flood,
even from changing identities, becomes neither a log nor a STATUSTEXT flood; the counters count all.
"""

from __future__ import annotations

import math
from collections import OrderedDict

from companion.config import parse_sysids

NOTICE_BURST = 5
NOTICE_RATE_HZ = 1.0
_SENDERS_KEPT = 1024


def refusal(param_sysids: str, link: str, sysid: int, vehicle_sysid: int | None) -> str:
    """"" when the sender may set parameters and command the companion, else why not (for the log and the
    STATUSTEXT)."""
    ids, vehicle = parse_sysids(param_sysids)
    onboard = vehicle_sysid is not None and sysid == vehicle_sysid
    if link == "autopilot":
        if not onboard:
            return f"sysid {sysid} on the autopilot link (only the vehicle's own id is taken there)"
        return "" if vehicle else "the vehicle (onboard) is not in security.param_sysids"
    if onboard:
        return f"the vehicle's own sysid {sysid} is not accepted from the {link} link"
    return "" if sysid in ids else f"sysid {sysid} is not in security.param_sysids"


class RefusalNotices:
    """Which refused messages are logged and announced (see the module docstring). Host time is passed in."""

    def __init__(self) -> None:
        self._count: OrderedDict[tuple[str, int, int], int] = OrderedDict()
        self._tokens = float(NOTICE_BURST)
        self._last_us: int | None = None

    def due(self, sender: tuple[str, int, int], host_us: int) -> bool:
        n = self._count.pop(sender, 0) + 1
        self._count[sender] = n
        if len(self._count) > _SENDERS_KEPT:
            self._count.popitem(last=False)
        if self._last_us is not None:
            self._tokens = min(float(NOTICE_BURST), self._tokens + (host_us - self._last_us) * 1e-6 * NOTICE_RATE_HZ)
        self._last_us = host_us
        if not (n == 1 or math.log10(n).is_integer()) or self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True


__all__ = ["RefusalNotices", "refusal"]
