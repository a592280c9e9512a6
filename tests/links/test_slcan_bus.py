"""The slcan adapter's chunked reader (onboard.links.slcan_bus) on a real pty: whole lines out of any split of
the byte stream, a timeout when nothing comes, and a chunk per read, not a byte."""

from __future__ import annotations

import os
import threading
import time
import tty
from collections.abc import Iterator

import pytest

from onboard.links.slcan_bus import READ_TIMEOUT_S, SlcanBus, line_end


@pytest.mark.parametrize(("buf", "n"), [(b"", 0), (b"t123", 0), (b"t1230\r", 6), (b"\a", 1), (b"x\ay\r", 2),
                                        (b"t1231AA\rt12", 8)])
def test_line_end(buf: bytes, n: int) -> None:
    assert line_end(buf) == n
    assert line_end(bytearray(buf)) == n


@pytest.fixture
def adapter() -> Iterator[tuple[int, SlcanBus]]:
    """An SlcanBus on the slave end of a pty; the test writes what the adapter would send into the master."""
    master, slave = os.openpty()
    tty.setraw(master)
    bus = SlcanBus(os.ttyname(slave), sleep_after_open=0.0)
    time.sleep(0.05)
    os.read(master, 4096)  # the bus's own open commands
    yield master, bus
    bus.shutdown()
    os.close(slave)
    os.close(master)


def frame(i: int) -> bytes:
    return b"t%03X2%04X\r" % (0x100 + i, i)


def test_frames_in_one_write_and_a_line_split_across_writes(adapter: tuple[int, SlcanBus]) -> None:
    master, bus = adapter
    third = frame(3)
    os.write(master, frame(1) + frame(2) + third[:4])
    got = [bus.recv(1.0), bus.recv(1.0)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m is not None] == [(0x101, b"\x00\x01"),
                                                                                 (0x102, b"\x00\x02")]
    assert bus.recv(0.1) is None  # half a line is not a frame
    os.write(master, third[4:])
    m = bus.recv(1.0)
    assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x103, b"\x00\x03")


def test_a_line_that_trickles_in_byte_by_byte(adapter: tuple[int, SlcanBus]) -> None:
    master, bus = adapter
    line = frame(7)

    def trickle() -> None:
        for b in line:
            os.write(master, bytes([b]))
            time.sleep(0.002)

    t = threading.Thread(target=trickle)
    t.start()
    m = bus.recv(2.0)
    t.join()
    assert m is not None and m.arbitration_id == 0x107


def test_nothing_comes_times_out(adapter: tuple[int, SlcanBus]) -> None:
    _, bus = adapter
    t0 = time.monotonic()
    assert bus.recv(0.12) is None
    assert 0.1 <= time.monotonic() - t0 < 0.12 + READ_TIMEOUT_S + 0.1


def test_a_burst_is_read_in_a_few_chunks_not_a_byte_at_a_time(adapter: tuple[int, SlcanBus]) -> None:
    master, bus = adapter
    port = bus.serialPortOrig
    reads = []
    real_read = port.read

    def counted(size: int = 1) -> bytes:  # the real port's read, counted
        out = real_read(size)
        reads.append(len(out))
        return out

    port.read = counted
    burst = b"".join(frame(i) for i in range(50))
    os.write(master, burst)
    got = [bus.recv(1.0) for _ in range(50)]
    assert [m.arbitration_id for m in got if m is not None] == [0x100 + i for i in range(50)]
    assert sum(reads) == len(burst)
    assert len(reads) <= 5, reads  # python-can 4.6's own reader: one read per byte, 550 here


def test_a_malformed_frame_line_is_dropped_and_counted_not_raised(adapter: tuple[int, SlcanBus]) -> None:
    """Noise on the serial line (bad hex, a wrong length, a CANDapter 'x' line, bytes that are not ASCII) is what
    python-can's parser would raise on, ending the bus; the reader drops each such line and reads on."""
    master, bus = adapter
    os.write(master, b"t5y5\r" + b"t1238AB\r" + b"xyz\r" + b"t12\xff1AA\r" + frame(4))
    m = bus.recv(1.0)
    assert m is not None and (m.arbitration_id, bytes(m.data)) == (0x104, b"\x00\x04")
    assert bus.malformed_lines == 4
