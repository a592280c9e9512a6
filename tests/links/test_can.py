"""CAN specifics: the DBC against RATES, the id scheme, the E2E CRC, frame layout as stock tools read it,
encode errors by field, TruckState's two halves, counter wrap and restart, interface configuration.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random

import can
import cantools
import pytest
from crccheck.crc import Crc8SaeJ1850

from onboard.contract.messages import RATES, DriveCommand, EStop, TruckPose, TruckState, period_s, stale_after_s
from onboard.links.base import Role
from onboard.links.can_codec import LAYOUT, CanDecoder, CanEncoder
from onboard.links.can_link import CanLink
from onboard.links.can_schema import DBC_PATH, FRAME_KINDS, CanSchema, load_schema
from onboard.links.e2e import SequenceCheck, crc8_j1850, e2e_crc
from onboard.links.errors import LinkDecodeError, LinkEncodeError, LinkInitError, Reason

from .harness import HEADING_TOL_RAD, SAMPLES, assert_same_message

SCHEMA = load_schema()


class Clock:
    def __init__(self, t: float = 1.75e9) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_dbc_periods_are_the_rate_table() -> None:
    for spec in SCHEMA.by_name.values():
        assert spec.dbc.cycle_time == round(1000 * period_s(spec.kind))
        assert spec.stale_after_s == stale_after_s(spec.kind)
    assert {FRAME_KINDS[n] for n in SCHEMA.by_name} == set(RATES)


def test_dbc_that_disagrees_with_rates_is_refused(tmp_path) -> None:
    text = DBC_PATH.read_text().replace('BA_ "GenMsgCycleTime" BO_ 32 20;', 'BA_ "GenMsgCycleTime" BO_ 32 25;')
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(LinkInitError, match=r"DriveCommand.*GenMsgCycleTime 25"):
        CanSchema(bad)
    with pytest.raises(LinkInitError, match=r"missing\.dbc"):
        CanSchema(tmp_path / "missing.dbc")


def test_id_scheme_kind_high_bits_truck_low_nibble() -> None:
    enc = CanEncoder(SCHEMA)
    for kind, msg in SAMPLES.items():
        for truck in (0, 5, 15):
            m = EStop(truck, True) if kind is EStop else dataclasses.replace(msg, truck=truck)
            for arb, _ in enc.encode(m):
                assert arb < 0x800 and arb & 0xF == truck
                assert FRAME_KINDS[SCHEMA.by_base[arb & 0x7F0].name] is kind
    # priority: e-stop wins arbitration over drive commands, which win over status
    order = [SCHEMA.by_name[n].base_id for n in ("EStop", "DriveCommand", "FirmwareStatus", "TruckStatePose")]
    assert order == sorted(order)
    assert SCHEMA.by_name["TruckStatePose"].base_id < SCHEMA.by_name["TruckStateTask"].base_id


def test_crc8_is_sae_j1850() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    rng = random.Random(0)
    for _ in range(200):
        data = rng.randbytes(rng.randrange(12))
        assert crc8_j1850(data) == Crc8SaeJ1850.calc(data)
        did = rng.randrange(1 << 16)
        assert e2e_crc(did, data) == crc8_j1850(did.to_bytes(2, "little") + data)


def test_frames_read_by_plain_cantools() -> None:
    """A stock DBC tool decodes our frames: CRC and counter are ordinary signals."""
    db = cantools.database.load_file(str(DBC_PATH))
    enc = CanEncoder(SCHEMA)
    for i in range(3):
        ((arb, data),) = enc.encode(DriveCommand(2, 1.25, -0.5, True))
        sig = db.decode_message(arb & 0x7F0, data)
        assert sig["Counter"] == i and sig["Speed"] == pytest.approx(1.25) and sig["Enable"] == 1
        assert sig["CRC"] == e2e_crc(0xA822, data[1:])


def test_every_layout_field_is_a_dataclass_field() -> None:
    for name, layout in LAYOUT.items():
        kind = FRAME_KINDS[name]
        names = {f for f, _, _ in layout}
        assert names <= set(kind.__dataclass_fields__), name
        assert all(SCHEMA.by_name[name].dbc.get_signal_by_name(s) for _, s, _ in layout)
    ts_fields = {f for n in ("TruckStatePose", "TruckStateTask") for f, _, _ in LAYOUT[n]}
    assert ts_fields | {"truck"} == set(TruckState.__dataclass_fields__)


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (TruckState(1, 600.0, 0.0, 0.0, 0.0, 1, False, False, 0, 0), "TruckState.x_m"),
        (TruckState(1, 0.0, 0.0, 0.0, 0.0, 70000, False, False, 0, 0), "TruckState.cell"),
        (TruckState(1, 0.0, 0.0, 0.0, 0.0, 1, False, False, 0, 64), "TruckState.action"),
        (DriveCommand(16, 0.0, 0.0, True), "DriveCommand.truck"),
        (DriveCommand(1, math.nan, 0.0, True), "DriveCommand.speed_mps"),
        (EStop(-1, True), "EStop.source"),
    ],
)
def test_encode_errors_name_the_field(msg, field: str) -> None:
    enc = CanEncoder(SCHEMA)
    with pytest.raises(LinkEncodeError, match=field.replace(".", r"\.")):
        enc.encode(msg)
    assert enc.counters == {}  # a refused message does not move the counters


def test_heading_wraps_and_round_trips() -> None:
    enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA)
    for h in (math.pi, -math.pi, 3 * math.pi, 7.0, -0.0001):
        msg = TruckState(3, 0.0, 0.0, h, 0.0, 0, False, False, 0, 0)
        got = [dec.decode(a, d) for a, d in enc.encode(msg)][-1]
        assert got is not None and -math.pi <= got.heading_rad < math.pi
        assert_same_message(msg, got)


def test_truck_state_task_half_alone_is_incomplete() -> None:
    """A task half waits for its pose half; one never completed is counted when the next arrives."""
    enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA)
    (task, _pose) = enc.encode(SAMPLES[TruckState])
    assert dec.decode(*task) is None
    (task2, pose2) = enc.encode(SAMPLES[TruckState])
    with pytest.raises(LinkDecodeError) as e:
        dec.decode(*task2)
    assert e.value.reason is Reason.INCOMPLETE
    assert_same_message(SAMPLES[TruckState], dec.decode(*pose2))  # the new task half was kept for its pose


def test_a_pose_frame_alone_is_a_truck_pose_with_the_last_task() -> None:
    """The pose half of a broadcast whose task half is lost still moves the peer: the new pose, the rest from
    the last task half. Before any task half, and once the last is older than its staleness, it waits."""
    clock = Clock()
    enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA, wall_clock=clock)
    first = TruckState(2, 1.0, 2.0, 0.5, 0.4, 7, True, False, 1, 3)
    moved = dataclasses.replace(first, x_m=1.04, y_m=2.02, heading_rad=0.6, speed_mps=0.0, cell=8, action=1)
    _lost, pose = enc.encode(first)
    assert dec.decode(*pose) is None  # nothing heard from truck 2 yet
    task, pose = enc.encode(first)
    assert dec.decode(*task) is None and type(dec.decode(*pose)) is TruckState
    clock.t += 0.1
    _lost, pose = enc.encode(moved)
    got = dec.decode(*pose)
    assert type(got) is TruckPose and isinstance(got, TruckState)
    assert (got.x_m, got.y_m, got.heading_rad) == pytest.approx((1.04, 2.02, 0.6), abs=HEADING_TOL_RAD)
    assert (got.speed_mps, got.cell, got.action, got.loaded, got.delivered) == pytest.approx((0.4, 7, 3, True, 1))
    clock.t += stale_after_s(TruckState) + 0.01
    _lost, pose = enc.encode(moved)
    assert dec.decode(*pose) is None  # the last task half is stale: the whole state must come
    task, pose = enc.encode(moved)
    assert dec.decode(*task) is None
    assert_same_message(moved, dec.decode(*pose))


def test_halves_reordered_on_the_bus_give_the_pose_then_the_whole_state() -> None:
    """A controller that sends by priority puts the pose half (the lower id) first: it moves the track at once
    and the task half completes the state."""
    enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA)
    first = TruckState(2, 1.0, 2.0, 0.5, 0.4, 7, True, False, 1, 3)
    assert [type(dec.decode(*f)) for f in enc.encode(first)] == [type(None), TruckState]
    moved = dataclasses.replace(first, x_m=1.5, cell=8)
    task, pose = enc.encode(moved)
    got = dec.decode(*pose)
    assert type(got) is TruckPose and got.x_m == pytest.approx(1.5, abs=0.01) and got.cell == 7
    assert_same_message(moved, dec.decode(*task))


def test_a_runtime_link_delivers_a_peers_lone_pose_frame_and_the_whole_state_after() -> None:
    """Over a real (virtual) bus: a peer's runtime gets the pose half whose task half was lost, and a monitor,
    which draws whole states, gets it too but tells it apart by its type."""
    channel = f"pose-half-{os.getpid()}"
    enc = CanEncoder(SCHEMA)
    first = TruckState(2, 1.0, 2.0, 0.5, 0.4, 7, True, False, 1, 3)
    moved = dataclasses.replace(first, x_m=1.5)
    with can.Bus(interface="virtual", channel=channel) as sender, \
            CanLink.open("virtual", channel, truck=0) as runtime, \
            CanLink.open("virtual", channel, truck=None, role=Role.MONITOR) as monitor:
        for arb, data in enc.encode(first) + enc.encode(moved)[1:]:  # the second state's task half is lost
            sender.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        for link in (runtime, monitor):
            whole, part = link.recv(2.0), link.recv(2.0)
            assert type(whole) is TruckState and type(part) is TruckPose
            assert part.x_m == pytest.approx(1.5, abs=0.01) and part.action == 3
            assert link.recv(0.2) is None  # each broadcast once
        assert runtime.stats.ignored == 0


def test_counter_wraps_and_restarted_sender_resyncs() -> None:
    clock = Clock()
    enc, dec = CanEncoder(SCHEMA), CanDecoder(SCHEMA, wall_clock=clock)
    cmd = SAMPLES[DriveCommand]
    for _ in range(600):  # wraps 255 -> 0 twice
        clock.t += 0.02
        assert dec.decode(*enc.encode(cmd)[0], clock.t) is not None
    fresh = CanEncoder(SCHEMA)  # counters restart at 0: a jump if it came at once...
    with pytest.raises(LinkDecodeError):
        dec.decode(*fresh.encode(cmd)[0], clock.t)
    clock.t += stale_after_s(DriveCommand) + 0.01  # ...but after a silence the stream starts afresh
    restarted = CanEncoder(SCHEMA)
    assert dec.decode(*restarted.encode(cmd)[0], clock.t) is not None


def test_sequence_check_rules() -> None:
    seq = SequenceCheck(16, 3)
    seq.check("a", 14, 0.0, 1.0)
    for c in (15, 0, 3):  # steps 1, 1, 3 across the wrap
        seq.check("a", c, 0.0, 1.0)
    with pytest.raises(LinkDecodeError) as e:
        seq.check("a", 3, 0.0, 1.0)
    assert e.value.reason is Reason.REPLAY
    with pytest.raises(LinkDecodeError) as e:
        seq.check("a", 7, 0.0, 1.0)
    assert e.value.reason is Reason.COUNTER_JUMP
    seq.check("a", 8, 0.0, 1.0)  # resynced to 7
    for behind in (6, 1, 0):  # older frames (a step of half the modulo or more): replays, and the count stays
        with pytest.raises(LinkDecodeError) as e:
            seq.check("a", behind, 0.0, 1.0)
        assert e.value.reason is Reason.REPLAY
    seq.check("a", 9, 0.0, 1.0)
    seq.check("b", 0, 0.0, 1.0)  # streams are independent
    with pytest.raises(ValueError):
        SequenceCheck(16, 16)


def test_error_remote_and_fd_frames_are_malformed() -> None:
    dec = CanDecoder(SCHEMA)
    arb, data = CanEncoder(SCHEMA).encode(SAMPLES[DriveCommand])[0]
    for flag in ("remote", "fd", "error"):
        with pytest.raises(LinkDecodeError) as e:
            dec.decode(arb, data, **{flag: True})
        assert e.value.reason is Reason.MALFORMED
    with pytest.raises(LinkDecodeError) as e:
        dec.decode(arb, data, extended=True)
    assert e.value.reason is Reason.UNKNOWN_ID


def test_udp_multicast_is_refused() -> None:
    with pytest.raises(LinkInitError, match="udp_multicast"):
        CanLink.open("udp_multicast", "239.0.0.1", truck=0)


def test_socketcan_stays_configurable_and_fails_by_name() -> None:
    """No kernel CAN here: opening socketcan must fail as a LinkInitError naming the channel."""
    with pytest.raises(LinkInitError, match="socketcan:coophaul-can9"):
        CanLink.open("socketcan", "coophaul-can9", truck=0)


def test_missing_slcan_device_fails_by_name(tmp_path) -> None:
    with pytest.raises(LinkInitError, match="slcan"):
        CanLink.open("slcan", str(tmp_path / "no-such-tty"), truck=0)


def test_wrapping_an_existing_bus() -> None:
    import can

    bus_a = can.Bus(interface="virtual", channel="wrap-test")
    bus_b = can.Bus(interface="virtual", channel="wrap-test")
    with CanLink(bus_a, truck=1, owns_bus=False) as a, CanLink(bus_b, truck=2) as b:
        a.send(SAMPLES[TruckState])
        assert_same_message(SAMPLES[TruckState], b.recv(2.0))
    bus_a.send(can.Message(arbitration_id=1, data=b""))  # not shut down: it was not the link's
    bus_a.shutdown()


def test_frames_stamped_on_another_clock_are_aged_from_arrival() -> None:
    """Some adapters stamp frames from their own power-up; that must not make every frame stale."""
    import can

    from onboard.links.can_link import frame_time

    now = 1.75e9
    assert frame_time(can.Message(timestamp=now - 0.01), now) == now - 0.01
    assert frame_time(can.Message(timestamp=1234.5), now) == now  # device-relative
    assert frame_time(can.Message(timestamp=now + 5.0), now) == now  # ahead of us


def test_slcan_device_that_never_answers_is_an_init_error() -> None:
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with pytest.raises(LinkInitError, match="no slcan adapter answered"):
            CanLink.open("slcan", os.ttyname(slave), truck=0, handshake_timeout_s=0.2)
    finally:
        os.close(master)
        os.close(slave)


def test_a_node_filtered_to_truck_states_gets_every_trucks_states_and_no_other_frame() -> None:
    channel = f"filters-{os.getpid()}"
    schema = load_schema()
    with can.Bus(interface="virtual", channel=channel) as sender, \
            can.Bus(interface="virtual", channel=channel, can_filters=schema.filters_for(TruckState)) as monitor:
        for base in schema.by_base:
            for truck in (0, 1, 15):
                sender.send(can.Message(arbitration_id=base | truck, data=bytes(8), is_extended_id=False))
        got = []
        while (frame := monitor.recv(0.1)) is not None:
            got.append(frame.arbitration_id)
    wanted = {base | t for base, spec in schema.by_base.items() if spec.kind is TruckState for t in (0, 1, 15)}
    assert sorted(got) == sorted(wanted) and len(wanted) == 6
