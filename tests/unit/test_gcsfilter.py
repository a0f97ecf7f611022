"""companion.gcsfilter: the GCS forward filter's rules, on real pymavlink frames and a virtual host clock."""

from __future__ import annotations

import itertools
from collections import Counter

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import ConfigError, build_config
from companion.gcsfilter import GcsForward, parse_forward_hz

OWN = (1, 197)


def _frames(n: int) -> list[tuple[int, object]]:
    """n autopilot messages at 100 Hz host time, as parsed from the wire: (host_us, message)."""
    ap, rx = mav2.MAVLink(None, srcSystem=1, srcComponent=1), mav2.MAVLink(None)
    out = []
    for k in range(n):
        m = ap.highres_imu_encode(k, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F) if k % 10 else \
            ap.gps_raw_int_encode(k, 3, 0, 0, 0, 100, 100, 0, 0, 10)
        buf = m.pack(ap)
        ap.seq = (ap.seq + 1) % 256
        out.append((k * 10_000, rx.parse_buffer(buf)[0]))
    return out


class TestGcsForward:
    """Rate limits by type, nothing addressed to us, each sender's sequence closed up."""

    def test_rate_limit_and_gap_free_sequence(self) -> None:
        """100 Hz HIGHRES_IMU limited to 2 Hz, GPS at its own 10 Hz; the forwarded frames parse with
        consecutive sequence numbers."""
        fwd = GcsForward(parse_forward_hz("highres_imu=2"), Counter())
        rx = mav2.MAVLink(None)
        out = [rx.parse_buffer(b)[0] for t, m in _frames(1000) if (b := fwd.frame(m, t, OWN)) is not None]
        kinds = Counter(m.get_type() for m in out)
        assert kinds["GPS_RAW_INT"] == 100 and 19 <= kinds["HIGHRES_IMU"] <= 21
        seqs = [m.get_seq() for m in out]
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))

    def test_addressed_to_us_not_forwarded(self) -> None:
        """A COMMAND_ACK to the companion stays; one to the GCS passes."""
        ap, rx = mav2.MAVLink(None, srcSystem=1, srcComponent=1), mav2.MAVLink(None)
        c: Counter[str] = Counter()
        fwd = GcsForward({}, c)
        to_us = rx.parse_buffer(ap.command_ack_encode(511, 0, 0, 0, *OWN).pack(ap))[0]
        to_gcs = rx.parse_buffer(ap.command_ack_encode(511, 0, 0, 0, 255, 190).pack(ap))[0]
        assert fwd.frame(to_us, 0, OWN) is None and c["gcs_not_forwarded_ours"] == 1
        assert fwd.frame(to_gcs, 0, OWN) is not None

    @pytest.mark.parametrize("text", ["HIGHRES_IMU", "NOT_A_MESSAGE=1", "ATTITUDE=-1", "ATTITUDE=fast",
                                      "ATTITUDE=nan"])
    def test_bad_setting_is_a_config_error(self, text: str) -> None:
        """A wrong link.gcs_forward_hz stops the start with an error naming the key and the item."""
        with pytest.raises(ConfigError, match=r"link\.gcs_forward_hz"):
            build_config(None, {"link.gcs_forward_hz": text})
