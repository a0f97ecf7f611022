"""The companion's tunables over the MAVLink parameter protocol (pure logic, no I/O).

Parameters are the schema keys that carry a ``param`` id (companion/config.py), in schema order;
``param_index`` is the position in that list. Values are carried C-cast in the float field
(ArduPilot convention, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST): floats as REAL32, integers as
INT32. A PARAM_SET is validated against the key's range; a refused set leaves the old value, and
the answer (a PARAM_VALUE with the value in effect) is produced either way, plus the reason.
An optional ``check(path, value) -> reason`` (the service's: would the filter accept the result?) is
asked before a value in range is committed; a non-empty reason refuses the set the same way.
Who may set (``security.param_sysids``) is decided by the caller, which knows the sender.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from companion.config import SCHEMA, Config, ConfigError, Key, Value

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True, slots=True)
class ParamValue:
    param_id: str
    value: float
    param_type: int
    count: int
    index: int


class ParamServer:
    def __init__(self, cfg: Config, check: Callable[[str, Value], str] | None = None) -> None:
        self.cfg = cfg
        self.check = check
        self.keys: list[Key] = [k for k in SCHEMA if k.param]
        self._by_id = {k.param: i for i, k in enumerate(self.keys)}

    @property
    def count(self) -> int:
        return len(self.keys)

    def _value(self, i: int) -> ParamValue:
        k = self.keys[i]
        ptype = MAV_PARAM_TYPE_INT32 if k.type is int else MAV_PARAM_TYPE_REAL32
        return ParamValue(k.param, float(self.cfg[k.path]), ptype, self.count, i)

    def all(self) -> list[ParamValue]:
        """PARAM_REQUEST_LIST: every parameter, with count and index."""
        return [self._value(i) for i in range(self.count)]

    def read(self, param_id: str, index: int) -> ParamValue | None:
        """PARAM_REQUEST_READ: by index, or by id when ``index == -1``; None if unknown."""
        if index >= 0:
            return self._value(index) if index < self.count else None
        i = self._by_id.get(param_id.rstrip("\x00"))
        return None if i is None else self._value(i)

    def set(self, param_id: str, value: float) -> tuple[ParamValue | None, str]:
        """PARAM_SET: (the value now in effect, "" or the reason the set was refused)."""
        pid = param_id.rstrip("\x00")
        i = self._by_id.get(pid)
        if i is None:
            return None, f"{pid}: unknown parameter"
        k = self.keys[i]
        if not math.isfinite(value):
            return self._value(i), f"{pid}: {value} is not a number"
        v: float | int = value
        if k.type is int:
            if not float(value).is_integer():
                return self._value(i), f"{pid}: {value:g} is not an integer"
            v = int(value)
        try:
            checked = k.validate(v)
            unsafe = self.check(k.path, checked) if self.check is not None else ""
            if unsafe:
                return self._value(i), f"{pid}: {unsafe}"
            self.cfg.set(k.path, checked)
        except ConfigError:  # out of range: said as docs/security.md promises, `<PARAM>: <why>`
            return self._value(i), f"{pid}: {value:g} is out of range, expected {k.expectation()}"
        return self._value(i), ""
