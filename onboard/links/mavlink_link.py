"""The MAVLink link: :class:`Link` over signed MAVLink 2 on UDP, with the port plan of DESIGN.md.

One :class:`MavlinkLink` is one UDP socket with one :class:`Side`:

==========  =========================  ==============================  ==========  ========
side        binds (default ports)      sends to                        sys/comp    role
==========  =========================  ==============================  ==========  ========
FIRMWARE    firmware_base + truck      every address that sent it a    truck+1/1   FIRMWARE
            (14600 + id)               verified packet lately (udpin)
RUNTIME     an ephemeral port          firmware_base + truck           truck+1/191 RUNTIME
PEER        peer_base + truck          peer_base + p for every peer,   truck+1/191 RUNTIME
            (14700 + id)               and gcs (14550)
MONITOR     gcs (14550)                peer_base + p for every peer    255/190     MONITOR
==========  =========================  ==============================  ==========  ========

So a truck's runtime holds two links (RUNTIME to its firmware, PEER to the fleet),
peers exchange TruckState directly with no central node, and a ground station on
14550 sees every truck. The runtime and peer links sign with different link ids
(0 and 1), so their timestamp streams never collide at a shared receiver.
Everything binds and sends to ``ports.host`` (127.0.0.1 unless a user sets it).
"""

from __future__ import annotations

import random
import socket
import struct
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import ClassVar

from onboard.contract.messages import FirmwareStatus, Message
from onboard.links.base import Link, Role
from onboard.links.errors import LinkInitError, LinkSendError, Reason
from onboard.links.mavlink_codec import DEFAULT_MAX_COUNTER_DELTA, MavlinkDecoder, MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_mapping import (
    AUTOPILOT,
    GCS_COMPID,
    GCS_SYSID,
    MAX_TRUCK,
    ONBOARD,
    CommandSeen,
    FirmwareBeat,
)
from onboard.links.signature_watch import SignatureTally

# Kernel receive timestamps (Linux SO_TIMESTAMPNS): a datagram's age counts from when it arrived,
# not from when recv() got to it. Python does not export the constant; elsewhere we stamp at recv().
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@qq")


class Side(StrEnum):
    """Which end of which conversation a MAVLink link is (see the module table)."""

    FIRMWARE = "firmware"
    RUNTIME = "runtime"
    PEER = "peer"
    MONITOR = "monitor"


@dataclass(frozen=True)
class MavlinkPorts:
    """The UDP port plan (DESIGN.md); tests shift it with :meth:`shifted` so parallel runs don't collide."""

    host: str = "127.0.0.1"
    firmware_base: int = 14600
    peer_base: int = 14700
    gcs: int = 14550

    def firmware(self, truck: int) -> int:
        return self.firmware_base + truck

    def peer(self, truck: int) -> int:
        return self.peer_base + truck

    def shifted(self, offset: int) -> MavlinkPorts:
        return replace(
            self, firmware_base=self.firmware_base + offset, peer_base=self.peer_base + offset, gcs=self.gcs + offset
        )


def free_port_offset(trucks: int, rng: random.Random | None = None, prefer: int | None = None,
                     gcs: bool = True) -> int:
    """An offset for :class:`MavlinkPorts` whose ports for ``trucks`` trucks are all free on 127.0.0.1 now:
    ``prefer`` where they are (0: the DESIGN.md ports), else one at random. ``gcs`` False leaves the
    ground-station port out of the check at ``prefer``: a ground station already listening there is
    what the trucks send to, not a clash."""
    if prefer is not None and _ports_free(prefer, trucks, gcs):
        return prefer
    rng = rng or random.Random()
    for _ in range(200):
        off = rng.randrange(1_000, 17_000)  # every port stays below Linux's ephemeral range (32768+)
        if _ports_free(off, trucks):
            return off
    raise LinkInitError("no free UDP port range on 127.0.0.1")


def _ports_free(offset: int, trucks: int, gcs: bool = True) -> bool:
    ports = MavlinkPorts().shifted(offset)
    wanted = [ports.firmware(t) for t in range(trucks)] + [ports.peer(t) for t in range(trucks)]
    wanted += [ports.gcs] if gcs else []
    socks: list[socket.socket] = []
    try:
        for p in wanted:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", p))
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()
    return True


@dataclass(frozen=True)
class _SidePlan:
    role: Role
    compid: int
    link_id: int
    heartbeat: tuple[int, int] | None  # (MAV_TYPE, MAV_AUTOPILOT) of the link's own HEARTBEAT


_PLANS: dict[Side, _SidePlan] = {
    # The firmware's HEARTBEAT goes with a FirmwareStatus (FirmwareBeat); it adds none of its own.
    Side.FIRMWARE: _SidePlan(Role.FIRMWARE, AUTOPILOT, 0, None),
    Side.RUNTIME: _SidePlan(Role.RUNTIME, ONBOARD, 0, (mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID)),
    # A ground station lists each truck as a rover from this heartbeat.
    Side.PEER: _SidePlan(Role.RUNTIME, ONBOARD, 1, (mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_GENERIC)),
    Side.MONITOR: _SidePlan(Role.MONITOR, GCS_COMPID, 2, (mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID)),
}


class MavlinkLink(Link):
    """One side of a MAVLink 2 conversation over UDP; signed when given a key."""

    guarantees: ClassVar[str] = (
        "Delivers each accepted message at most once; UDP may lose or reorder datagrams (loopback does "
        "neither in practice) and a message never spans datagrams, so it arrives whole or not at all. "
        "With a key: only signed MAVLink 2 from holders of the key is accepted (HMAC-SHA256, 48 bits) and "
        "replays are refused by the signing timestamp of each (link id, system, component) stream. "
        "Without a key (signing off, for stock tools): CRC and sequence checks only. Either way a sequence "
        "step above max_counter_delta (or, unsigned, a repeat) is rejected, and a message older than 10x "
        "its period since it reached the kernel is stale. Rejects are counted, never raised. No "
        "retransmission and no acknowledgement."
    )

    def __init__(
        self,
        side: Side,
        *,
        truck: int | None,
        key: bytes | None,
        peers: Iterable[int] = (),
        ports: MavlinkPorts | None = None,
        max_counter_delta: int | None = DEFAULT_MAX_COUNTER_DELTA,
        heartbeat_period_s: float | None = 1.0,
        reply_ttl_s: float = 5.0,
        rcvbuf_bytes: int = 1 << 21,
    ) -> None:
        """``truck`` is required except for MONITOR; ``peers`` are the fleet's truck ids (own id skipped).

        ``key`` None turns signing off (accept unsigned, send unsigned). A
        HEARTBEAT goes out with the first message after every
        ``heartbeat_period_s`` (None: never), as MAVLink nodes are expected to send.
        A FIRMWARE link answers every address that sent it a verified packet in the
        last ``reply_ttl_s`` (its runtime, and a ground station while it is active).
        """
        plan = _PLANS[side]
        if side is not Side.MONITOR and (truck is None or not 0 <= truck <= MAX_TRUCK):
            raise LinkInitError(f"MAVLink {side.value} link: truck must be 0..{MAX_TRUCK}, got {truck!r}")
        super().__init__(truck=truck, role=plan.role)
        self.side = side
        self.ports = ports or MavlinkPorts()
        self.peers = tuple(sorted({int(p) for p in peers} - ({truck} if truck is not None else set())))
        sysid = GCS_SYSID if side is Side.MONITOR else int(truck) + 1  # type: ignore[arg-type]
        self.encoder = MavlinkEncoder(sysid=sysid, compid=plan.compid, key=key, link_id=plan.link_id)
        self.decoder = MavlinkDecoder(
            key=key,
            local_truck=truck if side is Side.FIRMWARE else None,
            max_counter_delta=max_counter_delta,
        )
        self.unrouted = 0  # datagrams a FIRMWARE link had nobody to send to yet
        self.signatures = SignatureTally()  # per sender, for onboard.links.signature_watch
        self.reply_ttl_s = reply_ttl_s
        self._heartbeat = plan.heartbeat
        self._heartbeat_period = heartbeat_period_s
        self._last_heartbeat = -float("inf")
        self._beat = FirmwareBeat(heartbeat_period_s) if side is Side.FIRMWARE and heartbeat_period_s else None
        self._heard_by: set[tuple[str, int]] = set()  # who the firmware's last status went to
        self._replies: dict[tuple[str, int], float] = {}
        self._destinations = self._plan_destinations()
        self._sock = self._open_socket(rcvbuf_bytes, (self.ports.host, self._bind_port()))
        self.address: tuple[str, int] = self._sock.getsockname()[:2]

    # -- construction helpers, one per side ----------------------------------------------------------
    @classmethod
    def firmware(cls, truck: int, key: bytes | None, **kw: object) -> MavlinkLink:
        """The firmware of ``truck``: listens on firmware_base + truck, answers its runtime."""
        return cls(Side.FIRMWARE, truck=truck, key=key, **kw)  # type: ignore[arg-type]

    @classmethod
    def runtime(cls, truck: int, key: bytes | None, **kw: object) -> MavlinkLink:
        """The runtime's link to its own firmware."""
        return cls(Side.RUNTIME, truck=truck, key=key, **kw)  # type: ignore[arg-type]

    @classmethod
    def peer(cls, truck: int, peers: Iterable[int], key: bytes | None, **kw: object) -> MavlinkLink:
        """The runtime's link to the fleet: TruckState to every peer and the ground station."""
        return cls(Side.PEER, truck=truck, key=key, peers=peers, **kw)  # type: ignore[arg-type]

    @classmethod
    def monitor(cls, key: bytes | None, peers: Iterable[int] = (), **kw: object) -> MavlinkLink:
        """A ground station on the gcs port: hears every truck, may send e-stops to ``peers``."""
        return cls(Side.MONITOR, truck=None, key=key, peers=peers, **kw)  # type: ignore[arg-type]

    def _bind_port(self) -> int:
        p = self.ports
        if self.side is Side.FIRMWARE:
            return p.firmware(self.truck)  # type: ignore[arg-type]
        if self.side is Side.PEER:
            return p.peer(self.truck)  # type: ignore[arg-type]
        if self.side is Side.MONITOR:
            return p.gcs
        return 0

    def _plan_destinations(self) -> list[tuple[str, int]]:
        p = self.ports
        if self.side is Side.RUNTIME:
            return [(p.host, p.firmware(self.truck))]  # type: ignore[arg-type]
        if self.side is Side.PEER:
            return [(p.host, p.peer(t)) for t in self.peers] + [(p.host, p.gcs)]
        if self.side is Side.MONITOR:
            return [(p.host, p.peer(t)) for t in self.peers]
        return []

    def _open_socket(self, rcvbuf_bytes: int, address: tuple[str, int]) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            if _SO_TIMESTAMPNS is not None:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            sock.bind(address)
        except OSError as err:
            sock.close()
            host, port = address
            raise LinkInitError(f"MAVLink {self.side.value} link: cannot bind udp {host}:{port}: {err}") from err
        return sock

    # -- Link ----------------------------------------------------------------------------------------
    def destinations(self) -> list[tuple[str, int]]:
        if self.side is Side.FIRMWARE:
            horizon = time.monotonic() - self.reply_ttl_s
            return [a for a, seen in self._replies.items() if seen >= horizon]
        return list(self._destinations)

    def _send(self, msg: Message) -> None:
        if self._beat is not None and isinstance(msg, FirmwareStatus):
            heard_by = set(self.destinations())
            joined, self._heard_by = bool(heard_by - self._heard_by), heard_by
            beat = bool(heard_by) and self._beat.due(msg, time.monotonic(), joined)
            self.send_raw(self.encoder.encode(msg, heartbeat=beat))
            return
        heartbeat = b""
        if self._heartbeat and self._heartbeat_period is not None:
            now = time.monotonic()
            if now - self._last_heartbeat >= self._heartbeat_period:
                self._last_heartbeat = now
                heartbeat = self.encoder.heartbeat(*self._heartbeat)
        # Packed in wire order: signing timestamps and sequence numbers must rise along the datagram.
        self.send_raw(heartbeat + self.encoder.encode(msg))

    def send_packets(self, packets: Iterable[mav.MAVLink_message]) -> None:
        """Send standard MAVLink messages outside the mapping (a firmware's telemetry and COMMAND_ACKs for a
        ground station) in one datagram, signed and sequenced like the link's own."""
        self.send_raw(b"".join(self.encoder.pack(p) for p in packets))

    def take_commands(self) -> list[CommandSeen]:
        """FIRMWARE: the COMMAND_LONGs addressed to this truck received since the last call, to be acked."""
        commands = self.decoder.assembler.commands
        self.decoder.assembler.commands = []
        return commands

    def send_raw(self, datagram: bytes) -> None:
        """Send bytes as one datagram to this link's destinations (tools and tests that craft packets)."""
        self._check_open()
        dests = self.destinations()
        if not dests:
            self.unrouted += 1
            return
        for dest in dests:
            try:
                self._sock.sendto(datagram, dest)
            except ConnectionRefusedError:
                pass  # an ICMP from an earlier datagram: that peer is not up yet, which a fleet tolerates
            except OSError as err:
                raise LinkSendError(
                    f"MAVLink {self.side.value} link: cannot send to {dest[0]}:{dest[1]}: {err}"
                ) from err

    def _poll(self, timeout: float | None) -> bool:
        self._sock.settimeout(timeout)
        try:
            data, anc, _flags, addr = self._sock.recvmsg(65535, 64)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return False
        except ConnectionRefusedError:
            return True  # a stale ICMP error, not data; the caller polls again
        arrival = self._arrival(anc)
        decoder = self.decoder
        passed = False
        rejected = self.stats.rejected
        for pkt in decoder.packets(data):
            bad = rejected[Reason.BAD_SIGNATURE]
            ok = self._take(lambda pkt=pkt: decoder.decode_packet(pkt, arrival))
            self.signatures.count(pkt, ok, rejected[Reason.BAD_SIGNATURE] > bad)
            passed |= ok
        if passed and self.side is Side.FIRMWARE:
            # Learned from verified packets only, so with signing nobody can divert the firmware's replies.
            self._replies[addr[:2]] = time.monotonic()
        return True

    @staticmethod
    def _arrival(anc: list[tuple[int, int, bytes]]) -> float:
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(data)
                return sec + nsec * 1e-9
        return time.time()

    def _close(self) -> None:
        self._sock.close()
