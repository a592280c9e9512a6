"""End-to-end protection shared by the links: CRC-8 SAE J1850 with a data id, rolling counters.

AUTOSAR E2E profile 1 style: the CRC covers the frame's data id (so a frame put on
the wrong identifier fails) and the counter lets a receiver tell loss (a gap),
repetition (no step), a replay (behind the last) and a restarted sender apart. The
same :class:`SequenceCheck` judges CAN's counters and MAVLink's sequence numbers (8-bit
both), so both links count ``replay`` and ``counter_jump`` by one rule.
"""

from __future__ import annotations

from collections.abc import Hashable

from onboard.links.errors import LinkDecodeError, Reason

J1850_POLY = 0x1D


def _table(poly: int) -> tuple[int, ...]:
    out = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        out.append(crc)
    return tuple(out)


_J1850 = _table(J1850_POLY)


def crc8_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xor-out 0xFF); check value of b"123456789" is 0x4B."""
    table = _J1850
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


def e2e_crc(data_id: int, body: bytes | bytearray) -> int:
    """The E2E CRC of a frame: over the data id (low byte first) then the bytes after the CRC byte."""
    table = _J1850
    crc = table[0xFF ^ (data_id & 0xFF)]
    crc = table[crc ^ ((data_id >> 8) & 0xFF)]
    for b in body:
        crc = table[crc ^ b]
    return crc ^ 0xFF


class SequenceCheck:
    """Per-stream rolling-counter check: reject repeats, replays and jumps, resync after a jump or a silence.

    ``max_delta`` is the largest accepted step (1 = no frame may be lost); ``None``
    turns the jump check off (repeats are still replays). A counter behind the last (a
    step of half the modulo or more) is a replay of an older frame: refused, and the
    stream's count stays where it was, so replays cannot take a stream over. A stream
    silent for longer than ``reset_after_s`` starts afresh, so a restarted sender is
    accepted at once. After a forward jump the receiver resyncs to the new counter, so
    one fault costs one frame.
    """

    __slots__ = ("_last", "max_delta", "modulo")

    def __init__(self, modulo: int, max_delta: int | None) -> None:
        if max_delta is not None and not 1 <= max_delta < modulo:
            raise ValueError(f"max_delta must be in 1..{modulo - 1} or None, got {max_delta}")
        self.modulo = modulo
        self.max_delta = max_delta
        self._last: dict[Hashable, tuple[int, float]] = {}

    def check(
        self, key: Hashable, counter: int, now: float, reset_after_s: float, *, repeat_is_replay: bool = True
    ) -> None:
        """Accept ``counter`` for ``key`` at time ``now`` or raise ``replay`` / ``counter_jump``.

        ``repeat_is_replay`` False is for frames already proven fresh (a signed timestamp):
        a repeated counter then means a restarted sender, judged as a jump.
        """
        last = self._last.get(key)
        if last is not None and now - last[1] <= reset_after_s:
            delta = (counter - last[0]) % self.modulo
            if delta == 0 and repeat_is_replay:
                raise LinkDecodeError(Reason.REPLAY, f"counter {counter} repeated")
            if 2 * delta >= self.modulo and repeat_is_replay:
                raise LinkDecodeError(Reason.REPLAY, f"counter {counter} behind {last[0]}")
            if delta == 0 or (self.max_delta is not None and delta > self.max_delta):
                self._last[key] = (counter, now)
                raise LinkDecodeError(Reason.COUNTER_JUMP, f"counter {last[0]} -> {counter}")
        self._last[key] = (counter, now)

    def reset(self) -> None:
        self._last.clear()
