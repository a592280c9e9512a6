"""python-can's slcan adapter, reading the serial port a chunk at a time.

python-can 4.6's ``slcanBus._read`` takes the port one byte per ``read(1)``: a select and a read for each of
the ~22 bytes of a frame, and a wake-up every millisecond (its serial timeout) while the bus is quiet. Every
runtime and the simulated firmware read every frame on the bus, so on the SIL's two cores that was a third of
the CPU the CAN SIL spent (BENCHMARKS.md, "The decision in the loop over CAN"). :class:`SlcanBus` reads what
the port holds in one call and keeps the rest of a line for the next; upstream has merged the same change
(python-can #2028), not yet released. Everything else, the frame syntax included, is python-can's.
"""

from __future__ import annotations

import serial
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

from onboard.links.slcan_hub import FRAME_COMMANDS, valid_frame_line

# an slcan line ends with CR (a frame, or OK) or BEL (the adapter refused a command)
TERMINATORS = (b"\r", b"\a")
# lines python-can parses as frames: ours, and CANDapter's "x" for an extended one
PARSED_AS_FRAMES = FRAME_COMMANDS + b"x"
# how long one read waits for the first byte of a line: the CAN link's reader polls its stop flag this often
READ_TIMEOUT_S = 0.05


def line_end(buf: bytes | bytearray) -> int:
    """Length of the first whole slcan line in ``buf``, its terminator included; 0 if there is none yet."""
    ends = [i for i in (buf.find(t) for t in TERMINATORS) if i >= 0]
    return min(ends) + 1 if ends else 0


class SlcanBus(slcanBus):
    """``can.interfaces.slcan.slcanBus`` with a reader that takes whatever the port holds in one read. The
    serial timeout defaults to :data:`READ_TIMEOUT_S` instead of 1 ms: it bounds only the wait for a first
    byte, which returns as soon as one comes. A frame line that is not well formed (noise on the serial line: bad
    hex, a wrong length) is dropped and counted in :attr:`malformed_lines`, where python-can's parser would raise
    and end the bus."""

    def __init__(self, channel: str, *, timeout: float = READ_TIMEOUT_S, **kwargs: object) -> None:
        self.malformed_lines = 0
        super().__init__(channel, timeout=timeout, **kwargs)  # type: ignore[arg-type]

    def _read(self, timeout: float | None) -> str | None:
        deadline = serial.Timeout(timeout)
        buf, port = self._buffer, self.serialPortOrig
        with error_check("Could not read from serial device"):
            while True:
                n = line_end(buf)
                if n:
                    raw = bytes(buf[:n])
                    del buf[:n]
                    if raw[0] in PARSED_AS_FRAMES and not valid_frame_line(raw[:-1]):
                        self.malformed_lines += 1
                        continue
                    return raw.decode("ascii", errors="replace")
                chunk = port.read(max(1, port.in_waiting))  # what is there; else wait for one byte
                if chunk:
                    buf.extend(chunk)
                elif deadline.expired():
                    return None
