"""MAVLink specifics: keys, the message mapping as stock pymavlink sees it, a stock mavutil ground
station commanding the firmware, signing off, and the replay rules' corner cases.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import stat
import time

import pytest

from onboard.contract.messages import ArmCommand, DriveCommand, EStop, FirmwareStatus, PositionFix, TruckState
from onboard.links.errors import LinkEncodeError, LinkInitError, Reason
from onboard.links.mavlink_codec import MavlinkDecoder, MavlinkEncoder
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_keys import (
    generate_key,
    key_from_passphrase,
    load_key,
    save_key,
    signing_time,
    signing_time_to_wall,
)
from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts, Side
from onboard.links.mavlink_mapping import AUTOPILOT, ONBOARD

from .harness import KEY, SAMPLES, assert_same_message, collect, free_port_offset


@pytest.fixture
def ports() -> MavlinkPorts:
    return MavlinkPorts().shifted(free_port_offset(3))


def test_key_files(tmp_path) -> None:
    key = generate_key()
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    assert load_key(raw) == key
    hexed = save_key(tmp_path / "hex.key", key)
    assert load_key(hexed) == key
    assert stat.S_IMODE(os.stat(hexed).st_mode) == 0o600
    (tmp_path / "spaced.key").write_text(" ".join(key.hex()[i : i + 8] for i in range(0, 64, 8)) + "\n")
    assert load_key(tmp_path / "spaced.key") == key
    (tmp_path / "short.key").write_text("abcd")
    with pytest.raises(LinkInitError, match=r"short\.key"):
        load_key(tmp_path / "short.key")
    with pytest.raises(LinkInitError, match=r"absent\.key"):
        load_key(tmp_path / "absent.key")
    with pytest.raises(LinkInitError, match="32 bytes"):
        MavlinkLink.peer(0, [1], b"too short")
    assert key_from_passphrase("haul") == hashlib.sha256(b"haul").digest()


def test_signing_time_is_wall_clock_since_2015() -> None:
    assert signing_time(1_420_070_400.0) == 0
    assert signing_time(1_420_070_401.0) == 100_000
    now = time.time()
    assert abs(signing_time_to_wall(signing_time(now)) - now) < 1e-4


def _parse_stock(datagram: bytes, key: bytes | None = KEY) -> list:
    """Parse with pymavlink's own parser and signature check, as any pymavlink tool would."""
    m = mav.MAVLink(None)
    if key is not None:
        m.signing.secret_key = key
    out = m.parse_buffer(datagram) or []
    assert all(p.get_type() != "BAD_DATA" for p in out), out
    assert all(p._signed for p in out) == (key is not None)
    return out


def test_mapping_as_stock_pymavlink_sees_it() -> None:
    fw = MavlinkEncoder(sysid=3, compid=AUTOPILOT, key=KEY)
    rt = MavlinkEncoder(sysid=3, compid=ONBOARD, key=KEY)
    ts = TruckState(2, 4.0, 9.0, 0.0, 1.5, 5, True, False, 1, 1)  # heading 0 = along map +x = east
    lpn, arr = _parse_stock(rt.encode(ts))
    assert lpn.get_type() == "LOCAL_POSITION_NED" and (lpn.x, lpn.y, lpn.z) == (9.0, 4.0, 0.0)
    assert (lpn.vx, lpn.vy) == pytest.approx((0.0, 1.5))  # moving east
    assert arr.get_type() == "DEBUG_FLOAT_ARRAY" and arr.name == "TRKSTATE" and arr.time_usec == lpn.time_boot_ms * 1000
    types = [p.get_type() for p in _parse_stock(fw.encode(FirmwareStatus(2, True, True, 0.5, 0.25, 12.5)))]
    assert types == ["HEARTBEAT", "SYS_STATUS", "VFR_HUD", "ATTITUDE"]
    hb = _parse_stock(fw.encode(FirmwareStatus(2, True, True, 0.5, 0.25, 12.5)))[0]
    assert hb.type == mav.MAV_TYPE_GROUND_ROVER and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav.MAV_STATE_EMERGENCY
    (sp,) = _parse_stock(rt.encode(DriveCommand(2, 0.8, -0.2, True)))
    assert sp.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and sp.target_system == 3
    assert sp.coordinate_frame == mav.MAV_FRAME_BODY_NED and not sp.type_mask & mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
    assert (sp.vx, sp.yaw) == pytest.approx((0.8, -0.2))
    (arm,) = _parse_stock(rt.encode(ArmCommand(2, True)))
    assert (arm.command, arm.param1, arm.target_system) == (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 3)
    (stop,) = _parse_stock(rt.encode(EStop(2, True)))
    assert (stop.command, stop.target_system, stop.param1, stop.param2) == (mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 3)
    (fix,) = _parse_stock(fw.encode(PositionFix(2, 1.0, 2.0, 0.1)))
    assert fix.get_type() == "VISION_POSITION_ESTIMATE" and (fix.x, fix.y) == (2.0, 1.0)
    assert fix.covariance[0] == pytest.approx(0.01)


def test_brake_command_round_trips() -> None:
    enc, dec = MavlinkEncoder(sysid=1, compid=ONBOARD, key=KEY), MavlinkDecoder(key=KEY, local_truck=0)
    msg = DriveCommand(0, 0.3, 0.1, False)
    (sp,) = _parse_stock(enc.encode(msg))
    assert sp.type_mask & mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
    assert_same_message(msg, dec.decode_packet(enc.encode(msg)))


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (TruckState(4, 0, 0, 0, 0, 0, False, False, 0, 0), "TruckState.truck"),  # not this link's truck
        (FirmwareStatus(0, True, False, 0.0, 0.0, 70.0), "battery_v"),
        (DriveCommand(300, 0.0, 0.0, True), "DriveCommand.truck"),
        (DriveCommand(1, math.inf, 0.0, True), "DriveCommand.speed_mps"),
        (TruckState(0, 0, 0, 0, 0, -1, False, False, 0, 0), "TruckState.cell"),
    ],
)
def test_encode_errors_name_the_field(msg, field: str) -> None:
    enc = MavlinkEncoder(sysid=1, compid=AUTOPILOT, key=KEY)
    with pytest.raises(LinkEncodeError, match=field):
        enc.encode(msg)


def test_only_the_firmware_component_sends_firmware_status() -> None:
    with pytest.raises(LinkEncodeError, match="FirmwareStatus"):
        MavlinkEncoder(sysid=1, compid=ONBOARD, key=KEY).encode(FirmwareStatus(0, True, False, 0.0, 0.0, 12.0))


def test_stock_mavutil_ground_station_commands_the_firmware(ports: MavlinkPorts) -> None:
    """A plain pymavlink ``mavutil`` connection with ``setup_signing`` arms, e-stops and hears the firmware."""
    from pymavlink import mavutil

    mavutil.set_dialect("ardupilotmega")
    with MavlinkLink.firmware(0, KEY, ports=ports) as fw:
        gcs = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{ports.firmware(0)}", source_system=255, source_component=190
        )
        try:
            gcs.setup_signing(KEY, sign_outgoing=True)
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            assert fw.recv(2.0) == ArmCommand(0, True)
            gcs.mav.command_long_send(0, 0, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0)
            assert fw.recv(2.0) == EStop(254, True)  # param2 0: the source is the sender, system 255
            gcs.mav.set_position_target_local_ned_send(
                0, 1, 1, mav.MAV_FRAME_BODY_NED, 0b100111100111, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0.25, 0
            )
            got = fw.recv(2.0)
            assert got == DriveCommand(0, 1.0, 0.25, True)
            fw.send(FirmwareStatus(0, True, True, 0.0, 0.0, 12.0))  # goes back to the ground station
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
            assert hb is not None and hb.type == mav.MAV_TYPE_GROUND_ROVER and hb.get_srcSystem() == 1
            assert fw.stats.rejected_total == 0
        finally:
            gcs.close()


def test_signing_off_accepts_unsigned_and_mavlink1(ports: MavlinkPorts) -> None:
    with MavlinkLink.firmware(0, None, ports=ports) as fw:
        plain = MavlinkEncoder(sysid=255, compid=190, key=None)
        arm = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            dest = ("127.0.0.1", ports.firmware(0))
            s.sendto(plain.pack(arm, mavlink1=True), dest)
            assert fw.recv(2.0) == ArmCommand(0, False)
            packet = plain.pack(arm)
            s.sendto(packet, dest)
            assert fw.recv(2.0) == ArmCommand(0, False)
            s.sendto(packet, dest)  # unsigned, so only the sequence number can tell it is a repeat
            assert collect(fw, lambda: fw.stats.rejected[Reason.REPLAY] >= 1) == []


def test_forged_future_timestamp_does_not_lock_out_the_real_sender() -> None:
    """pymavlink's own check stores a timestamp before verifying the signature; ours does not."""
    enc, dec = MavlinkEncoder(sysid=2, compid=ONBOARD, key=KEY), MavlinkDecoder(key=KEY, local_truck=1)
    forger = MavlinkEncoder(sysid=2, compid=ONBOARD, key=b"\x01" * 32)
    forger.mav.signing.timestamp = 2**47  # far future
    with pytest.raises(Exception) as e:
        dec.decode_packet(forger.encode(SAMPLES[DriveCommand]))
    assert getattr(e.value, "reason", None) is Reason.BAD_SIGNATURE
    forger.mav.seq = enc.mav.seq
    assert dec.decode_packet(enc.encode(SAMPLES[DriveCommand])) is not None


def test_new_stream_more_than_a_minute_old_is_a_replay() -> None:
    old = MavlinkEncoder(sysid=2, compid=ONBOARD, key=KEY, wall_clock=lambda: time.time() - 120)
    dec = MavlinkDecoder(key=KEY, local_truck=1)
    with pytest.raises(Exception) as e:
        dec.decode_packet(old.encode(SAMPLES[DriveCommand]))
    assert getattr(e.value, "reason", None) is Reason.REPLAY


@pytest.mark.parametrize("sent_before", [1, 5])
def test_restarted_sender_costs_at_most_one_packet(sent_before: int) -> None:
    dec = MavlinkDecoder(key=KEY, local_truck=1)
    first = MavlinkEncoder(sysid=2, compid=ONBOARD, key=KEY)
    for _ in range(sent_before):
        assert dec.decode_packet(first.encode(SAMPLES[DriveCommand])) is not None
    time.sleep(0.001)
    again = MavlinkEncoder(sysid=2, compid=ONBOARD, key=KEY)  # a new process: seq 0, timestamps from now
    with pytest.raises(Exception) as e:
        dec.decode_packet(again.encode(SAMPLES[DriveCommand]))
    assert getattr(e.value, "reason", None) is Reason.COUNTER_JUMP  # not a replay: its timestamp is new
    assert dec.decode_packet(again.encode(SAMPLES[DriveCommand])) is not None


def test_peer_link_sends_heartbeats_and_reaches_the_ground_station(ports: MavlinkPorts) -> None:
    with (
        MavlinkLink.peer(0, [0, 1, 2], KEY, ports=ports) as p0,
        MavlinkLink.peer(1, [0, 1, 2], KEY, ports=ports) as p1,
        MavlinkLink.peer(2, [0, 1, 2], KEY, ports=ports) as p2,
        MavlinkLink.monitor(KEY, ports=ports) as gcs,
    ):
        assert p0.destinations() == [
            ("127.0.0.1", ports.peer(1)),
            ("127.0.0.1", ports.peer(2)),
            ("127.0.0.1", ports.gcs),
        ]
        state = TruckState(0, 1.0, 2.0, 0.0, 0.0, 3, False, False, 0, 0)
        for _ in range(3):
            p0.send(state)
        for link in (p1, p2, gcs):
            got = collect(link, lambda link=link: link.stats.delivered >= 3)
            assert got == [state] * 3  # every value is exact in float32
            # one HEARTBEAT in the first datagram, none for the next two (period 1 s)
            assert link.stats.frames == 1 + 3 * 2
            assert link.stats.rejected_total == 0


def test_firmware_answers_nobody_until_spoken_to(ports: MavlinkPorts) -> None:
    with MavlinkLink.firmware(0, KEY, ports=ports) as fw, MavlinkLink.runtime(0, KEY, ports=ports) as rt:
        fw.send(FirmwareStatus(0, False, False, 0.0, 0.0, 12.0))
        assert fw.unrouted == 1 and rt.recv(0.1) is None
        rt.send(ArmCommand(0, True))
        assert fw.recv(2.0) == ArmCommand(0, True)
        fw.send(FirmwareStatus(0, True, False, 0.0, 0.0, 12.0))
        got = rt.recv(2.0)
        assert isinstance(got, FirmwareStatus) and got.armed


def test_port_in_use_is_an_init_error_naming_it(ports: MavlinkPorts) -> None:
    with MavlinkLink.peer(0, [1], KEY, ports=ports), pytest.raises(LinkInitError, match=str(ports.peer(0))):
        MavlinkLink.peer(0, [1], KEY, ports=ports)


def test_everything_binds_to_loopback(ports: MavlinkPorts) -> None:
    for side in Side:
        link = MavlinkLink(side, truck=None if side is Side.MONITOR else 0, key=KEY, peers=[0, 1], ports=ports)
        try:
            assert link.address[0] == "127.0.0.1"
            assert all(host == "127.0.0.1" for host, _ in link.destinations())
        finally:
            link.close()
