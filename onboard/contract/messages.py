"""The messages trucks and firmware exchange, independent of the wire.

Both links (CAN and MAVLink) carry exactly these; :data:`RATES` is the one
table of nominal rates, and a message is *stale* once it is older than
:data:`STALE_PERIODS` times its period (the openpilot rule).

Each message is a dataclass (equality, hash, ``repr``, :func:`dataclasses.replace`) whose fields are
``Final``: mypy refuses an assignment to one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

STALE_PERIODS = 10


@dataclass(unsafe_hash=True, slots=True)
class TruckState:
    """A truck's broadcast state, sent to its peers (and the ground station)."""

    truck: Final[int]
    x_m: Final[float]
    y_m: Final[float]
    heading_rad: Final[float]
    speed_mps: Final[float]
    cell: Final[int]  # map-matched cell of the site's cell graph
    loaded: Final[bool]
    in_service: Final[bool]
    delivered: Final[int]  # loads this truck has dumped so far
    action: Final[int]  # the action it is executing


@dataclass(unsafe_hash=True, slots=True)
class TruckPose(TruckState):
    """A truck's new pose before the rest of its broadcast: a link that carries a ``TruckState`` in parts
    (CAN: a pose frame, then a task frame) hands on the pose part at once, so a lost second part still
    moves the peer's track.

    Only ``x_m``, ``y_m`` and ``heading_rad`` are new; the other fields are those of the sender's last
    whole ``TruckState``. A receiver fuses the position alone, and where the whole state with this pose
    follows, its speed alone. No node sends one.
    """


@dataclass(unsafe_hash=True, slots=True)
class FirmwareStatus:
    """Low-level firmware -> runtime: heartbeat plus wheel odometry."""

    truck: Final[int]
    armed: Final[bool]
    estop: Final[bool]
    wheel_speed_mps: Final[float]
    yaw_rate_rps: Final[float]
    battery_v: Final[float]


@dataclass(unsafe_hash=True, slots=True)
class PositionFix:
    """An absolute position fix (UWB / RTK / motion capture), map frame, metres."""

    truck: Final[int]
    x_m: Final[float]
    y_m: Final[float]
    sigma_m: Final[float]


@dataclass(unsafe_hash=True, slots=True)
class DriveCommand:
    """Runtime -> firmware: speed and steering set-points. ``enable`` False brakes."""

    truck: Final[int]
    speed_mps: Final[float]
    steer_rad: Final[float]
    enable: Final[bool]


@dataclass(unsafe_hash=True, slots=True)
class ArmCommand:
    """Runtime (or an operator) -> firmware: arm or disarm the drive."""

    truck: Final[int]
    arm: Final[bool]


@dataclass(unsafe_hash=True, slots=True)
class EStop:
    """Emergency stop, from any node; ``engaged`` False releases it."""

    source: Final[int]
    engaged: Final[bool]


Message = TruckState | FirmwareStatus | PositionFix | DriveCommand | ArmCommand | EStop

OPERATOR_ESTOP_SOURCE = 15  # the e-stop source of a ground station (the DBC's operator console; CAN carries 0..15)
MONITOR_ESTOP_SOURCE = 14  # the ROS 2 monitor's own (coophaul monitor --estop): its release clears only its stop

# Nominal rates in Hz: the single source for send periods and staleness.
RATES: dict[type, float] = {
    TruckState: 10.0,  # and sooner when speed or move change (onboard.runtime.loop, STATE_SPEED_CHANGE_FRACTION)
    FirmwareStatus: 50.0,
    PositionFix: 10.0,
    DriveCommand: 50.0,
    ArmCommand: 1.0,
    EStop: 10.0,
}


# Every message kind, in a stable order (the order of RATES).
KINDS: tuple[type, ...] = tuple(RATES)


def period_s(kind: type) -> float:
    """The nominal period of a kind of :data:`KINDS`; a ``TruckPose``, a part of each ``TruckState``, has its."""
    return 1.0 / RATES[TruckState if kind is TruckPose else kind]


def stale_after_s(kind: type) -> float:
    """Age after which a message of this kind no longer counts (10x its period)."""
    return STALE_PERIODS * period_s(kind)


def truck_of(msg: Message) -> int:
    """The truck a message is about: its sender for states and e-stops, its addressee for commands.

    Freshness is tracked per (kind, truck_of(msg)), so "is truck 2's state fresh" has one answer.
    """
    return msg.source if isinstance(msg, EStop) else msg.truck
