"""The firmware's HEARTBEAT at 1 Hz (and on every change of armed or e-stop), FirmwareStatus at its own rate."""

from __future__ import annotations

import pytest

from onboard.contract.messages import ArmCommand, FirmwareStatus
from onboard.links.errors import LinkDecodeError, Reason
from onboard.links.mavlink_codec import MavlinkDecoder, MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts
from onboard.links.mavlink_mapping import AUTOPILOT, HEARTBEAT_STALE_S, FirmwareBeat

from .harness import KEY, collect, free_port_offset


def status(armed: bool = True, estop: bool = False, speed: float = 0.5) -> FirmwareStatus:
    return FirmwareStatus(0, armed, estop, speed, 0.125, 12.0)  # exact in float32


def test_the_beat_is_once_a_second_and_at_once_on_a_change() -> None:
    beat = FirmwareBeat()
    due = [beat.due(status(), t / 50) for t in range(100)]  # 2 s at 50 Hz, nothing changing
    assert [t for t, d in enumerate(due) if d] == [0, 50]
    assert beat.due(status(armed=False), 2.01) and not beat.due(status(armed=False), 2.03)
    assert beat.due(status(armed=False, estop=True), 2.05)
    assert beat.due(status(armed=False, estop=True), 2.07, listener_joined=True)


def test_status_without_its_heartbeat_takes_armed_from_the_last_one() -> None:
    enc, dec = MavlinkEncoder(sysid=1, compid=AUTOPILOT, key=KEY), MavlinkDecoder(key=KEY)
    for pkt in dec.packets(enc.encode(status(speed=0.25), heartbeat=False)):
        assert dec.decode_packet(pkt) is None  # no heartbeat heard yet: nothing to say armed or not
    got = [dec.decode_packet(p) for p in dec.packets(enc.encode(status(speed=0.5)))]
    assert got[:-1] == [None, None, None] and got[-1] == status(speed=0.5)
    got = [dec.decode_packet(p) for p in dec.packets(enc.encode(status(speed=1.0), heartbeat=False))]
    assert got[-1] == status(speed=1.0)


def test_a_status_whose_heartbeat_is_old_is_incomplete() -> None:
    clock = [1_750_000_000.0]
    enc = MavlinkEncoder(sysid=1, compid=AUTOPILOT, key=KEY, wall_clock=lambda: clock[0])
    dec = MavlinkDecoder(key=KEY, wall_clock=lambda: clock[0])
    for p in dec.packets(enc.encode(status())):
        dec.decode_packet(p, clock[0])
    clock[0] += HEARTBEAT_STALE_S + 0.5
    *parts, attitude = dec.packets(enc.encode(status(), heartbeat=False))
    for p in parts:
        dec.decode_packet(p, clock[0])
    with pytest.raises(LinkDecodeError) as err:
        dec.decode_packet(attitude, clock[0])
    assert err.value.reason is Reason.INCOMPLETE


def test_the_firmware_link_sends_one_heartbeat_a_second_and_one_per_change() -> None:
    ports = MavlinkPorts().shifted(free_port_offset(1))
    with MavlinkLink.firmware(0, KEY, ports=ports) as fw, MavlinkLink.runtime(0, KEY, ports=ports) as rt:
        fw.send(status(armed=False))  # nobody to hear it yet: no beat spent on it
        rt.send(ArmCommand(0, True))
        assert fw.recv(2.0) == ArmCommand(0, True)
        sent = [status(armed=i >= 10) for i in range(20)]  # disarmed, then armed
        for msg in sent:
            fw.send(msg)
        got = collect(rt, lambda: rt.stats.delivered >= 20)
        assert got == sent
        beats = rt.stats.frames - 20 * 3
        assert beats == 2  # the first report the runtime could hear, and the one that armed
    assert fw.take_commands()[0].command == mav.MAV_CMD_COMPONENT_ARM_DISARM
