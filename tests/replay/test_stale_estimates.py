"""output.max_latency_s: an estimate the service would send long after its input arrived is not sent.

On ArduPilot's SITL, a companion starved of CPU (p99 0.6 s from datagram to estimate) made EKF3 fail safe
15.7 m off. The service measures that latency for every estimate (companion.service.Service._emit): past
the limit it holds the estimate back, counts it, logs and says it once per episode, and sends again when
the backlog is gone. Driven here through a real Service's send path with the input's arrival time set.
"""

from __future__ import annotations

import time

import numpy as np

from companion.config import build_config
from companion.mavio import Outputs
from companion.service import Service
from estimator.types import Mode, NavState
from tests.replay.test_service_peer import NullLog


def _state() -> NavState:
    return NavState(
        t_us=42_000_000, pos_ned_m=np.array([1.0, 2.0, -3.0]), vel_ned_mps=np.array([0.0, 5.0, 0.0]),
        q_ned_from_body_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), acc_bias_body_mps2=np.zeros(3),
        acc_awnb_body_mps2=np.zeros(3), gyro_bias_body_radps=np.zeros(3), gyro_body_radps=np.zeros(3),
        pos_cov_ned_m2=np.eye(3), vel_cov_ned_m2ps2=np.eye(3) * 0.01, att_cov_rad2=np.eye(3) * 1e-4,
        mode=Mode.NORMAL,
    )


def _send_estimates(svc: Service, arrived_s_ago: float) -> None:
    svc._rx_host_us = time.monotonic_ns() // 1000 - int(arrived_s_ago * 1e6)
    for m in svc.core.enc.estimate(_state(), 0, Outputs(vision_speed=True, odometry=True)):
        svc._emit("autopilot", m)


def test_late_estimates_are_held_back_said_once_and_resume() -> None:
    log = NullLog()
    svc = Service(build_config(None, {"link.autopilot": "udpin:127.0.0.1:0", "recorder.enabled": False}),
                  log, reset_counter_start=0)
    sent_texts: list[str] = []
    svc.core.text = lambda severity, text: sent_texts.append(text)  # type: ignore[method-assign]
    _send_estimates(svc, 0.01)
    assert len(svc.latency_us) == 1 and svc.core.counters["stale_estimate"] == 0
    _send_estimates(svc, 1.0)
    _send_estimates(svc, 1.2)
    # VPE, VSE and ODOMETRY of two late estimates: none sent, none in the latency figures
    assert svc.core.counters["stale_estimate"] == 6
    assert len(svc.latency_us) == 1
    assert len([e for e in log.events if e[1] == "stale_estimates"]) == 1
    assert len(sent_texts) == 1 and "late" in sent_texts[0] and "not sent" in sent_texts[0]
    _send_estimates(svc, 0.01)
    assert len(svc.latency_us) == 2 and svc.core.counters["stale_estimate"] == 6
    assert any(e[1] == "stale_estimates_end" for e in log.events)


def test_no_limit_sends_whatever_the_latency() -> None:
    svc = Service(build_config(None, {"link.autopilot": "udpin:127.0.0.1:0", "recorder.enabled": False,
                                      "output.max_latency_s": 0.0}), NullLog(), reset_counter_start=0)
    _send_estimates(svc, 5.0)
    assert svc.core.counters["stale_estimate"] == 0 and len(svc.latency_us) == 1
