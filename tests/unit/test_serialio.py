"""The asyncio serial transport on real pseudo-terminals (opened through pyserial by path)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from pathlib import Path

import pytest
import structlog

from companion.drivers.serialio import SerialLink, run_with_reopen


def _pty() -> tuple[int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    os.close(slave)  # the link opens it again by name, as it would /dev/ttyUSB0
    return master, name


async def _read_master(master: int, n: int, timeout_s: float = 5.0) -> bytes:
    loop = asyncio.get_running_loop()
    got = bytearray()
    done = loop.create_future()

    def on_readable() -> None:
        try:
            got.extend(os.read(master, 65536))
        except BlockingIOError:
            return
        if len(got) >= n and not done.done():
            done.set_result(None)

    os.set_blocking(master, False)
    loop.add_reader(master, on_readable)
    try:
        await asyncio.wait_for(done, timeout_s)
    finally:
        loop.remove_reader(master)
    return bytes(got)


class TestSerialLink:
    """Read with add_reader, write with back-pressure, loss detection."""

    def test_read_and_write(self) -> None:
        """Bytes from the device reach on_data with an arrival time; writes reach the device."""

        async def main() -> None:
            master, name = _pty()
            chunks: list[tuple[bytes, int]] = []
            link = await SerialLink.open(name, 115200, lambda c, t: chunks.append((c, t)))
            try:
                os.write(master, b"\xfa\xff\x30\x00\xd1")
                for _ in range(200):
                    if chunks:
                        break
                    await asyncio.sleep(0.005)
                assert b"".join(c for c, _ in chunks) == b"\xfa\xff\x30\x00\xd1"
                assert chunks[0][1] > 0
                await link.write(b"LOG BESTPOSB ONTIME 0.05\r\n")
                assert await _read_master(master, 26) == b"LOG BESTPOSB ONTIME 0.05\r\n"
            finally:
                link.close()
                os.close(master)

        asyncio.run(main())

    def test_back_pressure(self) -> None:
        """A 1 MB write larger than the pty buffer waits for the device to read, and arrives intact."""

        async def main() -> None:
            master, name = _pty()
            link = await SerialLink.open(name, 115200, lambda c, t: None, high_water=8192, low_water=1024)
            data = bytes(range(256)) * 4096
            try:
                reader = asyncio.create_task(_read_master(master, len(data), timeout_s=20.0))
                await link.write(data)
                await link.drain()
                assert link.bytes_out == len(data)
                assert await reader == data
            finally:
                link.close()
                os.close(master)

        asyncio.run(main())

    def test_write_waits_while_nobody_reads(self) -> None:
        """With the device not reading, write() blocks once high_water bytes are pending."""

        async def main() -> None:
            master, name = _pty()
            link = await SerialLink.open(name, 115200, lambda c, t: None, high_water=4096, low_water=1024)
            try:
                with pytest.raises(TimeoutError):
                    await asyncio.wait_for(link.write(bytes(1_000_000)), 0.3)
            finally:
                link.close()
                os.close(master)

        asyncio.run(main())

    def test_loss_when_device_disappears(self) -> None:
        """Closing the pty master (the cable pulled) resolves link.lost with a read error."""

        async def main() -> None:
            master, name = _pty()
            link = await SerialLink.open(name, 115200, lambda c, t: None)
            os.close(master)
            reason = await asyncio.wait_for(link.lost, 5.0)
            assert "read error" in reason or "end of file" in reason
            assert not link.is_open
            await link.write(b"ignored")  # no-op, no exception
            link.close()

        asyncio.run(main())


class TestReopen:
    """run_with_reopen survives unplug/replug and a missing device, with backoff."""

    def test_unplug_replug(self, tmp_path: Path) -> None:
        """Unplug -> lost -> open failures while absent -> reopened when the device comes back."""

        async def main() -> None:
            path = tmp_path / "ttyUSB0"
            master, name = _pty()
            path.symlink_to(name)
            counters: dict[str, int] = {}
            got = bytearray()
            sessions: list[int] = []

            async def session(link: SerialLink) -> None:
                sessions.append(1)
                await link.write(b"hello\r\n")

            task = asyncio.create_task(run_with_reopen(
                str(path), 115200, on_data=lambda c, t: got.extend(c), session=session,
                log=structlog.get_logger("test"), counters=counters, backoff_min_s=0.02, backoff_max_s=0.1,
                silence_s=30.0))  # fmt: skip
            try:
                assert await _read_master(master, 7) == b"hello\r\n"
                os.write(master, b"one")
                for _ in range(200):
                    if got:
                        break
                    await asyncio.sleep(0.005)
                # unplug: the device and its name disappear
                os.close(master)
                path.unlink()
                for _ in range(400):
                    if counters.get("open_failures", 0) >= 2:
                        break
                    await asyncio.sleep(0.005)
                assert counters["disconnects"] == 1 and counters["open_failures"] >= 2
                # replug: a new device behind the same name
                master, name = _pty()
                path.symlink_to(name)
                assert await _read_master(master, 7) == b"hello\r\n"
                os.write(master, b"two")
                for _ in range(200):
                    if bytes(got).endswith(b"two"):
                        break
                    await asyncio.sleep(0.005)
                assert bytes(got) == b"onetwo" and counters["opens"] == 2 and len(sessions) == 2
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
                os.close(master)

        asyncio.run(main())

    def test_silence_counts_as_loss(self, tmp_path: Path) -> None:
        """A port that stays silent for silence_s is closed and reopened."""

        async def main() -> None:
            master, name = _pty()
            counters: dict[str, int] = {}
            task = asyncio.create_task(run_with_reopen(
                name, 115200, on_data=lambda c, t: None, session=None, log=structlog.get_logger("test"),
                counters=counters, backoff_min_s=0.01, backoff_max_s=0.02, silence_s=0.15))  # fmt: skip
            try:
                for _ in range(300):
                    if counters.get("opens", 0) >= 2:
                        break
                    await asyncio.sleep(0.01)
                assert counters["opens"] >= 2 and counters["disconnects"] >= 1
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
                os.close(master)

        asyncio.run(main())
