"""A fast, seeded fuzzer for both decoders: random, truncated, wrong-CRC and mutated inputs.

``run_fuzz(cases, seed)`` feeds each decoder ``cases`` inputs (a CAN frame, or a
UDP datagram for MAVLink) drawn from a mix of valid frames and damaged ones, on a
synthetic clock that advances 1 ms per case, so a seed gives the same counts on
any machine. An input is *rejected* if the decoder raised its
:class:`~onboard.links.errors.LinkDecodeError`, *accepted* if it passed (it may
have completed a message, counted in ``messages``), a *crash* if anything else
escaped. ``missed`` counts inputs that must be rejected (wrong CRC, truncated,
CRC-8 intact but 1-2 bits of id/payload flipped, replayed, unsigned, MAVLink 1,
re-CRC'd but unsigned-for, wrong key) and were not: it should be 0, like crashes.
"""

from __future__ import annotations

import contextlib
import math
import random
import time
from collections import Counter
from collections.abc import Callable

from onboard.contract.messages import ArmCommand, DriveCommand, EStop, FirmwareStatus, Message, PositionFix, TruckState
from onboard.links.can_codec import CanDecoder, CanEncoder
from onboard.links.can_schema import load_schema
from onboard.links.e2e import e2e_crc
from onboard.links.errors import LinkDecodeError
from onboard.links.mavlink_codec import MavlinkDecoder, MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_mapping import AUTOPILOT

T0 = 1_750_000_000.0  # synthetic wall clock start (Unix seconds)


class _Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> float:
        return self.t


def random_message(rng: random.Random, truck: int) -> Message:
    """A message of a random kind with every field inside both wires' ranges."""

    def u(lo: float, hi: float) -> float:
        return round(rng.uniform(lo, hi), 3)

    k = rng.randrange(6)
    if k == 0:
        return TruckState(
            truck, u(-500, 500), u(-500, 500), u(-math.pi, math.pi), u(-5, 5),
            rng.randrange(1000), rng.random() < 0.5, rng.random() < 0.5, rng.randrange(200), rng.randrange(8),
        )  # fmt: skip
    if k == 1:
        return FirmwareStatus(truck, rng.random() < 0.5, rng.random() < 0.1, u(-5, 5), u(-3, 3), u(6, 30))
    if k == 2:
        return PositionFix(truck, u(-500, 500), u(-500, 500), u(0, 2))
    if k == 3:
        return DriveCommand(truck, u(-3, 3), u(-0.6, 0.6), rng.random() < 0.8)
    if k == 4:
        return ArmCommand(truck, rng.random() < 0.5)
    return EStop(truck, rng.random() < 0.5)


def _flip_bits(buf: bytearray, rng: random.Random, lo: int, n_bits: int) -> None:
    for _ in range(n_bits):
        i = rng.randrange(lo, len(buf))
        buf[i] ^= 1 << rng.randrange(8)


class _Tally:
    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.reasons: Counter[str] = Counter()
        self.missed_modes: Counter[str] = Counter()

    def run(self, decode: Callable[[], int], must_reject: bool, mode: str) -> None:
        """``decode`` returns how many messages it completed, or raises."""
        self.counts["cases"] += 1
        try:
            produced = decode()
        except LinkDecodeError as err:
            self.counts["rejected"] += 1
            self.reasons[err.reason.value] += 1
            return
        except Exception:
            self.counts["crashes"] += 1
            return
        self.counts["accepted"] += 1
        self.counts["messages"] += produced
        if must_reject:
            self.counts["missed"] += 1
            self.missed_modes[mode] += 1

    def result(self) -> dict[str, object]:
        out: dict[str, object] = {k: self.counts[k] for k in ("cases", "rejected", "accepted", "crashes", "missed")}
        out["messages"] = self.counts["messages"]
        out["reasons"] = dict(sorted(self.reasons.items()))
        if self.missed_modes:
            out["missed_modes"] = dict(self.missed_modes)
        return out


_CAN_MODES = ("valid", "random", "truncated", "wrong_crc", "flipped", "recrc", "replay", "delayed")
_MAV_MODES = (
    "valid",
    "random",
    "truncated",
    "flipped",
    "recrc",
    "replay",
    "unsigned",
    "mavlink1",
    "wrong_key",
    "unknown",
)


def fuzz_can(cases: int, rng: random.Random) -> dict[str, object]:
    clock = _Clock()
    schema = load_schema()
    enc, dec = CanEncoder(schema), CanDecoder(schema, wall_clock=clock)
    tally = _Tally()
    last: tuple[int, bytes] = enc.encode(DriveCommand(0, 0.0, 0.0, False))[0]
    dec.decode(*last, clock.t)
    for _ in range(cases):
        clock.t += 0.001
        now = clock.t
        mode = rng.randrange(8)
        if mode == 0:  # valid frames of a fresh message
            frames = enc.encode(random_message(rng, rng.randrange(16)))
            last = frames[-1]

            def valid(frames: list[tuple[int, bytes]] = frames, now: float = now) -> int:
                return sum(dec.decode(a, d, now) is not None for a, d in frames)

            tally.run(valid, False, "valid")
            continue
        arb, data = last
        buf = bytearray(data)
        flags = {"extended": False, "remote": False, "fd": False, "error": False}
        must = True
        stamp = now
        if mode == 1:  # random frame, mostly on 11-bit ids, sometimes any flag
            ext = rng.random() < 0.1
            arb = rng.randrange(1 << 29) if ext else rng.randrange(0x800)
            buf = bytearray(rng.randbytes(rng.randrange(9)))
            flags = {"extended": ext, "remote": rng.random() < 0.05, "fd": rng.random() < 0.05, "error": False}
            must = False
        elif mode == 2:  # truncated
            buf = buf[: rng.randrange(len(buf))]
        elif mode == 3:  # wrong CRC byte
            buf[0] ^= rng.randrange(1, 256)
        elif mode == 4:  # 1-2 distinct bits flipped over id and payload, CRC kept: J1850 detects every such error
            for bit in rng.sample(range(11 + 8 * (len(buf) - 1)), rng.randrange(1, 3)):
                if bit < 11:
                    arb ^= 1 << bit
                else:
                    buf[1 + (bit - 11) // 8] ^= 1 << ((bit - 11) % 8)
        elif mode == 5:  # payload mutated, CRC recomputed: a well-formed frame with other content
            if len(buf) > 1:
                _flip_bits(buf, rng, 1, rng.randrange(1, 4))
            found = schema.lookup(arb)
            if found is not None:
                buf[0] = e2e_crc(found[0].data_id | found[1], buf[1:])
            must = False
        elif mode == 6:  # a fresh frame, then the case: the same frame again
            frames = enc.encode(random_message(rng, rng.randrange(16)))
            for a, d in frames:
                with contextlib.suppress(LinkDecodeError):
                    dec.decode(a, d, now)
            arb, data = last = frames[-1]
            buf = bytearray(data)
        else:  # delayed: older than any kind's stale period
            stamp = now - 20.0

        def damaged(arb: int = arb, buf: bytes = bytes(buf), stamp: float = stamp, flags: dict = flags) -> int:
            return int(dec.decode(arb, buf, stamp, **flags) is not None)

        tally.run(damaged, must, _CAN_MODES[mode])
    return tally.result()


def fuzz_mavlink(cases: int, rng: random.Random) -> dict[str, object]:
    clock = _Clock()
    key = bytes(rng.randrange(256) for _ in range(32))
    other_key = bytes(b ^ 0x5A for b in key)
    truck = 1
    enc = MavlinkEncoder(sysid=truck + 1, compid=AUTOPILOT, key=key, wall_clock=clock, clock=clock)
    plain = MavlinkEncoder(sysid=truck + 1, compid=AUTOPILOT, key=None, wall_clock=clock, clock=clock)
    forger = MavlinkEncoder(sysid=truck + 1, compid=AUTOPILOT, key=other_key, link_id=3, wall_clock=clock, clock=clock)
    dec = MavlinkDecoder(key=key, local_truck=truck, wall_clock=clock)
    tally = _Tally()
    dec_all = dec.decode_packet
    split = dec.packets
    last = enc.encode(DriveCommand(truck, 0.0, 0.0, False))
    for pkt in split(last):
        dec_all(pkt)

    def feed(datagram: bytes) -> int:
        produced, errors = 0, []
        for pkt in split(datagram):
            try:
                produced += dec_all(pkt) is not None
            except LinkDecodeError as err:
                errors.append(err)
        if errors and not produced:
            raise errors[0]
        return produced

    for _ in range(cases):
        clock.t += 0.001
        mode = rng.randrange(10)
        must = True
        if mode == 0:  # valid
            last = datagram = enc.encode(random_message(rng, truck))
            must = False
        elif mode == 1:  # random bytes, half of them behind a plausible MAVLink 2 header
            body = rng.randbytes(rng.randrange(300))
            if rng.random() < 0.5:
                body = bytes((mav.PROTOCOL_MARKER_V2, rng.randrange(256), rng.randrange(2))) + body
            datagram = body
            must = False
        elif mode == 2:  # truncated
            datagram = last[: rng.randrange(len(last))]
        elif mode == 3:  # bits flipped after the magic byte, CRC left alone
            buf = bytearray(last)
            _flip_bits(buf, rng, 1, rng.randrange(1, 4))
            datagram = bytes(buf)
        elif mode == 4:  # payload mutated and CRC recomputed: only the signature can tell
            datagram = _recrc(last, rng)
        elif mode == 5:  # replay
            datagram = last
        elif mode == 6:  # unsigned
            datagram = plain.encode(random_message(rng, truck))
        elif mode == 7:  # MAVLink 1
            datagram = plain.pack(mav.MAVLink_heartbeat_message(10, 0, 0, 0, 4, 3), mavlink1=True)
        elif mode == 8:  # signed with another key
            datagram = forger.encode(random_message(rng, truck))
        else:  # unknown message id, well framed
            msgid = rng.randrange(20000, 1 << 24)
            while msgid in mav.mavlink_map:
                msgid = rng.randrange(20000, 1 << 24)
            payload = rng.randbytes(rng.randrange(1, 40))
            datagram = bytes((0xFD, len(payload), 0, 0, 0, 200, 1, msgid & 255, msgid >> 8 & 255, msgid >> 16))
            datagram += payload + rng.randbytes(2)
        tally.run(lambda d=datagram: feed(d), must, _MAV_MODES[mode])
    return tally.result()


def _recrc(datagram: bytes, rng: random.Random) -> bytes:
    """Flip payload bits of the first packet and give it a correct CRC again (signature left as it was)."""
    buf = bytearray(datagram[: 12 + datagram[1] + (13 if datagram[2] & 1 else 0)])
    length = buf[1]
    if length:
        for _ in range(rng.randrange(1, 4)):
            buf[10 + rng.randrange(length)] ^= 1 << rng.randrange(8)
    msgid = buf[7] | buf[8] << 8 | buf[9] << 16
    crc = mav.x25crc(bytes(buf[1 : 10 + length]))
    crc.accumulate(bytes((mav.mavlink_map[msgid].crc_extra,)))
    buf[10 + length : 12 + length] = crc.crc.to_bytes(2, "little")
    return bytes(buf)


def run_fuzz(cases: int = 10_000, seed: int = 0) -> dict[str, object]:
    """Drive both decoders with ``cases`` inputs each; counts per decoder plus wall ``seconds``."""
    rng = random.Random(seed)
    t0 = time.perf_counter()
    can_result = fuzz_can(cases, random.Random(rng.getrandbits(64)))
    mav_result = fuzz_mavlink(cases, random.Random(rng.getrandbits(64)))
    return {"can": can_result, "mavlink": mav_result, "seconds": round(time.perf_counter() - t0, 3)}


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run_fuzz(int(sys.argv[1]) if len(sys.argv) > 1 else 10_000), indent=2))
