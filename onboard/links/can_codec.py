"""Message <-> CAN frame, with the E2E checks: the CAN side of the wire, free of any bus.

:class:`CanEncoder` turns a message into ``(arbitration_id, data)`` frames, filling
in the rolling counter and the CRC. :class:`CanDecoder` checks one received frame
(id, DLC, CRC, counter, age) and returns the message it completes or raises
:class:`~onboard.links.errors.LinkDecodeError` with the reason. A ``TruckState`` takes two
frames sharing a counter, its task half sent first: the pose half completes it. A pose half
whose task half was lost gives a :class:`~onboard.contract.messages.TruckPose` (the new pose,
the rest from the sender's last task half, if that is under 10 periods old), so the loss
costs the peer's track nothing but the speed, and each broadcast is delivered once. Where the
bus reorders the halves (a controller that sends by priority: the pose id is the lower), the
pose half is a ``TruckPose`` and the task half that follows completes the whole state.
Both are pure apart from their counter state, so the fuzzer and the
tests drive them without a bus.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cantools.database

from onboard.contract.messages import (
    ArmCommand,
    DriveCommand,
    EStop,
    FirmwareStatus,
    Message,
    PositionFix,
    TruckPose,
    TruckState,
    stale_after_s,
    truck_of,
)
from onboard.links.base import Clock
from onboard.links.can_schema import MAX_TRUCK, CanSchema, FrameSpec, load_schema
from onboard.links.e2e import SequenceCheck, e2e_crc
from onboard.links.errors import LinkDecodeError, LinkEncodeError, Reason

COUNTER_MODULO = 256
DEFAULT_MAX_COUNTER_DELTA = 3  # up to two frames of one id may be lost in a row

# DBC frame -> ((dataclass field, DBC signal, python type), ...). The truck is in the id, not here.
LAYOUT: dict[str, tuple[tuple[str, str, type], ...]] = {
    "EStop": (("engaged", "Engaged", bool),),
    "DriveCommand": (("enable", "Enable", bool), ("speed_mps", "Speed", float), ("steer_rad", "Steer", float)),
    "ArmCommand": (("arm", "Arm", bool),),
    "FirmwareStatus": (
        ("armed", "Armed", bool),
        ("estop", "EStop", bool),
        ("wheel_speed_mps", "WheelSpeed", float),
        ("yaw_rate_rps", "YawRate", float),
        ("battery_v", "BatteryV", float),
    ),
    "PositionFix": (("x_m", "X", float), ("y_m", "Y", float), ("sigma_m", "Sigma", float)),
    "TruckStatePose": (("x_m", "X", float), ("y_m", "Y", float), ("heading_rad", "Heading", float)),
    "TruckStateTask": (
        ("speed_mps", "Speed", float),
        ("cell", "Cell", int),
        ("delivered", "Delivered", int),
        ("action", "Action", int),
        ("loaded", "Loaded", bool),
        ("in_service", "InService", bool),
    ),
}

# The frames of each kind, in send order (a TruckState's task half goes first, so its pose half, the lower id,
# completes it or stands alone as a TruckPose).
FRAMES_OF: dict[type, tuple[str, ...]] = {
    EStop: ("EStop",),
    DriveCommand: ("DriveCommand",),
    ArmCommand: ("ArmCommand",),
    FirmwareStatus: ("FirmwareStatus",),
    PositionFix: ("PositionFix",),
    TruckState: ("TruckStateTask", "TruckStatePose"),
}


def _wrap_heading(h: float, step: float) -> float:
    """Wrap to [-pi, pi) and snap to the signal's grid, so rounding can never leave the signal range."""
    raw = round(h / step)
    half = round(math.pi / step)
    raw = (raw + half) % (2 * half) - half
    return raw * step


class CanEncoder:
    """Messages to ``(arbitration_id, data)`` frames; keeps one rolling counter per identifier."""

    def __init__(self, schema: CanSchema | None = None) -> None:
        self.schema = schema or load_schema()
        self.counters: dict[int, int] = {}
        self._specs = {kind: tuple(self.schema.by_name[n] for n in names) for kind, names in FRAMES_OF.items()}
        self._heading_step = float(self.schema.by_name["TruckStatePose"].dbc.get_signal_by_name("Heading").scale)
        # (frame, signal) -> (min, max, unit), so an out-of-range value is reported by its field name.
        self._ranges = {
            (spec.name, sig.name): (sig.minimum, sig.maximum, sig.unit or "")
            for spec in self.schema.by_name.values()
            for sig in spec.dbc.signals
        }

    def encode(self, msg: Message) -> list[tuple[int, bytes]]:
        kind = type(msg)
        specs = self._specs.get(kind)
        if specs is None:
            raise LinkEncodeError(f"{kind.__name__}: no CAN frame carries this message kind")
        truck = truck_of(msg)
        who = "source" if kind is EStop else "truck"
        if not isinstance(truck, int) or not 0 <= truck <= MAX_TRUCK:
            raise LinkEncodeError(f"{kind.__name__}.{who}={truck!r}: CAN ids carry trucks 0..{MAX_TRUCK}")
        # All frames of one message share one counter (the receiver pairs TruckState halves by it),
        # and the counters move only once every frame has encoded.
        counter = (self.counters.get(specs[0].base_id | truck, -1) + 1) % COUNTER_MODULO
        frames = [self._frame(spec, truck, counter, msg) for spec in specs]
        for arb, _ in frames:
            self.counters[arb] = counter
        return frames

    def _frame(self, spec: FrameSpec, truck: int, counter: int, msg: Message) -> tuple[int, bytes]:
        arb = spec.base_id | truck
        values: dict[str, float | int] = {"CRC": 0, "Counter": counter}
        for fld, sig, typ in LAYOUT[spec.name]:
            v = getattr(msg, fld)
            where = f"{type(msg).__name__}.{fld}"
            if typ is bool:
                if not isinstance(v, bool | int) or v not in (0, 1):
                    raise LinkEncodeError(f"{where}={v!r}: expected a bool")
                values[sig] = int(v)
            elif typ is int:
                if isinstance(v, bool) or not isinstance(v, int):
                    raise LinkEncodeError(f"{where}={v!r}: expected an int")
                values[sig] = v
            else:
                if not isinstance(v, int | float) or not math.isfinite(v):
                    raise LinkEncodeError(f"{where}={v!r}: expected a finite number")
                values[sig] = _wrap_heading(float(v), self._heading_step) if sig == "Heading" else float(v)
            lo, hi, unit = self._ranges[(spec.name, sig)]
            if (lo is not None and values[sig] < lo) or (hi is not None and values[sig] > hi):
                raise LinkEncodeError(f"{where}={v!r}: outside the CAN signal range {lo}..{hi} {unit}".rstrip())
        try:
            body = bytearray(spec.dbc.encode(values, scaling=True, padding=False, strict=True))
        except (cantools.database.EncodeError, ValueError, OverflowError) as err:
            raise LinkEncodeError(f"{type(msg).__name__}: {err}") from err
        body[0] = e2e_crc(spec.data_id | truck, body[1:])
        return arb, bytes(body)


@dataclass(slots=True)
class _PoseHalf:
    counter: int
    values: dict[str, float | int]


@dataclass(frozen=True, slots=True)
class _TaskHalf:
    counter: int
    fields: dict[str, object]
    at: float  # when it was received
    paired: bool  # whether its pose half came


class CanDecoder:
    """Checks and decodes received frames; one per receiving node (it holds counter state).

    Checks, in order: a standard data frame (else ``malformed``/``unknown_id``), an id
    in the schema (``unknown_id``), the DBC's DLC (``malformed``), the E2E CRC
    (``bad_crc``), the rolling counter (``replay``/``counter_jump``), the age
    against 10x the kind's period (``stale``). ``now``/``timestamp`` are wall-clock
    seconds, the clock python-can stamps frames with.
    """

    def __init__(
        self,
        schema: CanSchema | None = None,
        *,
        max_counter_delta: int | None = DEFAULT_MAX_COUNTER_DELTA,
        wall_clock: Clock = time.time,
    ) -> None:
        self.schema = schema or load_schema()
        self.sequence = SequenceCheck(COUNTER_MODULO, max_counter_delta)
        self._clock = wall_clock
        self._poses: dict[int, _PoseHalf] = {}  # a pose half no task half completed (yet: the bus may reorder)
        self._tasks: dict[int, _TaskHalf] = {}  # each truck's last checked task half
        self._task_fresh_s = stale_after_s(TruckState)

    def decode(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        timestamp: float | None = None,
        *,
        extended: bool = False,
        remote: bool = False,
        fd: bool = False,
        error: bool = False,
    ) -> Message | None:
        if error or remote or fd:
            raise LinkDecodeError(Reason.MALFORMED, "error, remote or FD frame")
        if extended:
            raise LinkDecodeError(Reason.UNKNOWN_ID, f"extended id 0x{arbitration_id:X}")
        found = self.schema.lookup(arbitration_id)
        if found is None:
            raise LinkDecodeError(Reason.UNKNOWN_ID, f"id 0x{arbitration_id:X}")
        spec, truck = found
        if len(data) != spec.length:
            raise LinkDecodeError(Reason.MALFORMED, f"{spec.name} DLC {len(data)} != {spec.length}")
        if data[0] != e2e_crc(spec.data_id | truck, data[1:]):
            raise LinkDecodeError(Reason.BAD_CRC, f"{spec.name} 0x{arbitration_id:X}")
        now = self._clock()
        counter = data[1]
        self.sequence.check(arbitration_id, counter, now, spec.stale_after_s)
        if timestamp is not None and now - timestamp > spec.stale_after_s:
            raise LinkDecodeError(Reason.STALE, f"{spec.name} {now - timestamp:.3f} s old")
        values = spec.dbc.decode(bytes(data), decode_choices=False, scaling=True)
        return self._assemble(spec, truck, counter, values, now)

    def _assemble(self, spec: FrameSpec, truck: int, counter: int, values: dict, now: float) -> Message | None:
        name = spec.name
        if name == "TruckStateTask":
            last = self._tasks.get(truck)
            self._tasks[truck] = _TaskHalf(counter, _fields(name, values), now, False)
            pose = self._poses.pop(truck, None)
            if pose is not None and pose.counter == counter:  # reordered: its pose half came first
                return self._whole(truck, pose.values)
            if last is not None and not last.paired:
                raise LinkDecodeError(Reason.INCOMPLETE, f"TruckState of truck {truck}: pose half missing")
            return None  # its pose half completes it
        if name == "TruckStatePose":
            task = self._tasks.get(truck)
            if task is not None and task.counter == counter and not task.paired:
                return self._whole(truck, values)
            self._poses[truck] = _PoseHalf(counter, values)
            if task is None or now - task.at > self._task_fresh_s:
                return None  # no recent task part to go with it: the whole state waits for its own
            return TruckPose(truck=truck, **_fields(name, values), **task.fields)
        fields = _fields(name, values)
        if spec.kind is EStop:
            return EStop(source=truck, **fields)
        return spec.kind(truck=truck, **fields)

    def _whole(self, truck: int, pose_values: dict) -> TruckState:
        """The state of the last task half and the pose half with its counter; the task half is now paired."""
        task = self._tasks[truck]
        self._tasks[truck] = replace(task, paired=True)
        return TruckState(truck=truck, **_fields("TruckStatePose", pose_values), **task.fields)


def _fields(name: str, values: dict) -> dict[str, object]:
    out: dict[str, object] = {}
    for fld, sig, typ in LAYOUT[name]:
        v = values[sig]
        out[fld] = bool(v) if typ is bool else int(v) if typ is int else float(v)
    return out
