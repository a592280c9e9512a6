"""The messages trucks and firmware exchange, independent of the wire.

Both links (CAN and MAVLink) carry exactly these; :data:`RATES` is the one
table of nominal rates, and a message is *stale* once it is older than
:data:`STALE_PERIODS` times its period (the openpilot rule).
"""

from __future__ import annotations

from dataclasses import dataclass

STALE_PERIODS = 10


@dataclass(frozen=True)
class TruckState:
    """A truck's broadcast state, sent to its peers (and the ground station)."""

    truck: int
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    cell: int  # map-matched cell of the site's cell graph
    loaded: bool
    in_service: bool
    delivered: int  # loads this truck has dumped so far
    action: int  # the action it is executing


@dataclass(frozen=True)
class FirmwareStatus:
    """Low-level firmware -> runtime: heartbeat plus wheel odometry."""

    truck: int
    armed: bool
    estop: bool
    wheel_speed_mps: float
    yaw_rate_rps: float
    battery_v: float


@dataclass(frozen=True)
class PositionFix:
    """An absolute position fix (UWB / RTK / motion capture), map frame, metres."""

    truck: int
    x_m: float
    y_m: float
    sigma_m: float


@dataclass(frozen=True)
class DriveCommand:
    """Runtime -> firmware: speed and steering set-points. ``enable`` False brakes."""

    truck: int
    speed_mps: float
    steer_rad: float
    enable: bool


@dataclass(frozen=True)
class ArmCommand:
    """Runtime (or an operator) -> firmware: arm or disarm the drive."""

    truck: int
    arm: bool


@dataclass(frozen=True)
class EStop:
    """Emergency stop, from any node; ``engaged`` False releases it."""

    source: int
    engaged: bool


Message = TruckState | FirmwareStatus | PositionFix | DriveCommand | ArmCommand | EStop

OPERATOR_ESTOP_SOURCE = 15  # the e-stop source of a ground station (the DBC's operator console; CAN carries 0..15)
MONITOR_ESTOP_SOURCE = 14  # the ROS 2 monitor's own (coophaul monitor --estop): its release clears only its stop

# Nominal rates in Hz: the single source for send periods and staleness.
RATES: dict[type, float] = {
    TruckState: 10.0,  # and sooner when the speed or the move changes (onboard.runtime, STATE_SPEED_CHANGE_FRACTION)
    FirmwareStatus: 50.0,
    PositionFix: 10.0,
    DriveCommand: 50.0,
    ArmCommand: 1.0,
    EStop: 10.0,
}


# Every message kind, in a stable order (the order of RATES).
KINDS: tuple[type, ...] = tuple(RATES)


def period_s(kind: type) -> float:
    return 1.0 / RATES[kind]


def stale_after_s(kind: type) -> float:
    """Age after which a message of this kind no longer counts (10x its period)."""
    return STALE_PERIODS * period_s(kind)


def truck_of(msg: Message) -> int:
    """The truck a message is about: its sender for states and e-stops, its addressee for commands.

    Freshness is tracked per (kind, truck_of(msg)), so "is truck 2's state fresh" has one answer.
    """
    return msg.source if isinstance(msg, EStop) else msg.truck
