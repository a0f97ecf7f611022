"""The systemd unit: it verifies, it carries the hardening we promise, and numpy survives MDWE."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "companion.service"


def _unit() -> dict[str, list[str]]:
    """Directives of the [Service] section, repeated keys kept in order."""
    values: dict[str, list[str]] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        values.setdefault(f"{section}.{key}", []).append(value)
    return values


class TestUnitFile:
    """systemd/companion.service as an operator expects it."""

    @pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
    def test_systemd_analyze_verify(self, tmp_path: Path) -> None:
        """`systemd-analyze verify` accepts the unit (ExecStart pointed at this checkout's entry point)."""
        exe = Path(sys.executable).with_name("companion")
        assert exe.exists(), "the project's .venv/bin/companion entry point"
        unit = tmp_path / "companion.service"
        unit.write_text(UNIT.read_text().replace("/opt/companion/venv/bin/companion", str(exe)))
        res = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        complaints = [ln for ln in (res.stdout + res.stderr).splitlines() if "companion.service" in ln]
        assert res.returncode == 0, res.stdout + res.stderr
        assert complaints == []

    def test_notify_watchdog_and_restart_policy(self) -> None:
        """Type=notify with a watchdog, restart on failure, and a start-limit policy."""
        u = _unit()
        assert u["Service.Type"] == ["notify"]
        assert float(u["Service.WatchdogSec"][0]) > 0
        assert u["Service.Restart"] == ["on-failure"]
        assert int(u["Unit.StartLimitBurst"][0]) > 0 and int(u["Unit.StartLimitIntervalSec"][0]) > 0

    def test_watchdog_fed_often_enough(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """Under this unit's WatchdogSec the service feeds the watchdog at least 4 times per period."""
        from companion.notify import Notifier

        wd_s = float(_unit()["Service.WatchdogSec"][0])
        monkeypatch.setenv("WATCHDOG_USEC", str(int(wd_s * 1e6)))
        monkeypatch.delenv("WATCHDOG_PID", raising=False)
        assert Notifier("").watchdog_period_us * 4 <= wd_s * 1e6
        assert _unit()["Service.NotifyAccess"] == ["main"]  # the notifications come from the main process

    def test_one_blas_thread(self) -> None:
        """OPENBLAS_NUM_THREADS=1 in the environment (also set by `companion run`; lower CPU measured)."""
        assert "OPENBLAS_NUM_THREADS=1" in _unit()["Service.Environment"]

    def test_hardening(self) -> None:
        """Unprivileged user with serial access, read-only system, one writable folder, no capabilities."""
        u = _unit()
        assert u["Service.User"] == ["companion"] and u["Service.SupplementaryGroups"] == ["dialout"]
        for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "MemoryDenyWriteExecute"):
            assert u[f"Service.{key}"] == ["yes"], key
        assert u["Service.ProtectSystem"] == ["strict"]
        assert u["Service.ReadWritePaths"] == ["/var/lib/companion"]
        assert u["Service.CapabilityBoundingSet"] == [""]
        assert set(u["Service.RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
        assert "@system-service" in u["Service.SystemCallFilter"]
        assert "/etc/companion/companion.toml" in u["Service.ExecStart"][0]

    def test_install_script_is_valid_shell(self) -> None:
        """systemd/install.sh parses and documents install and uninstall."""
        script = ROOT / "systemd" / "install.sh"
        assert subprocess.run(["bash", "-n", str(script)], timeout=10).returncode == 0
        text = script.read_text()
        assert "--uninstall" in text and "useradd" in text and "dialout" in text


MDWE_PROBE = textwrap.dedent(
    """
    import ctypes, sys
    libc = ctypes.CDLL(None, use_errno=True)
    PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
    if libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
        print("unsupported"); sys.exit(3)
    import mmap
    try:  # the kernel now refuses writable+executable mappings, as MemoryDenyWriteExecute=yes does
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        print("not enforced"); sys.exit(4)
    except PermissionError:
        pass
    import numpy as np, scipy.linalg
    a = np.random.default_rng(0).standard_normal((19, 19)); p = a @ a.T + 19 * np.eye(19)
    scipy.linalg.cho_solve(scipy.linalg.cho_factor(p, lower=True), np.ones(19))
    import companion.cli, estimator
    try:
        from estimator.filter import NavFilter, FilterConfig
    except ImportError:
        print("ok numpy-only"); sys.exit(0)
    from estimator.types import ImuSample
    f = NavFilter(FilterConfig())
    f.initialize(0, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]))
    for k in range(1, 200):
        f.predict(ImuSample(k * 10_000, np.array([0.0, 0.0, -9.80665]), np.zeros(3)))
    assert np.all(np.isfinite(f.state().pos_ned_m))
    print("ok")
    """
)


def test_numpy_scipy_and_filter_run_under_memory_deny_write_execute() -> None:
    """MemoryDenyWriteExecute=yes holds: under PR_SET_MDWE the numerics import and the filter runs."""
    res = subprocess.run([sys.executable, "-c", MDWE_PROBE], capture_output=True, text=True, timeout=120, cwd=ROOT)
    if res.returncode == 3:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3); cannot emulate MemoryDenyWriteExecute")
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip().startswith("ok")


# The companion computers' serial device nodes and the device group their kernel driver registers in
# /proc/devices (the uart_driver's dev_name, or the usb-serial / cdc-acm tty driver name), which is what
# systemd's DeviceAllow=char-GROUP matches (globbing allowed): drivers/tty/serial/8250/8250_core.c (ttyS:
# PCs, UP boards, the Raspberry Pi mini UART), amba-pl011.c (ttyAMA: Raspberry Pi 3/4/5 PL011),
# serial-tegra.c (ttyTHS: Jetson), tegra-tcu.c (ttyTCU: Jetson Orin), imx.c (ttymxc), msm_serial.c (ttyMSM),
# qcom_geni_serial.c (ttyHS: Qualcomm high-speed), meson_uart.c (ttyAML: Odroid), usb/serial (ttyUSB),
# usb/class/cdc-acm.c (ttyACM: the MTi-600's USB, many autopilots' USB).
COMPANION_UARTS = {"/dev/ttyS0": "ttyS", "/dev/ttyUSB0": "ttyUSB", "/dev/ttyACM0": "ttyACM",
                   "/dev/ttyAMA0": "ttyAMA", "/dev/ttyAMA10": "ttyAMA", "/dev/ttyTHS1": "ttyTHS",
                   "/dev/ttyTCU0": "ttyTCU", "/dev/ttymxc1": "ttymxc", "/dev/ttyMSM0": "ttyMSM",
                   "/dev/ttyHS1": "ttyHS", "/dev/ttyAML0": "ttyAML"}
# groups on the same machines the service must never reach (memory, consoles' keyboard input, disks' raw I/O)
NOT_SERIAL = ["mem", "input", "misc", "cpu/msr", "ptm", "pts", "hidraw", "watchdog", "bsg"]


def _allowed(group: str) -> bool:
    import fnmatch
    pats = [v.split()[0] for v in _unit()["Service.DeviceAllow"]]
    return any(p.startswith("char-") and fnmatch.fnmatchcase(group, p[len("char-"):]) for p in pats)


@pytest.mark.parametrize("node, group", sorted(COMPANION_UARTS.items()))
def test_the_unit_reaches_the_uarts_companion_computers_use(node: str, group: str) -> None:
    """A Raspberry Pi's /dev/ttyAMA0 or a Jetson's /dev/ttyTHS1 must not be refused by DevicePolicy=closed."""
    assert _unit()["Service.DevicePolicy"] == ["closed"]
    assert _allowed(group), f"{node} (device group {group}) is not in the unit's DeviceAllow"


@pytest.mark.parametrize("group", NOT_SERIAL)
def test_the_unit_reaches_nothing_but_serial_devices(group: str) -> None:
    assert not _allowed(group), f"DeviceAllow lets the service open {group} devices"
    for v in _unit()["Service.DeviceAllow"]:
        spec, mode = v.split()
        assert mode == "rw" and spec.startswith("char-tty") and "*" not in spec, v


def test_a_serial_device_of_this_machine_is_in_an_allowed_group() -> None:
    """The real check on a real node: this machine's serial ports, looked up by their major number in
    /proc/devices the way systemd resolves char-GROUP when the unit starts."""
    import os
    import stat
    nodes = [p for p in sorted(Path("/dev").glob("tty[A-Z]*")) if p.exists()]
    if not nodes or not Path("/proc/devices").exists():
        pytest.skip("no /dev/tty<X> serial node or no /proc/devices on this machine")
    groups: dict[int, list[str]] = {}
    in_char = False
    for line in Path("/proc/devices").read_text().splitlines():
        if line.startswith("Character devices"):
            in_char = True
            continue
        if line.startswith("Block devices"):
            break
        parts = line.split()
        if in_char and len(parts) == 2 and parts[0].isdigit():
            groups.setdefault(int(parts[0]), []).append(parts[1])
    checked = 0
    for p in nodes:
        st = os.stat(p)
        if not stat.S_ISCHR(st.st_mode):
            continue
        names = groups.get(os.major(st.st_rdev), [])
        want = next((g for n, g in COMPANION_UARTS.items() if p.name.rstrip("0123456789") == Path(n).name.rstrip(
            "0123456789")), None)
        if want is None:
            continue
        assert want in names, f"{p}: major {os.major(st.st_rdev)} is {names} in /proc/devices, expected {want}"
        assert _allowed(want)
        checked += 1
    if checked == 0:
        pytest.skip("no serial node of a known class on this machine")
