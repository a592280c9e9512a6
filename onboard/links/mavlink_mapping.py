"""Which standard MAVLink messages carry each onboard message, both ways (ArduPilot Rover GUIDED style).

Chosen so a stock ground station (MAVProxy, QGroundControl, pymavlink scripts) can
watch the trucks and command the firmware without coophaul code:

===============  ==========================================================================
onboard message  MAVLink 2 packets (sent together, in this order, in one UDP datagram)
===============  ==========================================================================
TruckState       LOCAL_POSITION_NED (x = north = map y, y = east = map x, z = 0; vx, vy the
                 velocity along the heading) + DEBUG_FLOAT_ARRAY name "TRKSTATE", array_id
                 TRUCK_STATE_ARRAY_ID, time_usec = 1000 x the LOCAL_POSITION_NED time_boot_ms,
                 data = [heading_rad, speed_mps, cell, loaded, in_service, delivered, action]
                 (map-frame heading, counter-clockwise from +x; integers exact in float32).
FirmwareStatus   [HEARTBEAT] + SYS_STATUS (voltage_battery mV) + VFR_HUD (groundspeed = wheel
                 speed) + ATTITUDE (yawspeed = yaw rate), from component 1; the ATTITUDE completes
                 the message. The HEARTBEAT (MAV_TYPE_GROUND_ROVER, base_mode SAFETY_ARMED when armed,
                 system_status MAV_STATE_EMERGENCY when e-stopped) goes with it once a second and
                 whenever armed or e-stop changes (the firmware link decides, :class:`FirmwareBeat`),
                 so a ground station sees the 1 Hz heartbeat it expects; armed and e-stop are read
                 from the sender's last HEARTBEAT, which must be under HEARTBEAT_STALE_S old.
PositionFix      VISION_POSITION_ESTIMATE (x north, y east; covariance[0] = covariance[6] = sigma^2).
DriveCommand     SET_POSITION_TARGET_LOCAL_NED to (truck + 1, component 1), MAV_FRAME_BODY_NED:
                 vx = speed (negative reverses), yaw = steering angle (a body-relative heading
                 target, as Rover reads it), every other field ignored by type_mask; enable False
                 also sets VX_IGNORE and YAW_IGNORE (a target that asks for nothing: brake).
ArmCommand       COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM to (truck + 1, 1), param1 1 arm / 0 disarm.
EStop            COMMAND_LONG MAV_CMD_DO_FLIGHTTERMINATION broadcast (target 0, 0), param1 1 engage /
                 0 release, param2 = source + 1 (0: the sender's system id - 1).
===============  ==========================================================================

The truck of a TruckState, FirmwareStatus or PositionFix is its sender's system id
minus one, so a signed link cannot speak for another truck. Packets of other types
are valid but carry nothing here: the decoder returns ``None`` for them. Parts join
per sender (system and component), so a firmware's own LOCAL_POSITION_NED for a
ground station never pairs with a runtime's TruckState.

A firmware's assembler also keeps every COMMAND_LONG addressed to it (:attr:`MavlinkAssembler.commands`),
handled or not, so the firmware can answer each with a COMMAND_ACK.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from onboard.contract.messages import (
    ArmCommand,
    DriveCommand,
    EStop,
    FirmwareStatus,
    Message,
    PositionFix,
    TruckState,
    stale_after_s,
)
from onboard.links.errors import LinkDecodeError, LinkEncodeError, Reason
from onboard.links.mavlink_dialect import mavlink2 as mav

MAX_TRUCK = 253  # system ids 1..254; 255 is the ground station
GCS_SYSID = 255
AUTOPILOT = mav.MAV_COMP_ID_AUTOPILOT1
ONBOARD = mav.MAV_COMP_ID_ONBOARD_COMPUTER
GCS_COMPID = mav.MAV_COMP_ID_MISSIONPLANNER

TRUCK_STATE_ARRAY_NAME = "TRKSTATE"
TRUCK_STATE_ARRAY_ID = 0xC0A1
ROVER_MODE_GUIDED = 15  # ArduPilot Rover custom_mode number of GUIDED
MAX_COMMANDS_KEPT = 64
HEARTBEAT_PERIOD_S = 1.0  # the MAVLink convention
HEARTBEAT_STALE_S = 3.0  # a GCS counts a link lost after about three missed heartbeats

_TM = mav
DRIVE_TYPE_MASK = (
    _TM.POSITION_TARGET_TYPEMASK_X_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | _TM.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
BRAKE_TYPE_MASK = DRIVE_TYPE_MASK | _TM.POSITION_TARGET_TYPEMASK_VX_IGNORE | _TM.POSITION_TARGET_TYPEMASK_YAW_IGNORE
BODY_FRAMES = (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED)
_FLOAT24 = 1 << 24  # integers below this are exact in float32


def _finite(where: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise LinkEncodeError(f"{where}={v!r}: expected a finite number")
    return float(v)


def _count(where: str, v: object, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < hi:
        raise LinkEncodeError(f"{where}={v!r}: expected an int in 0..{hi - 1}")
    return v


def _truck(where: str, v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_TRUCK:
        raise LinkEncodeError(f"{where}={v!r}: MAVLink carries trucks 0..{MAX_TRUCK} (system id - 1)")
    return v


def _own(where: str, truck: object, sysid: int) -> None:
    if _truck(where, truck) != sysid - 1:
        raise LinkEncodeError(f"{where}={truck}: this link speaks as truck {sysid - 1} (system id {sysid})")


class FirmwareBeat:
    """When a firmware's FirmwareStatus carries its HEARTBEAT: once a period, and at once on a change of
    armed or e-stop (the decoder reads both from the last one)."""

    def __init__(self, period_s: float = HEARTBEAT_PERIOD_S) -> None:
        self.period_s = period_s
        self._last = -math.inf
        self._state: tuple[bool, bool] | None = None

    def due(self, status: FirmwareStatus, now: float, listener_joined: bool = False) -> bool:
        """Whether this status carries the HEARTBEAT; ``listener_joined``: someone new hears it (they get one
        at once, not up to a period later)."""
        state = (bool(status.armed), bool(status.estop))
        if listener_joined or state != self._state or now - self._last >= self.period_s:
            self._state, self._last = state, now
            return True
        return False


def to_packets(
    msg: Message, *, sysid: int, compid: int, time_boot_ms: int, time_usec: int, heartbeat: bool = True
) -> list[mav.MAVLink_message]:
    """The MAVLink messages that carry ``msg``, in send order (see the module table); ``heartbeat`` False
    leaves a FirmwareStatus's HEARTBEAT out."""
    if isinstance(msg, TruckState):
        _own("TruckState.truck", msg.truck, sysid)
        x, y = _finite("TruckState.x_m", msg.x_m), _finite("TruckState.y_m", msg.y_m)
        h, v = _finite("TruckState.heading_rad", msg.heading_rad), _finite("TruckState.speed_mps", msg.speed_mps)
        data = [
            h,
            v,
            float(_count("TruckState.cell", msg.cell, _FLOAT24)),
            float(_count("TruckState.loaded", int(msg.loaded), 2)),
            float(_count("TruckState.in_service", int(msg.in_service), 2)),
            float(_count("TruckState.delivered", msg.delivered, _FLOAT24)),
            float(_count("TruckState.action", msg.action, _FLOAT24)),
        ]
        return [
            mav.MAVLink_local_position_ned_message(time_boot_ms, y, x, 0.0, v * math.sin(h), v * math.cos(h), 0.0),
            mav.MAVLink_debug_float_array_message(
                time_boot_ms * 1000,
                TRUCK_STATE_ARRAY_NAME.encode(),
                TRUCK_STATE_ARRAY_ID,
                data + [0.0] * (58 - len(data)),
            ),
        ]
    if isinstance(msg, FirmwareStatus):
        _own("FirmwareStatus.truck", msg.truck, sysid)
        if compid != AUTOPILOT:
            raise LinkEncodeError(f"FirmwareStatus: sent by the firmware (component {AUTOPILOT}), not {compid}")
        volts = _finite("FirmwareStatus.battery_v", msg.battery_v)
        if not 0.0 <= volts < 65.535:
            raise LinkEncodeError(f"FirmwareStatus.battery_v={volts}: SYS_STATUS carries 0..65.534 V")
        base_mode = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if msg.armed:
            base_mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        state = mav.MAV_STATE_EMERGENCY if msg.estop else mav.MAV_STATE_ACTIVE if msg.armed else mav.MAV_STATE_STANDBY
        beat = [mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_GENERIC, base_mode,
                                              ROVER_MODE_GUIDED, state, 3)] if heartbeat else []
        return [
            *beat,
            mav.MAVLink_sys_status_message(0, 0, 0, 0, round(volts * 1000), -1, -1, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_vfr_hud_message(
                0.0, _finite("FirmwareStatus.wheel_speed_mps", msg.wheel_speed_mps), 0, 0, 0.0, 0.0
            ),
            mav.MAVLink_attitude_message(
                time_boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, _finite("FirmwareStatus.yaw_rate_rps", msg.yaw_rate_rps)
            ),
        ]
    if isinstance(msg, PositionFix):
        _own("PositionFix.truck", msg.truck, sysid)
        sigma = _finite("PositionFix.sigma_m", msg.sigma_m)
        if sigma < 0:
            raise LinkEncodeError(f"PositionFix.sigma_m={sigma}: must be >= 0")
        cov = [0.0] * 21
        cov[0] = cov[6] = sigma * sigma
        x, y = _finite("PositionFix.x_m", msg.x_m), _finite("PositionFix.y_m", msg.y_m)
        return [mav.MAVLink_vision_position_estimate_message(time_usec, y, x, 0.0, 0.0, 0.0, 0.0, cov, 0)]
    if isinstance(msg, DriveCommand):
        target = _truck("DriveCommand.truck", msg.truck) + 1
        speed, steer = (
            _finite("DriveCommand.speed_mps", msg.speed_mps),
            _finite("DriveCommand.steer_rad", msg.steer_rad),
        )
        mask = DRIVE_TYPE_MASK if msg.enable else BRAKE_TYPE_MASK
        return [
            mav.MAVLink_set_position_target_local_ned_message(
                time_boot_ms, target, AUTOPILOT, mav.MAV_FRAME_BODY_NED, mask,
                0.0, 0.0, 0.0, speed, 0.0, 0.0, 0.0, 0.0, 0.0, steer, 0.0,
            )
        ]  # fmt: skip
    if isinstance(msg, ArmCommand):
        target = _truck("ArmCommand.truck", msg.truck) + 1
        arm = 1.0 if msg.arm else 0.0
        return [
            mav.MAVLink_command_long_message(
                target, AUTOPILOT, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
            )
        ]
    if isinstance(msg, EStop):
        source = _count("EStop.source", msg.source, GCS_SYSID)  # 0..254: a truck, or 254 for the ground station
        engaged = 1.0 if msg.engaged else 0.0
        return [
            mav.MAVLink_command_long_message(
                0, 0, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, engaged, float(source + 1), 0.0, 0.0, 0.0, 0.0, 0.0
            )
        ]
    raise LinkEncodeError(f"{type(msg).__name__}: no MAVLink mapping for this message kind")


def _bad(detail: str) -> LinkDecodeError:
    return LinkDecodeError(Reason.MALFORMED, detail)


def _num(v: float, where: str) -> float:
    if not math.isfinite(v):
        raise _bad(f"{where} is not finite")
    return float(v)


def _int_of(v: float, where: str, hi: int) -> int:
    if not (math.isfinite(v) and v == int(v) and 0 <= v < hi):
        raise _bad(f"{where}={v!r} is not an int in 0..{hi - 1}")
    return int(v)


@dataclass(frozen=True)
class CommandSeen:
    """A COMMAND_LONG addressed to this assembler's truck: who sent it, and what it asked."""

    sysid: int
    compid: int
    command: int
    message: Message | None  # what it decoded to; None: not a command this mapping carries
    valid: bool  # False: a command this mapping carries, with parameters it refused
    params: tuple[float, ...] = ()  # param1..param7
    stale: bool = False  # it arrived too late to be obeyed (the decoder refused it as stale)


@dataclass
class _Parts:
    """The latest part-packets of one sender, with the wall time each was sent."""

    lpn: tuple[float, mav.MAVLink_message] | None = None
    heartbeat: tuple[float, mav.MAVLink_message] | None = None
    sys_status: tuple[float, mav.MAVLink_message] | None = None
    vfr_hud: tuple[float, mav.MAVLink_message] | None = None
    attitude: tuple[float, mav.MAVLink_message] | None = None


class MavlinkAssembler:
    """Turns verified MAVLink messages back into onboard messages, joining multi-packet ones.

    ``local_truck`` resolves commands broadcast to system 0 (a firmware obeys them as
    its own); without it they are not for anyone in particular and are dropped.
    Parts of a message must be younger than the message's stale period when the
    completing packet arrives, else the message is ``incomplete``.
    """

    def __init__(self, local_truck: int | None) -> None:
        self.local_truck = local_truck
        self.commands: list[CommandSeen] = []  # with a local truck: taken by the firmware, which acks them
        self._parts: dict[tuple[int, int], _Parts] = {}

    def feed(self, m: mav.MAVLink_message, sysid: int, compid: int, sent: float) -> Message | None:
        mid = m.id
        parts = self._parts.get((sysid, compid))
        if parts is None:
            parts = self._parts[(sysid, compid)] = _Parts()
        if mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            parts.lpn = (sent, m)
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            parts.sys_status = (sent, m)
        elif mid == mav.MAVLINK_MSG_ID_VFR_HUD:
            parts.vfr_hud = (sent, m)
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            parts.attitude = (sent, m)
            if compid == AUTOPILOT and parts.heartbeat is not None:
                return self._firmware_status(parts.heartbeat, sysid, parts, sent)
        elif mid == mav.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY:
            if m.array_id == TRUCK_STATE_ARRAY_ID and m.name == TRUCK_STATE_ARRAY_NAME:
                return self._truck_state(m, sysid, parts, sent)
        elif mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            if compid == AUTOPILOT and m.type == mav.MAV_TYPE_GROUND_ROVER and m.autopilot != mav.MAV_AUTOPILOT_INVALID:
                parts.heartbeat = (sent, m)
        elif mid == mav.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE:
            var = m.covariance[0]
            if not (math.isfinite(var) and var >= 0):
                raise _bad("VISION_POSITION_ESTIMATE covariance[0] is not a variance")
            return PositionFix(sysid - 1, _num(m.y, "y"), _num(m.x, "x"), math.sqrt(var))
        elif mid == mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if m.coordinate_frame not in BODY_FRAMES:
                return None  # a position target in a world frame: not a drive set-point
            truck = self._target(m.target_system)
            if truck is None:
                return None
            enable = not m.type_mask & mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
            return DriveCommand(truck, _num(m.vx, "vx"), _num(m.yaw, "yaw"), enable)
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_LONG:
            return self._acked_command(m, sysid, compid)
        return None

    def _acked_command(self, m: mav.MAVLink_message, sysid: int, compid: int) -> Message | None:
        """:meth:`_command`, keeping a firmware's commands (its own or broadcast) for their COMMAND_ACK."""
        mine = self.local_truck is not None and m.target_system in (0, self.local_truck + 1)
        del self.commands[:-MAX_COMMANDS_KEPT]  # nobody taking them (a link without a firmware): keep the last few
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        try:
            msg = self._command(m, sysid)
        except LinkDecodeError:
            if mine:
                self.commands.append(CommandSeen(sysid, compid, m.command, None, False, params))
            raise
        if mine:
            self.commands.append(CommandSeen(sysid, compid, m.command, msg, True, params))
        return msg

    def refuse_stale(self, msg: Message) -> None:
        """The decoder refused ``msg`` as stale: its command, if it was one, was not obeyed."""
        if self.commands and self.commands[-1].message is msg:
            self.commands[-1] = replace(self.commands[-1], stale=True)

    def _target(self, target_system: int) -> int | None:
        if target_system == 0:
            return self.local_truck
        if target_system > MAX_TRUCK + 1:
            return None
        return target_system - 1

    def _command(self, m: mav.MAVLink_message, sysid: int) -> Message | None:
        if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            truck = self._target(m.target_system)
            if truck is None:
                return None
            if m.param1 not in (0.0, 1.0):
                raise _bad(f"ARM_DISARM param1={m.param1!r}")
            return ArmCommand(truck, m.param1 == 1.0)
        if m.command == mav.MAV_CMD_DO_FLIGHTTERMINATION:
            p1, p2 = _num(m.param1, "param1"), _num(m.param2, "param2")
            source = _int_of(p2, "param2", GCS_SYSID + 1) - 1 if p2 != 0.0 else sysid - 1
            return EStop(source, p1 >= 0.5)
        return None

    def _fresh(self, part: tuple[float, mav.MAVLink_message] | None, sent: float, kind: type) -> bool:
        return part is not None and sent - part[0] <= stale_after_s(kind)

    def _truck_state(self, m: mav.MAVLink_message, sysid: int, parts: _Parts, sent: float) -> TruckState:
        lpn = parts.lpn
        if lpn is None or lpn[1].time_boot_ms * 1000 != m.time_usec or not self._fresh(lpn, sent, TruckState):
            raise LinkDecodeError(Reason.INCOMPLETE, f"TruckState of system {sysid}: LOCAL_POSITION_NED missing")
        parts.lpn = None
        d = m.data
        p = lpn[1]
        return TruckState(
            truck=sysid - 1,
            x_m=_num(p.y, "y"),
            y_m=_num(p.x, "x"),
            heading_rad=_num(d[0], "heading"),
            speed_mps=_num(d[1], "speed"),
            cell=_int_of(d[2], "cell", _FLOAT24),
            loaded=bool(_int_of(d[3], "loaded", 2)),
            in_service=bool(_int_of(d[4], "in_service", 2)),
            delivered=_int_of(d[5], "delivered", _FLOAT24),
            action=_int_of(d[6], "action", _FLOAT24),
        )

    def _firmware_status(self, beat: tuple[float, mav.MAVLink_message], sysid: int, parts: _Parts,
                         sent: float) -> FirmwareStatus:
        status, hud, att = parts.sys_status, parts.vfr_hud, parts.attitude
        if (
            status is None
            or hud is None
            or att is None
            or not all(self._fresh(p, sent, FirmwareStatus) for p in (status, hud))
            or sent - beat[0] > HEARTBEAT_STALE_S
        ):
            raise LinkDecodeError(Reason.INCOMPLETE, f"FirmwareStatus of system {sysid}: a part is missing or old")
        hb = beat[1]
        mv = status[1].voltage_battery
        return FirmwareStatus(
            truck=sysid - 1,
            armed=bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
            estop=hb.system_status == mav.MAV_STATE_EMERGENCY,
            wheel_speed_mps=_num(hud[1].groundspeed, "groundspeed"),
            yaw_rate_rps=_num(att[1].yawspeed, "yawspeed"),
            battery_v=float("nan") if mv == 0xFFFF else mv / 1000.0,
        )
