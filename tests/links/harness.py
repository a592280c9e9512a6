"""What the conformance suite needs from each link: pairs of real links, and ways to damage the wire.

A harness opens a (sender, receiver) pair for a message kind with the roles that
message really travels between (runtime -> firmware for commands, firmware ->
runtime for status, peer -> peer for states), and knows its wire well enough to
craft frames: corrupt a CRC, forge an origin, skip a counter, spam unknown ids.
The tests themselves are written once, in ``test_conformance.py``.
"""

from __future__ import annotations

import json
import math
import os
import random
import select
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import can

from onboard.contract.messages import ArmCommand, DriveCommand, EStop, FirmwareStatus, Message, PositionFix, TruckState
from onboard.links.base import Link, Role
from onboard.links.can_codec import DEFAULT_MAX_COUNTER_DELTA as CAN_MAX_DELTA
from onboard.links.can_link import CanLink
from onboard.links.can_schema import load_schema
from onboard.links.errors import Reason
from onboard.links.mavlink_codec import DEFAULT_MAX_COUNTER_DELTA as MAV_MAX_DELTA
from onboard.links.mavlink_codec import MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts
from onboard.links.mavlink_link import free_port_offset as mavlink_free_port_offset

REPO = Path(__file__).resolve().parents[2]
KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))

# One sample per kind, inside both wires' ranges and off their quantisation grids.
SAMPLES: dict[type, Message] = {
    TruckState: TruckState(1, 12.3456, -6.5432, 2.9, -0.75, 421, True, False, 3, 2),
    FirmwareStatus: FirmwareStatus(1, True, False, 0.5123, -0.2571, 11.876),
    PositionFix: PositionFix(1, 3.5071, -2.2519, 0.05),
    DriveCommand: DriveCommand(1, -0.4321, 0.3012, True),
    ArmCommand: ArmCommand(1, True),
    EStop: EStop(1, True),
}


HEADING_TOL_RAD = math.pi / 1024  # half a step of CAN's 10-bit heading


def assert_same_message(sent: Message, got: Message | None, tol: float = 2e-3) -> None:
    """Equal up to the wire's resolution: floats within ``tol`` (angles modulo 2 pi), the rest exact."""
    assert got is not None, f"nothing received for {sent}"
    assert type(got) is type(sent), f"{got} is not a {type(sent).__name__}"
    for f in fields(sent):
        a, b = getattr(sent, f.name), getattr(got, f.name)
        if isinstance(a, float) and not isinstance(a, bool):
            d = abs(a - b)
            limit = tol
            if f.name == "heading_rad":
                d = abs((a - b + math.pi) % (2 * math.pi) - math.pi)
                limit = max(tol, HEADING_TOL_RAD)
            assert d <= limit, f"{type(sent).__name__}.{f.name}: sent {a}, got {b}"
        else:
            assert a == b and type(a) is type(b), f"{type(sent).__name__}.{f.name}: sent {a!r}, got {b!r}"


def collect(link: Link, until: Callable[[], bool], timeout: float = 3.0) -> list[Message]:
    """Receive until ``until()`` holds (or ``timeout``); every message that arrived meanwhile."""
    got: list[Message] = []
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline:
        m = link.recv(0.01)
        if m is not None:
            got.append(m)
    while (m := link.recv(0.0)) is not None:
        got.append(m)
    return got


def quiesce(link: Link, quiet_s: float = 0.3, timeout: float = 10.0) -> None:
    """Receive until nothing has arrived for ``quiet_s``, so a flood cannot leak into the next test."""
    deadline = time.monotonic() + timeout
    last, since = link.stats.frames, time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - since < quiet_s:
        link.recv(0.02)
        if link.stats.frames != last:
            last, since = link.stats.frames, time.monotonic()


def free_port_offset(trucks: int = 3) -> int:
    """An offset for :class:`MavlinkPorts` whose ports for ``trucks`` trucks are all free right now."""
    return mavlink_free_port_offset(trucks)


class SlcanHubProcess:
    """``python -m onboard.links.slcan_hub`` in a subprocess; its pty paths in :attr:`ports`."""

    def __init__(self, ports: int = 4) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "onboard.links.slcan_hub", "--ports", str(ports), "--exit-with-parent"],
            stdout=subprocess.PIPE,
            cwd=REPO,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        if not ready:
            self.close()
            raise RuntimeError("slcan hub did not start")
        info = json.loads(self.proc.stdout.readline())
        self.ports: list[str] = info["ports"]

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


class Harness:
    """Base: tracks the links it opened so a test's teardown closes them all."""

    name = ""
    forge_reason = Reason.BAD_CRC
    max_delta = 1
    spam_frames_per_unit = 1

    def __init__(self) -> None:
        self.links: list[Link] = []

    def _keep(self, link: Link) -> Link:
        self.links.append(link)
        return link

    def close(self) -> None:
        for link in self.links:
            link.close()
        self.links.clear()

    # What a concrete harness provides.
    def pair(self, kind: type) -> tuple[Link, Link]:
        raise NotImplementedError

    def wire(self, tx: Link, msg: Message) -> list[object]:
        """The raw units ``tx`` would send for ``msg`` (its counters advance)."""
        raise NotImplementedError

    def inject(self, tx: Link, unit: object) -> None:
        raise NotImplementedError

    def corrupt(self, unit: object) -> object:
        """The unit with one payload bit flipped and its checksum left alone."""
        raise NotImplementedError

    def forge(self, tx: Link, msg: Message) -> list[object]:
        """Units that pass the checksum but not the origin check (wrong id / wrong key)."""
        raise NotImplementedError

    def skip(self, tx: Link, n: int) -> None:
        """Advance ``tx``'s counters by ``n`` without sending, as if n frames were lost."""
        raise NotImplementedError

    def spam(self, n: int, rng: random.Random) -> list[object]:
        """Units carrying ``n`` frames on identifiers the schema does not know."""
        raise NotImplementedError

    def queued(self, rx: Link, timeout: float = 2.0) -> bool:
        """Wait until a unit sent to ``rx`` waits on its side, stamped on arrival, unread by ``recv``.

        A sent unit may sit in the sender's kernel or the hub for a while on a loaded machine; a test of
        what the receiver does with an old unit starts its clock once the unit has reached the receiver."""
        raise NotImplementedError


# (sender role, sender truck, receiver role, receiver truck) for each kind on CAN.
_CAN_PAIRS: dict[type, tuple[Role, int, Role, int]] = {
    DriveCommand: (Role.RUNTIME, 1, Role.FIRMWARE, 1),
    ArmCommand: (Role.RUNTIME, 1, Role.FIRMWARE, 1),
    FirmwareStatus: (Role.FIRMWARE, 1, Role.RUNTIME, 1),
    PositionFix: (Role.FIRMWARE, 1, Role.RUNTIME, 1),
    TruckState: (Role.RUNTIME, 1, Role.RUNTIME, 2),
    EStop: (Role.RUNTIME, 1, Role.FIRMWARE, 2),
}


class CanHarness(Harness):
    forge_reason = Reason.BAD_CRC  # a frame moved onto another truck's id fails the data-id CRC
    max_delta = CAN_MAX_DELTA

    def __init__(self, name: str, open_link: Callable[[int, Role], CanLink]) -> None:
        super().__init__()
        self.name = name
        self._open = open_link

    def pair(self, kind: type) -> tuple[CanLink, CanLink]:
        tx_role, tx_truck, rx_role, rx_truck = _CAN_PAIRS[kind]
        tx = self._keep(self._open(tx_truck, tx_role))
        rx = self._keep(self._open(rx_truck, rx_role))
        return tx, rx  # type: ignore[return-value]

    def wire(self, tx: Link, msg: Message) -> list[object]:
        assert isinstance(tx, CanLink)
        return [can.Message(arbitration_id=a, data=d, is_extended_id=False) for a, d in tx.encoder.encode(msg)]

    def inject(self, tx: Link, unit: object) -> None:
        assert isinstance(tx, CanLink) and isinstance(unit, can.Message)
        tx.send_raw(unit)

    def corrupt(self, unit: object) -> object:
        assert isinstance(unit, can.Message)
        data = bytearray(unit.data)
        data[-1] ^= 0x10
        return can.Message(arbitration_id=unit.arbitration_id, data=data, is_extended_id=False)

    def forge(self, tx: Link, msg: Message) -> list[object]:
        return [
            can.Message(arbitration_id=u.arbitration_id ^ 0x3, data=u.data, is_extended_id=False)  # type: ignore[attr-defined]
            for u in self.wire(tx, msg)
        ]

    def queued(self, rx: Link, timeout: float = 2.0) -> bool:
        assert isinstance(rx, CanLink)
        end = time.monotonic() + timeout
        while not rx._rx._q:  # the reader thread stamps each frame as it queues it
            if time.monotonic() > end:
                return False
            time.sleep(0.002)
        return True

    def skip(self, tx: Link, n: int) -> None:
        assert isinstance(tx, CanLink)
        for arb in tx.encoder.counters:
            tx.encoder.counters[arb] = (tx.encoder.counters[arb] + n) % 16

    def spam(self, n: int, rng: random.Random) -> list[object]:
        known = load_schema().known_ids()
        unknown = [i for i in range(0x800) if i not in known]
        out: list[object] = []
        for i in range(n):
            if i % 10 == 9:
                out.append(
                    can.Message(arbitration_id=rng.randrange(1 << 29), data=rng.randbytes(8), is_extended_id=True)
                )
            else:
                arb = rng.choice(unknown)
                out.append(can.Message(arbitration_id=arb, data=rng.randbytes(rng.randrange(9)), is_extended_id=False))
        return out


class MavlinkHarness(Harness):
    name = "mavlink-udp"
    forge_reason = Reason.BAD_SIGNATURE  # a valid CRC signed with another key
    max_delta = MAV_MAX_DELTA
    spam_frames_per_unit = 10

    def __init__(self, offset: int) -> None:
        super().__init__()
        self.ports = MavlinkPorts().shifted(offset)
        self._kw = {"ports": self.ports, "heartbeat_period_s": None}

    def pair(self, kind: type) -> tuple[MavlinkLink, MavlinkLink]:
        kw = self._kw
        if kind in (DriveCommand, ArmCommand):
            tx = MavlinkLink.runtime(1, KEY, **kw)
            rx = MavlinkLink.firmware(1, KEY, **kw)
        elif kind in (FirmwareStatus, PositionFix):
            tx = MavlinkLink.firmware(1, KEY, **kw)
            rx = MavlinkLink.runtime(1, KEY, **kw)
            rx.send(DriveCommand(1, 0.0, 0.0, False))  # the firmware answers whoever spoke to it
            assert tx.recv(2.0) is not None
        else:
            tx = MavlinkLink.peer(1, [1, 2], KEY, **kw)
            rx = MavlinkLink.peer(2, [1, 2], KEY, **kw)
        self._keep(tx)
        self._keep(rx)
        return tx, rx

    def wire(self, tx: Link, msg: Message) -> list[object]:
        assert isinstance(tx, MavlinkLink)
        return [tx.encoder.encode(msg)]

    def inject(self, tx: Link, unit: object) -> None:
        assert isinstance(tx, MavlinkLink) and isinstance(unit, bytes)
        tx.send_raw(unit)

    def corrupt(self, unit: object) -> object:
        assert isinstance(unit, bytes)
        buf = bytearray(unit)
        buf[10] ^= 0x01  # first payload byte of the first packet; CRC-16 left as it was
        return bytes(buf)

    def forge(self, tx: Link, msg: Message) -> list[object]:
        assert isinstance(tx, MavlinkLink)
        forger = MavlinkEncoder(sysid=tx.encoder.sysid, compid=tx.encoder.mav.srcComponent, key=OTHER_KEY)
        forger.mav.seq = tx.encoder.mav.seq
        return [forger.encode(msg)]

    def queued(self, rx: Link, timeout: float = 2.0) -> bool:
        assert isinstance(rx, MavlinkLink)
        readable, _, _ = select.select([rx._sock], [], [], timeout)  # the kernel stamped it as it queued it
        return bool(readable)

    def skip(self, tx: Link, n: int) -> None:
        assert isinstance(tx, MavlinkLink)
        tx.encoder.mav.seq = (tx.encoder.mav.seq + n) % 256

    def spam(self, n: int, rng: random.Random) -> list[object]:
        """Ten well-framed packets per datagram, message ids the dialect lacks, from system 200."""
        out: list[object] = []
        for start in range(0, n, 10):
            datagram = b""
            for seq in range(start, min(n, start + 10)):
                msgid = rng.randrange(20000, 1 << 24)
                while msgid in mav.mavlink_map:
                    msgid = rng.randrange(20000, 1 << 24)
                payload = rng.randbytes(rng.randrange(1, 30))
                head = bytes((0xFD, len(payload), 0, 0, seq & 255, 200, 1, msgid & 255, msgid >> 8 & 255, msgid >> 16))
                datagram += head + payload + rng.randbytes(2)
            out.append(datagram)
        return out
