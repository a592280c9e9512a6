"""MAVLink 2 framing and checks: datagrams to verified packets to messages, and back.

:class:`MavlinkEncoder` packs the packets of one message into one datagram with
pymavlink, signed (``mav.signing``) when a key is set, stamping each signature with
wall-clock time (pymavlink's default is one tick per packet from start-up), which keeps
timestamps near real time, as the MAVLink spec asks, and the one-minute rule for a new
stream meaningful.

:class:`MavlinkDecoder` checks each packet itself before pymavlink unpacks the
payload, in this order, so every drop has one reason: framing and length
(``malformed``), MAVLink 1 while signing is on (``mavlink1``), message id in the
dialect (``unknown_id``), CRC-16 with CRC_EXTRA (``bad_crc``), signature present
(``unsigned``) and valid (``bad_signature``), signing timestamp newer than the last
of its (link id, system, component) stream and, for a new stream, not more than a
minute old (``replay``), sequence number step (``replay`` on a repeat,
``counter_jump``), field values (``malformed``), multi-packet parts (``incomplete``)
and age since arrival against 10x the kind's period (``stale``). The signature is verified
before the stream timestamp moves, so a forged packet cannot poison replay
protection (pymavlink's own check updates the timestamp first).
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import time

from onboard.contract.messages import Message, stale_after_s
from onboard.links.base import Clock
from onboard.links.e2e import SequenceCheck
from onboard.links.errors import LinkDecodeError, Reason
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_keys import check_key, signing_time
from onboard.links.mavlink_mapping import MavlinkAssembler, to_packets

V1, V2 = mav.PROTOCOL_MARKER_V1, mav.PROTOCOL_MARKER_V2
SIGNED = mav.MAVLINK_IFLAG_SIGNED
SIG_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN  # link id (1) + timestamp (6) + signature (6)
NEW_STREAM_MAX_AGE_S = 60.0  # the MAVLink spec's bound for the first timestamp of a stream
DEFAULT_MAX_COUNTER_DELTA = 12  # a FirmwareStatus datagram is 4 packets: ~2 lost datagrams tolerated
SEQUENCE_RESET_S = 1.0  # a sender silent this long starts a new sequence
_MAGICS = (V1, V2)


class MavlinkEncoder:
    """Packs messages for one (system, component) as one link id; keeps pymavlink's seq and signing state."""

    def __init__(
        self,
        *,
        sysid: int,
        compid: int,
        key: bytes | None,
        link_id: int = 0,
        wall_clock: Clock = time.time,
        clock: Clock = time.monotonic,
    ) -> None:
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.sysid = sysid
        self._wall = wall_clock
        self._clock = clock
        self._t0 = clock()
        self._last_ms = -1
        if key is not None:
            self.mav.signing.secret_key = check_key(key)
            self.mav.signing.link_id = link_id
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_time(wall_clock())

    @property
    def signed(self) -> bool:
        return bool(self.mav.signing.sign_outgoing)

    def time_boot_ms(self) -> int:
        """Milliseconds since this encoder started, strictly increasing (TruckState halves pair by it)."""
        ms = max(int((self._clock() - self._t0) * 1000), self._last_ms + 1) & 0xFFFF_FFFF
        self._last_ms = ms
        return ms

    def pack(self, m: mav.MAVLink_message, *, mavlink1: bool = False) -> bytes:
        """One packet; ``mavlink1`` forces a (never signed) MAVLink 1 frame, for tests and old tools."""
        s = self.mav.signing
        if s.sign_outgoing:
            s.timestamp = max(s.timestamp, signing_time(self._wall()))
        buf = m.pack(self.mav, force_mavlink1=mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)

    def encode(self, msg: Message, *, heartbeat: bool = True) -> bytes:
        """The datagram carrying ``msg`` (raises LinkEncodeError naming the field that cannot go); ``heartbeat``
        False leaves a FirmwareStatus's HEARTBEAT out (:class:`~onboard.links.mavlink_mapping.FirmwareBeat`)."""
        packets = to_packets(
            msg,
            sysid=self.sysid,
            compid=self.mav.srcComponent,
            time_boot_ms=self.time_boot_ms(),
            time_usec=int(self._wall() * 1e6),
            heartbeat=heartbeat,
        )
        return b"".join(self.pack(p) for p in packets)

    def heartbeat(self, mav_type: int, autopilot: int = mav.MAV_AUTOPILOT_INVALID) -> bytes:
        return self.pack(mav.MAVLink_heartbeat_message(mav_type, autopilot, 0, 0, mav.MAV_STATE_ACTIVE, 3))


def split_datagram(datagram: bytes) -> list[bytes]:
    """Cut a UDP datagram into candidate packets by their length fields; garbage runs come out as one piece."""
    if not datagram:
        return [datagram]  # an empty datagram is one malformed packet, counted like any other
    out: list[bytes] = []
    i, n = 0, len(datagram)
    while i < n:
        b = datagram[i]
        if b == V2 and n - i >= 3:
            total = 12 + datagram[i + 1] + (SIG_LEN if datagram[i + 2] & SIGNED else 0)
        elif b == V1 and n - i >= 2:
            total = 8 + datagram[i + 1]
        elif b in _MAGICS:
            total = n - i
        else:
            j = min((k for k in (datagram.find(V1, i + 1), datagram.find(V2, i + 1)) if k >= 0), default=n)
            out.append(datagram[i:j])
            i = j
            continue
        out.append(datagram[i : i + total])
        i += total
    return out


class MavlinkDecoder:
    """Checks and decodes packets for one receiving node (it holds replay, sequence and part state).

    ``key`` None turns signing off: unsigned and MAVLink 1 packets are then accepted
    (for stock tools without the key) and signatures are not checked. With a key,
    only signed MAVLink 2 packets pass.

    A packet's age is measured from ``arrival`` (the kernel's receive time, given by
    the link), not from its signing timestamp: stock senders (pymavlink, MAVProxy)
    advance that timestamp by one tick per packet, so it drifts behind wall time and
    would make every stock packet look stale. The timestamp guards against replay only.
    """

    def __init__(
        self,
        *,
        key: bytes | None,
        local_truck: int | None = None,
        max_counter_delta: int | None = DEFAULT_MAX_COUNTER_DELTA,
        wall_clock: Clock = time.time,
    ) -> None:
        self.key = None if key is None else check_key(key)
        self.sequence = SequenceCheck(256, max_counter_delta)
        self.assembler = MavlinkAssembler(local_truck)
        self._wall = wall_clock
        self._streams: dict[tuple[int, int, int], int] = {}
        self._mav = mav.MAVLink(None)  # unpacks payloads; its own signing stays off
        self._crc_fmt = struct.Struct("<H")

    packets = staticmethod(split_datagram)

    def decode_packet(self, pkt: bytes, arrival: float | None = None) -> Message | None:
        """Check one packet; the message it completes, ``None`` (a part, or nothing mapped), or LinkDecodeError."""
        n = len(pkt)
        if n < 8:
            raise LinkDecodeError(Reason.MALFORMED, f"{n}-byte packet")
        magic = pkt[0]
        if magic == V2:
            if n < 12:
                raise LinkDecodeError(Reason.MALFORMED, "truncated MAVLink 2 header")
            length, flags = pkt[1], pkt[2]
            if flags & ~SIGNED:
                raise LinkDecodeError(Reason.MALFORMED, f"unknown incompat flags 0x{flags:02x}")
            signed = bool(flags & SIGNED)
            if n != 12 + length + (SIG_LEN if signed else 0):
                raise LinkDecodeError(Reason.MALFORMED, f"length {n} != header's {length}")
            seq, sysid, compid = pkt[4], pkt[5], pkt[6]
            msgid = pkt[7] | pkt[8] << 8 | pkt[9] << 16
            crc_end = 10 + length
        elif magic == V1:
            if self.key is not None:
                raise LinkDecodeError(Reason.MAVLINK1, "MAVLink 1 cannot be signed")
            length = pkt[1]
            if n != 8 + length:
                raise LinkDecodeError(Reason.MALFORMED, f"length {n} != header's {length}")
            signed = False
            seq, sysid, compid, msgid = pkt[2], pkt[3], pkt[4], pkt[5]
            crc_end = 6 + length
        else:
            raise LinkDecodeError(Reason.MALFORMED, f"no MAVLink magic (0x{magic:02x})")
        msgtype = mav.mavlink_map.get(msgid)
        if msgtype is None:
            raise LinkDecodeError(Reason.UNKNOWN_ID, f"message id {msgid}")
        crc = mav.x25crc(pkt[1:crc_end])
        crc.accumulate(bytes((msgtype.crc_extra,)))
        if crc.crc != self._crc_fmt.unpack_from(pkt, crc_end)[0]:
            raise LinkDecodeError(Reason.BAD_CRC, f"{msgtype.msgname} from {sysid}/{compid}")
        if sysid == 0:
            raise LinkDecodeError(Reason.MALFORMED, "system id 0 cannot send")
        now = self._wall()
        if self.key is not None:
            if not signed:
                raise LinkDecodeError(Reason.UNSIGNED, f"{msgtype.msgname} from {sysid}/{compid}")
            self._verify(self.key, pkt, sysid, compid, now)
        # With signing, the timestamp already refused replays: a repeated seq is a restarted sender.
        self.sequence.check((sysid, compid), seq, now, SEQUENCE_RESET_S, repeat_is_replay=self.key is None)
        try:
            m = self._mav.decode(bytearray(pkt))
        except (mav.MAVError, struct.error, ValueError, TypeError, IndexError) as err:
            raise LinkDecodeError(Reason.MALFORMED, f"{msgtype.msgname}: {err}") from err
        received = now if arrival is None else arrival
        msg = self.assembler.feed(m, sysid, compid, received)
        if msg is not None and now - received > stale_after_s(type(msg)):
            self.assembler.refuse_stale(msg)
            raise LinkDecodeError(Reason.STALE, f"{type(msg).__name__} {now - received:.3f} s old")
        return msg

    def _verify(self, key: bytes, pkt: bytes, sysid: int, compid: int, now: float) -> None:
        """Check the signature, then that the timestamp moves its stream forward."""
        digest = hashlib.sha256(key + pkt[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, pkt[-6:]):
            raise LinkDecodeError(Reason.BAD_SIGNATURE, f"from {sysid}/{compid}")
        link_id = pkt[-13]
        ts = int.from_bytes(pkt[-12:-6], "little")
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        if last is not None and ts <= last:
            raise LinkDecodeError(Reason.REPLAY, f"timestamp {ts} <= {last} on stream {stream}")
        if last is None and ts < signing_time(now - NEW_STREAM_MAX_AGE_S):
            raise LinkDecodeError(Reason.REPLAY, f"new stream {stream} starts more than a minute old")
        self._streams[stream] = ts
