"""The messages trucks and firmware exchange, independent of the wire.

Both links (CAN and MAVLink) carry exactly these; :data:`RATES` is the one
table of nominal rates, and a message is *stale* once it is older than
:data:`STALE_PERIODS` times its period (the openpilot rule).

Each message is a dataclass (equality, hash, ``repr``, :func:`dataclasses.replace`) whose fields are
``Final``: mypy refuses an assignment to one, and in a truck's compiled install the field is read-only at
run time. The ``__init__`` is written out, not generated: mypyc compiles a written ``__init__`` to C, where
a generated one (``frozen=True``'s ``object.__setattr__`` per field) runs interpreted and took some 2.4 µs
per ``TruckState`` against 0.05 µs (``tests/onboard/test_records.py`` keeps each in step with its fields).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

STALE_PERIODS = 10


@dataclass(init=False, unsafe_hash=True, slots=True)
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

    def __init__(self, truck: int, x_m: float, y_m: float, heading_rad: float, speed_mps: float, cell: int,
                 loaded: bool, in_service: bool, delivered: int, action: int) -> None:
        self.truck = truck
        self.x_m = x_m
        self.y_m = y_m
        self.heading_rad = heading_rad
        self.speed_mps = speed_mps
        self.cell = cell
        self.loaded = loaded
        self.in_service = in_service
        self.delivered = delivered
        self.action = action


@dataclass(init=False, unsafe_hash=True, slots=True)
class FirmwareStatus:
    """Low-level firmware -> runtime: heartbeat plus wheel odometry."""

    truck: Final[int]
    armed: Final[bool]
    estop: Final[bool]
    wheel_speed_mps: Final[float]
    yaw_rate_rps: Final[float]
    battery_v: Final[float]

    def __init__(self, truck: int, armed: bool, estop: bool, wheel_speed_mps: float, yaw_rate_rps: float,
                 battery_v: float) -> None:
        self.truck = truck
        self.armed = armed
        self.estop = estop
        self.wheel_speed_mps = wheel_speed_mps
        self.yaw_rate_rps = yaw_rate_rps
        self.battery_v = battery_v


@dataclass(init=False, unsafe_hash=True, slots=True)
class PositionFix:
    """An absolute position fix (UWB / RTK / motion capture), map frame, metres."""

    truck: Final[int]
    x_m: Final[float]
    y_m: Final[float]
    sigma_m: Final[float]

    def __init__(self, truck: int, x_m: float, y_m: float, sigma_m: float) -> None:
        self.truck = truck
        self.x_m = x_m
        self.y_m = y_m
        self.sigma_m = sigma_m


@dataclass(init=False, unsafe_hash=True, slots=True)
class DriveCommand:
    """Runtime -> firmware: speed and steering set-points. ``enable`` False brakes."""

    truck: Final[int]
    speed_mps: Final[float]
    steer_rad: Final[float]
    enable: Final[bool]

    def __init__(self, truck: int, speed_mps: float, steer_rad: float, enable: bool) -> None:
        self.truck = truck
        self.speed_mps = speed_mps
        self.steer_rad = steer_rad
        self.enable = enable


@dataclass(init=False, unsafe_hash=True, slots=True)
class ArmCommand:
    """Runtime (or an operator) -> firmware: arm or disarm the drive."""

    truck: Final[int]
    arm: Final[bool]

    def __init__(self, truck: int, arm: bool) -> None:
        self.truck = truck
        self.arm = arm


@dataclass(init=False, unsafe_hash=True, slots=True)
class EStop:
    """Emergency stop, from any node; ``engaged`` False releases it."""

    source: Final[int]
    engaged: Final[bool]

    def __init__(self, source: int, engaged: bool) -> None:
        self.source = source
        self.engaged = engaged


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
