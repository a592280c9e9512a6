"""What a truck's simulated firmware tells a ground station over MAVLink, beyond the onboard messages,
as ArduPilot Rover in GUIDED does.

* ``LOCAL_POSITION_NED`` at :data:`POSITION_HZ` (x north = map y, y east = map x, z 0; the velocity
  along the heading) and, where the site declares a geodetic ``origin``, ``GLOBAL_POSITION_INT`` (the
  map offset from the origin, the heading as a compass heading). A real autopilot reports its EKF's
  estimate; the simulator reports its ground truth.
* A ``COMMAND_ACK`` for every ``COMMAND_LONG`` addressed to the truck (its system id or broadcast), by
  :func:`ack_result`: accepted, denied (parameters the firmware refuses, a mode other than GUIDED),
  temporarily rejected (it arrived too late to be obeyed) or unsupported.

The 1 Hz HEARTBEAT is the firmware link's own (:class:`onboard.links.mavlink_mapping.FirmwareBeat`).
Everything goes to every address that spoke to the firmware lately: its runtime ignores these packets.
"""

from __future__ import annotations

import math

from pymavlink import mavextra

from onboard.contract.messages import ArmCommand, EStop
from onboard.contract.site import Origin
from onboard.control.pursuit import BicycleState
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_link import MavlinkLink
from onboard.links.mavlink_mapping import ROVER_MODE_GUIDED, CommandSeen

POSITION_HZ = 10.0
HANDLED = {mav.MAV_CMD_COMPONENT_ARM_DISARM: ArmCommand, mav.MAV_CMD_DO_FLIGHTTERMINATION: EStop}


def ack_result(seen: CommandSeen, custom_mode: float | None = None) -> int:
    """The MAV_RESULT a COMMAND_ACK gives ``seen``; ``custom_mode`` is a DO_SET_MODE's param2."""
    if seen.stale:
        return mav.MAV_RESULT_TEMPORARILY_REJECTED  # not obeyed: it came too late
    if seen.command in HANDLED:
        ok = seen.valid and isinstance(seen.message, HANDLED[seen.command])
        return mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED
    if seen.command == mav.MAV_CMD_DO_SET_MODE:
        return mav.MAV_RESULT_ACCEPTED if custom_mode == ROVER_MODE_GUIDED else mav.MAV_RESULT_DENIED
    return mav.MAV_RESULT_UNSUPPORTED


class GroundStationPort:
    """One truck's firmware link seen as a Rover's MAVLink port: position telemetry and command acks."""

    def __init__(self, link: MavlinkLink, truck: int, origin: Origin | None, *, phase: float = 0.0) -> None:
        self.link, self.truck = link, truck
        self.origin = origin
        self.period = 1.0 / POSITION_HZ
        self.next_position = phase
        self.acks = 0
        self.positions = 0

    def poll(self, now: float, truth: BicycleState) -> None:
        """Ack what came in since the last call; send the position when it is due."""
        commands = self.link.take_commands()
        if commands:
            self.link.send_packets([self._ack(c) for c in commands])
            self.acks += len(commands)
        if now >= self.next_position:
            self.next_position = max(self.next_position + self.period, now)
            self.link.send_packets(self.position(truth))
            self.positions += 1

    def _ack(self, seen: CommandSeen) -> mav.MAVLink_message:
        mode = seen.params[1] if seen.params else None
        return mav.MAVLink_command_ack_message(seen.command, ack_result(seen, mode), 0, 0, seen.sysid, seen.compid)

    def position(self, truth: BicycleState) -> list[mav.MAVLink_message]:
        boot_ms = self.link.encoder.time_boot_ms()
        north, east = truth.y_m, truth.x_m
        v, h = truth.speed_mps, truth.heading_rad
        v_north, v_east = v * math.sin(h), v * math.cos(h)
        out = [mav.MAVLink_local_position_ned_message(boot_ms, north, east, 0.0, v_north, v_east, 0.0)]
        if self.origin is not None:
            o = self.origin
            lat, lon = mavextra.gps_offset(o.lat, o.lon, east, north)
            compass = round(math.degrees(math.pi / 2 - h) * 100) % 36000
            out.append(mav.MAVLink_global_position_int_message(
                boot_ms, round(lat * 1e7), round(lon * 1e7), round(o.alt * 1000), 0,
                round(v_north * 100), round(v_east * 100), 0, compass))
        return out
