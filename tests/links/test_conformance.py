"""One conformance suite, every link: CAN on python-can virtual, CAN through the slcan hub subprocess,
signed MAVLink 2 on real UDP sockets.

The cases live once, in :class:`LinkConformance` (and :class:`SignedLinkConformance`
for what only a signed link can be asked); each transport is a small subclass that
builds its :class:`~tests.links.harness.Harness`. The openpilot safety-test pattern.
"""

from __future__ import annotations

import itertools
import os
import random
import time
from collections.abc import Iterator

import pytest

from onboard.contract.messages import KINDS, DriveCommand, TruckState, stale_after_s
from onboard.links.base import Link, Role
from onboard.links.can_link import CanLink
from onboard.links.errors import Reason
from onboard.links.mavlink_codec import MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_link import MavlinkLink

from .harness import (
    SAMPLES,
    CanHarness,
    Harness,
    MavlinkHarness,
    SlcanHubProcess,
    assert_same_message,
    collect,
    free_port_offset,
    quiesce,
)

CMD = SAMPLES[DriveCommand]
_channels = itertools.count()


def _others_zero(link: Link, *reasons: Reason) -> None:
    extra = {r.value: n for r, n in link.stats.rejected.items() if n and r not in reasons}
    assert not extra, f"unexpected rejects {extra}"


class LinkConformance:
    """What every link must do. Subclasses provide ``make_harness``."""

    h: Harness

    def make_harness(self, request: pytest.FixtureRequest) -> Harness:
        raise NotImplementedError

    @pytest.fixture(autouse=True)
    def _harness(self, request: pytest.FixtureRequest) -> Iterator[None]:
        self.h = self.make_harness(request)
        yield
        self.h.close()

    @pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
    def test_round_trip_every_kind(self, kind: type) -> None:
        tx, rx = self.h.pair(kind)
        msg = SAMPLES[kind]
        tx.send(msg)
        got = rx.recv(2.0)
        assert_same_message(msg, got)
        assert rx.stats.delivered == 1 and rx.stats.rejected_total == 0
        assert rx.is_fresh(kind, 1) and not rx.is_fresh(kind, 7)
        assert rx.recv(0.05) is None  # exactly once

    def test_many_in_order(self) -> None:
        tx, rx = self.h.pair(TruckState)
        sent = [TruckState(1, 0.5 * i, 0.0, 0.0, 0.1, i, False, True, i, 1) for i in range(40)]
        for m in sent:
            tx.send(m)
        got = collect(rx, lambda: rx.stats.delivered >= len(sent))
        assert [m.delivered for m in got] == list(range(40))  # type: ignore[attr-defined]
        assert rx.stats.rejected_total == 0

    def test_backlog_read_whole(self) -> None:
        """``recv_backlog`` reads on while messages keep coming (here, while a burst is still on its way
        or in the reader's hands), stops once the link is quiet, and returns [] from an idle link."""
        tx, rx = self.h.pair(TruckState)
        sent = [TruckState(1, 0.5 * i, 0.0, 0.0, 0.1, i, False, True, i, 1) for i in range(40)]
        for m in sent:
            tx.send(m)
        got = rx.recv_backlog(1000, quiet_s=0.25, max_s=10.0)
        assert [m.delivered for m in got] == list(range(40))  # type: ignore[attr-defined]
        t0 = time.monotonic()
        assert rx.recv_backlog(1000, quiet_s=0.05, max_s=10.0) == []
        assert time.monotonic() - t0 < 1.0  # it waited for quiet, not for max_s
        for m in sent[:5]:
            tx.send(m)
        assert len(rx.recv_backlog(3, quiet_s=0.25, max_s=10.0)) == 3  # at most the limit; the rest stays
        assert len(collect(rx, lambda: rx.stats.delivered >= 45)) == 2

    def test_bad_crc_rejected_then_recovers(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        for unit in self.h.wire(tx, CMD):
            self.h.inject(tx, self.h.corrupt(unit))
        assert collect(rx, lambda: rx.stats.rejected[Reason.BAD_CRC] >= 1) == []
        assert rx.stats.rejected[Reason.BAD_CRC] == 1
        _others_zero(rx, Reason.BAD_CRC)
        tx.send(CMD)  # the counter stepped by 2: a lost frame, within the allowed gap
        assert_same_message(CMD, rx.recv(2.0))

    def test_forged_origin_rejected(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        reason = self.h.forge_reason
        for unit in self.h.forge(tx, CMD):
            self.h.inject(tx, unit)
        assert collect(rx, lambda: rx.stats.rejected[reason] >= 1) == []
        assert rx.stats.rejected[reason] == 1
        _others_zero(rx, reason)

    def test_counter_jump_rejected_then_resyncs(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        tx.send(CMD)
        assert rx.recv(2.0) is not None
        self.h.skip(tx, self.h.max_delta + 2)
        tx.send(CMD)
        assert collect(rx, lambda: rx.stats.rejected[Reason.COUNTER_JUMP] >= 1) == []
        tx.send(CMD)
        assert_same_message(CMD, rx.recv(2.0))
        assert rx.stats.rejected[Reason.COUNTER_JUMP] == 1
        _others_zero(rx, Reason.COUNTER_JUMP)

    def test_gap_within_limit_accepted(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        tx.send(CMD)
        assert rx.recv(2.0) is not None
        self.h.skip(tx, self.h.max_delta - 1)  # the next step is exactly max_delta
        tx.send(CMD)
        assert_same_message(CMD, rx.recv(2.0))
        assert rx.stats.rejected_total == 0

    def test_replay_rejected(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        units = self.h.wire(tx, CMD)
        for unit in units:
            self.h.inject(tx, unit)
        assert_same_message(CMD, rx.recv(2.0))
        for unit in units:
            self.h.inject(tx, unit)
        assert collect(rx, lambda: rx.stats.rejected[Reason.REPLAY] >= 1) == []
        assert rx.stats.rejected[Reason.REPLAY] == 1
        _others_zero(rx, Reason.REPLAY)

    def test_stale_message_rejected(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        tx.send(CMD)
        assert self.h.queued(rx)
        time.sleep(stale_after_s(DriveCommand) + 0.15)  # the frame waits on the receiver's side
        assert rx.recv(0.5) is None
        assert rx.stats.rejected[Reason.STALE] == 1
        _others_zero(rx, Reason.STALE)
        tx.send(CMD)
        assert_same_message(CMD, rx.recv(2.0))

    def test_freshness_expires(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        tx.send(CMD)
        assert rx.recv(2.0) is not None
        assert rx.is_fresh(DriveCommand, 1)
        assert not rx.is_fresh(DriveCommand, 1, now=time.monotonic() + stale_after_s(DriveCommand) + 0.01)

    def test_unknown_id_spam_counted_and_real_frames_pass(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        n, chunk = 3000, 300
        units = self.h.spam(n, random.Random(7))
        per_unit = n // len(units)
        for i in range(0, len(units), chunk // per_unit):
            for unit in units[i : i + chunk // per_unit]:
                self.h.inject(tx, unit)
            expected = min(n, (i + chunk // per_unit) * per_unit)
            assert collect(rx, lambda e=expected: rx.stats.rejected[Reason.UNKNOWN_ID] >= e, 10.0) == []
        assert rx.stats.rejected[Reason.UNKNOWN_ID] == n
        _others_zero(rx, Reason.UNKNOWN_ID)
        tx.send(CMD)
        assert_same_message(CMD, rx.recv(2.0))

    def test_flood_cannot_hang_a_poll(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        per_unit = self.h.spam_frames_per_unit
        for unit in self.h.spam(3 * Link.DRAIN_BUDGET * per_unit, random.Random(3)):
            self.h.inject(tx, unit)
        time.sleep(0.3)
        t0 = time.perf_counter()
        assert rx.recv(0.0) is None  # returns after a bounded drain, with frames still queued
        assert time.perf_counter() - t0 < 1.0
        assert 0 < rx.stats.frames <= Link.DRAIN_BUDGET * per_unit
        quiesce(rx)
        assert rx.stats.rejected[Reason.UNKNOWN_ID] > Link.DRAIN_BUDGET * per_unit
        _others_zero(rx, Reason.UNKNOWN_ID)

    def test_not_addressed_is_ignored_not_rejected(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        other = DriveCommand(2, 0.1, 0.0, True)
        tx.send(other)
        assert collect(rx, lambda: rx.stats.ignored >= 1) == []
        assert rx.stats.rejected_total == 0

    def test_closed_link_refuses(self) -> None:
        from onboard.links.errors import LinkClosedError

        _tx, rx = self.h.pair(DriveCommand)
        with rx:
            pass
        assert rx.closed
        with pytest.raises(LinkClosedError):
            rx.recv(0.0)
        rx.close()  # idempotent


class SignedLinkConformance(LinkConformance):
    """What only a signed link can be asked: refuse unsigned packets and MAVLink 1."""

    def _plain(self, tx: Link) -> MavlinkEncoder:
        assert isinstance(tx, MavlinkLink)
        return MavlinkEncoder(sysid=tx.encoder.sysid, compid=tx.encoder.mav.srcComponent, key=None)

    def test_unsigned_rejected(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        self.h.inject(tx, self._plain(tx).encode(CMD))
        assert collect(rx, lambda: rx.stats.rejected[Reason.UNSIGNED] >= 1) == []
        _others_zero(rx, Reason.UNSIGNED)

    def test_mavlink1_rejected(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        plain = self._plain(tx)
        target = tx.encoder.sysid
        v1 = mav.MAVLink_command_long_message(target, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        self.h.inject(tx, plain.pack(v1, mavlink1=True))
        assert collect(rx, lambda: rx.stats.rejected[Reason.MAVLINK1] >= 1) == []
        _others_zero(rx, Reason.MAVLINK1)

    def test_valid_crc_but_payload_changed_fails_signature(self) -> None:
        tx, rx = self.h.pair(DriveCommand)
        (datagram,) = self.h.wire(tx, CMD)
        assert isinstance(datagram, bytes)
        buf = bytearray(datagram)
        buf[14] ^= 0x40  # inside vx; then make the CRC right again, as an attacker without the key could
        length = buf[1]
        crc = mav.x25crc(bytes(buf[1 : 10 + length]))
        crc.accumulate(bytes((mav.mavlink_map[buf[7]].crc_extra,)))
        buf[10 + length : 12 + length] = crc.crc.to_bytes(2, "little")
        self.h.inject(tx, bytes(buf))
        assert collect(rx, lambda: rx.stats.rejected[Reason.BAD_SIGNATURE] >= 1) == []
        _others_zero(rx, Reason.BAD_SIGNATURE)


class TestCanVirtual(LinkConformance):
    def make_harness(self, request: pytest.FixtureRequest) -> Harness:
        channel = f"conformance-{next(_channels)}"
        return CanHarness("can-virtual", lambda truck, role: CanLink.open("virtual", channel, truck=truck, role=role))


class TestCanSlcanHub(LinkConformance):
    def make_harness(self, request: pytest.FixtureRequest) -> Harness:
        hub: SlcanHubProcess = request.getfixturevalue("slcan_hub")
        ports = iter(hub.ports)

        def open_link(truck: int, role: Role) -> CanLink:
            # The hub is a process on a busy machine: let a flood wait for it rather than fail the send.
            return CanLink.open("slcan", next(ports), truck=truck, role=role, send_timeout_s=5.0)

        return CanHarness("can-slcan", open_link)


SOCKETCAN_CHANNEL = os.environ.get("COOPHAUL_SOCKETCAN_CHANNEL", "")


@pytest.mark.skipif(not SOCKETCAN_CHANNEL, reason="no kernel CAN interface named: set COOPHAUL_SOCKETCAN_CHANNEL=vcan0 "
                    "(`ip link add vcan0 type vcan && ip link set vcan0 up`, or a real can0) to run the suite there")
class TestCanSocketcan(LinkConformance):
    """The same cases on a kernel CAN interface (socketcan), where the user has one: the kernel loops each frame
    back to the other sockets on the interface, so a pair of links in this process talks as two trucks do."""

    def make_harness(self, request: pytest.FixtureRequest) -> Harness:
        return CanHarness("can-socketcan",
                          lambda truck, role: CanLink.open("socketcan", SOCKETCAN_CHANNEL, truck=truck, role=role))


class TestMavlinkUdp(SignedLinkConformance):
    def make_harness(self, request: pytest.FixtureRequest) -> Harness:
        return MavlinkHarness(free_port_offset())
