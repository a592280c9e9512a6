"""Property tests: both decoders reject malformed, truncated, wrong-CRC and mutated inputs, and never
raise anything but LinkDecodeError or hang; plus the seeded ``run_fuzz`` the benchmark calls.
"""

from __future__ import annotations

import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.contract.messages import DriveCommand
from onboard.links.can_codec import CanDecoder, CanEncoder
from onboard.links.can_schema import load_schema
from onboard.links.e2e import e2e_crc
from onboard.links.errors import LinkDecodeError, Reason
from onboard.links.mavlink_codec import MavlinkDecoder, MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_mapping import AUTOPILOT
from tools.fuzz.links import random_message, run_fuzz

from .harness import KEY, OTHER_KEY

FUZZ = settings(max_examples=300, deadline=1000, suppress_health_check=[HealthCheck.too_slow])
SCHEMA = load_schema()
seeds = st.integers(0, 2**32 - 1)


def _decode_can(dec: CanDecoder, arb: int, data: bytes, **flags: bool) -> Reason | None:
    """The reject reason, or None if accepted; anything but LinkDecodeError fails the test."""
    try:
        dec.decode(arb, data, time.time(), **flags)
    except LinkDecodeError as err:
        return err.reason
    return None


def _valid_can_frame(seed: int) -> tuple[CanDecoder, int, bytes]:
    """A fresh decoder that has already accepted the previous frame of the same id, and the next frame."""
    import random

    rng = random.Random(seed)
    enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA)
    msg = random_message(rng, rng.randrange(16))
    for a, d in enc.encode(msg):
        dec.decode(a, d, time.time())
    frames = enc.encode(msg)
    return dec, *frames[0]


@FUZZ
@given(arb=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=8), ext=st.booleans(), rtr=st.booleans())
def test_can_random_frames_never_crash(arb: int, data: bytes, ext: bool, rtr: bool) -> None:
    dec = CanDecoder(SCHEMA)
    if not ext:
        arb &= 0x7FF
    _decode_can(dec, arb, data, extended=ext, remote=rtr)


@FUZZ
@given(seed=seeds, cut=st.integers(0, 7))
def test_can_truncated_rejected(seed: int, cut: int) -> None:
    dec, arb, data = _valid_can_frame(seed)
    short = data[: min(cut, len(data) - 1)]
    assert _decode_can(dec, arb, short) is Reason.MALFORMED


@FUZZ
@given(seed=seeds, delta=st.integers(1, 255))
def test_can_wrong_crc_rejected(seed: int, delta: int) -> None:
    dec, arb, data = _valid_can_frame(seed)
    bad = bytes([data[0] ^ delta]) + data[1:]
    assert _decode_can(dec, arb, bad) is Reason.BAD_CRC


@FUZZ
@given(seed=seeds, bits=st.lists(st.integers(0, 11 + 8 * 7 - 1), min_size=1, max_size=2, unique=True))
def test_can_one_or_two_flipped_bits_under_an_intact_crc_rejected(seed: int, bits: list[int]) -> None:
    """CRC-8 J1850 detects every 1- and 2-bit error; the data id makes that hold across identifiers too."""
    dec, arb, data = _valid_can_frame(seed)
    buf = bytearray(data)
    for bit in bits:
        if bit < 11:
            arb ^= 1 << bit
        elif (bit - 11) // 8 + 1 < len(buf):
            buf[1 + (bit - 11) // 8] ^= 1 << ((bit - 11) % 8)
    if bytes(buf) == data and arb == _valid_can_frame(seed)[1]:
        return  # every chosen bit fell beyond this frame's DLC: nothing changed
    assert _decode_can(dec, arb, bytes(buf)) in (Reason.BAD_CRC, Reason.UNKNOWN_ID, Reason.MALFORMED)


@FUZZ
@given(seed=seeds, flips=st.lists(st.tuples(st.integers(1, 7), st.integers(0, 7)), min_size=1, max_size=4))
def test_can_valid_crc_but_mutated_payload_decodes_or_is_rejected(seed: int, flips: list[tuple[int, int]]) -> None:
    """A re-CRC'd mutant is a well-formed frame: it may pass, but only as a message of its kind."""
    dec, arb, data = _valid_can_frame(seed)
    buf = bytearray(data)
    for i, b in flips:
        if i < len(buf):
            buf[i] ^= 1 << b
    spec, truck = SCHEMA.lookup(arb)  # type: ignore[misc]
    buf[0] = e2e_crc(spec.data_id | truck, buf[1:])
    try:
        msg = dec.decode(arb, bytes(buf), time.time())
    except LinkDecodeError as err:
        assert err.reason in (Reason.REPLAY, Reason.COUNTER_JUMP, Reason.INCOMPLETE)
        return
    assert msg is None or isinstance(msg, spec.kind)  # a TruckState's pose frame may give its TruckPose part


def _mav_pair(seed: int) -> tuple[MavlinkEncoder, MavlinkDecoder, bytes]:
    import random

    enc = MavlinkEncoder(sysid=2, compid=AUTOPILOT, key=KEY)
    dec = MavlinkDecoder(key=KEY, local_truck=1)
    msg = random_message(random.Random(seed), 1)
    return enc, dec, enc.encode(msg)


def _feed(dec: MavlinkDecoder, datagram: bytes) -> tuple[int, list[Reason]]:
    produced, reasons = 0, []
    for pkt in dec.packets(datagram):
        try:
            produced += dec.decode_packet(pkt) is not None
        except LinkDecodeError as err:
            reasons.append(err.reason)
    return produced, reasons


@FUZZ
@given(data=st.binary(max_size=600))
def test_mavlink_random_datagrams_never_crash(data: bytes) -> None:
    produced, _ = _feed(MavlinkDecoder(key=KEY), data)
    assert produced == 0  # random bytes cannot carry a valid signature


@FUZZ
@given(data=st.binary(max_size=300), msgid=st.sampled_from(sorted(mav.mavlink_map)), flags=st.integers(0, 1))
def test_mavlink_plausible_headers_never_crash(data: bytes, msgid: int, flags: int) -> None:
    head = bytes((0xFD, len(data) & 0xFF, flags, 0, 0, 7, 1, msgid & 255, msgid >> 8 & 255, msgid >> 16))
    for key in (KEY, None):  # the unsigned path decodes payloads of every dialect message
        _feed(MavlinkDecoder(key=key), head + data + b"\x00\x00" + (b"\x00" * 13 if flags else b""))


@FUZZ
@given(seed=seeds, cut=st.integers(0, 400))
def test_mavlink_truncated_rejected(seed: int, cut: int) -> None:
    _enc, dec, datagram = _mav_pair(seed)
    first = datagram[: 12 + datagram[1] + 13]
    produced, reasons = _feed(dec, first[: cut % len(first)])
    assert produced == 0 and reasons and set(reasons) <= {Reason.MALFORMED}


@FUZZ
@given(seed=seeds, pos=st.integers(1, 10_000), bit=st.integers(0, 7))
def test_mavlink_flipped_bit_rejected(seed: int, pos: int, bit: int) -> None:
    _enc, dec, datagram = _mav_pair(seed)
    buf = bytearray(datagram)
    buf[pos % (len(buf) - 1) + 1] ^= 1 << bit
    produced, reasons = _feed(dec, bytes(buf))
    assert produced == 0 and reasons


@FUZZ
@given(seed=seeds, pos=st.integers(0, 10_000), bit=st.integers(0, 7))
def test_mavlink_valid_crc_but_mutated_rejected_by_signature(seed: int, pos: int, bit: int) -> None:
    _enc, dec, datagram = _mav_pair(seed)
    buf = bytearray(datagram[: 12 + datagram[1] + 13])
    length = buf[1]
    buf[10 + pos % length] ^= 1 << bit
    crc = mav.x25crc(bytes(buf[1 : 10 + length]))
    crc.accumulate(bytes((mav.mavlink_map[buf[7] | buf[8] << 8 | buf[9] << 16].crc_extra,)))
    buf[10 + length : 12 + length] = crc.crc.to_bytes(2, "little")
    assert _feed(dec, bytes(buf)) == (0, [Reason.BAD_SIGNATURE])


@FUZZ
@given(seed=seeds)
def test_mavlink_other_key_replay_unsigned_rejected(seed: int) -> None:
    import random

    msg = random_message(random.Random(seed), 1)
    enc, dec, _ = _mav_pair(seed)
    forger = MavlinkEncoder(sysid=2, compid=AUTOPILOT, key=OTHER_KEY)
    plain = MavlinkEncoder(sysid=2, compid=AUTOPILOT, key=None)
    assert _feed(dec, forger.encode(msg))[1][0] is Reason.BAD_SIGNATURE
    assert _feed(dec, plain.encode(msg))[1][0] is Reason.UNSIGNED
    good = enc.encode(msg)
    produced, reasons = _feed(dec, good)
    assert not reasons and produced == 1
    produced, reasons = _feed(dec, good)
    assert produced == 0 and set(reasons) == {Reason.REPLAY}


def test_run_fuzz_counts_and_is_deterministic() -> None:
    a = run_fuzz(3000, seed=11)
    b = run_fuzz(3000, seed=11)
    for link in ("can", "mavlink"):
        r = a[link]
        assert isinstance(r, dict)
        assert r["cases"] == 3000 and r["crashes"] == 0 and r["missed"] == 0
        assert r["rejected"] + r["accepted"] == 3000
        assert 0 < r["accepted"] < r["rejected"]
        assert {k: v for k, v in r.items()} == b[link]
    assert run_fuzz(3000, seed=12)["can"] != a["can"]
    assert isinstance(a["seconds"], float)


@pytest.mark.parametrize("kind", ["can", "mavlink"])
def test_decoding_one_frame_costs_tens_of_microseconds(kind: str) -> None:
    """The runtime decodes every frame of a 50 Hz loop; keep the common case cheap."""
    n = 2000
    t = [1.75e9]
    if kind == "can":
        enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA, wall_clock=lambda: t[0])
        frames = [enc.encode(DriveCommand(1, 0.5, 0.1, True))[0] for _ in range(n)]
        t0 = time.perf_counter()
        for a, d in frames:
            dec.decode(a, d, t[0])
    else:
        menc = MavlinkEncoder(sysid=2, compid=AUTOPILOT, key=KEY, wall_clock=lambda: t[0])
        mdec = MavlinkDecoder(key=KEY, local_truck=1, wall_clock=lambda: t[0])
        packets = [menc.encode(DriveCommand(1, 0.5, 0.1, True)) for _ in range(n)]
        t0 = time.perf_counter()
        for p in packets:
            mdec.decode_packet(p)
    per_frame_us = (time.perf_counter() - t0) / n * 1e6
    assert per_frame_us < 100, f"{kind}: {per_frame_us:.1f} us per frame"
