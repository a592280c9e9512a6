"""The one boundary every link implements: :class:`Link`, plus what all links share.

A link moves :mod:`onboard.contract.messages` dataclasses between nodes and says nothing
about the wire to its caller. What lives here, once, for every link:

* ``recv`` semantics (timeout, a bounded drain when flooded, nothing raised for bad frames);
* routing by :class:`Role` (a runtime gets its own firmware's status and its peers'
  states; a firmware gets its own commands; everyone gets e-stops);
* :class:`LinkStats`: frames seen, messages delivered, valid-but-not-for-us, and
  rejections counted by :class:`~onboard.links.errors.Reason`;
* :class:`Freshness`: when each (kind, truck) was last heard, judged by the
  10x-period rule of :func:`onboard.contract.messages.stale_after_s`.

Subclasses override only ``_send``, ``_poll`` and ``_close`` (the python-can
``BusABC`` shape) and write down in ``guarantees`` what they promise.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from types import TracebackType
from typing import ClassVar, Self

from onboard.contract.messages import (
    ArmCommand,
    DriveCommand,
    EStop,
    FirmwareStatus,
    Message,
    PositionFix,
    TruckState,
    stale_after_s,
    truck_of,
)
from onboard.links.errors import LinkClosedError, LinkDecodeError, Reason

Clock = Callable[[], float]


class Role(StrEnum):
    """Which messages a link delivers to its owner (the rest are counted as ``ignored``)."""

    RUNTIME = "runtime"  # own FirmwareStatus and PositionFix, other trucks' TruckState, every EStop
    FIRMWARE = "firmware"  # own DriveCommand and ArmCommand, every EStop
    MONITOR = "monitor"  # everything (ground station, recorder)


def addressed_to(role: Role, truck: int | None, kind: type, subject: int) -> bool:
    """Whether a message of ``kind`` about truck ``subject`` is for a ``role`` node of ``truck``."""
    if role is Role.MONITOR or kind is EStop:
        return True
    if role is Role.RUNTIME:
        if issubclass(kind, TruckState):  # a TruckPose too: the part of a peer's state that came
            return subject != truck
        return subject == truck and kind in (FirmwareStatus, PositionFix)
    return subject == truck and kind in (DriveCommand, ArmCommand)


def _zero_reasons() -> dict[Reason, int]:
    return dict.fromkeys(Reason, 0)


@dataclass
class LinkStats:
    """Counters a link keeps; ``rejected`` has every :class:`Reason` as a key (zero until it happens)."""

    frames: int = 0  # raw frames (CAN) or packets (MAVLink) that reached the decoder
    delivered: int = 0  # messages handed to the caller by recv()
    ignored: int = 0  # valid messages addressed to another role or truck
    dropped: int = 0  # frames lost to a full receive buffer before they were decoded
    own_id: int = 0  # truck states that claim this link's own truck: another node broadcasting as this truck
    rejected: dict[Reason, int] = field(default_factory=_zero_reasons)

    def reject(self, reason: Reason) -> None:
        self.rejected[reason] += 1

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, object]:
        return {
            "frames": self.frames,
            "delivered": self.delivered,
            "ignored": self.ignored,
            "dropped": self.dropped,
            "own_id": self.own_id,
            "rejected": {r.value: n for r, n in self.rejected.items()},
        }


class Freshness:
    """Last-receive time per (kind, truck); a message is fresh while younger than 10x its period.

    Times come from ``clock`` (monotonic by default), so a wall-clock step cannot
    make a dead peer look alive. ``now`` arguments use the same clock.
    """

    def __init__(self, clock: Clock = time.monotonic) -> None:
        self._clock = clock
        self._last: dict[tuple[type, int], float] = {}

    def mark(self, msg: Message, now: float | None = None) -> None:
        self._last[(type(msg), truck_of(msg))] = self._clock() if now is None else now

    def last_seen(self, kind: type, truck: int) -> float | None:
        return self._last.get((kind, truck))

    def age(self, kind: type, truck: int, now: float | None = None) -> float:
        """Seconds since (kind, truck) was last delivered; ``inf`` if never."""
        last = self._last.get((kind, truck))
        if last is None:
            return float("inf")
        return (self._clock() if now is None else now) - last

    def is_fresh(self, kind: type, truck: int, now: float | None = None) -> bool:
        return self.age(kind, truck, now) <= stale_after_s(kind)


class Link(ABC):
    """A bidirectional, message-level link for one node (a truck's runtime or firmware, or a monitor).

    ``send`` encodes and transmits one message (raising
    :class:`~onboard.links.errors.LinkEncodeError` if it cannot be put on the
    wire). ``recv`` returns the next message addressed to this node, or ``None``
    once ``timeout`` seconds pass (``0`` polls, ``None`` blocks). Frames that fail
    a check are counted in ``stats.rejected`` and skipped, never raised. Not
    thread-safe: one thread owns a link.
    """

    guarantees: ClassVar[str] = ""
    # recv(timeout) keeps decoding frames that are already queued after its deadline, up to this
    # many, so a flood of bad frames delays the caller's loop by a bounded amount and never hangs it.
    DRAIN_BUDGET: ClassVar[int] = 1000

    def __init__(self, *, truck: int | None, role: Role, clock: Clock = time.monotonic) -> None:
        self.truck = truck
        self.role = role
        self.stats = LinkStats()
        self.freshness = Freshness(clock)
        self._clock = clock
        self._inbox: deque[Message] = deque()
        self._closed = False

    # -- what subclasses provide -------------------------------------------------------------------
    @abstractmethod
    def _send(self, msg: Message) -> None:
        """Encode and transmit one message."""

    @abstractmethod
    def _poll(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` for one raw unit, decode it through :meth:`_take`; False if none came."""

    @abstractmethod
    def _close(self) -> None:
        """Release the transport."""

    # -- the boundary ------------------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        self._check_open()
        self._send(msg)

    def recv(self, timeout: float | None = 0.0) -> Message | None:
        self._check_open()
        deadline = None if timeout is None else self._clock() + max(0.0, timeout)
        budget = self.DRAIN_BUDGET
        while not self._inbox:
            wait = None if deadline is None else max(0.0, deadline - self._clock())
            if wait == 0.0:
                if budget == 0:
                    return None
                budget -= 1
            if not self._poll(wait) and wait == 0.0:
                return None
        return self._inbox.popleft()

    def recv_queued(self, limit: int) -> list[Message]:
        """Every message already waiting, in arrival order, without waiting for more; at most ``limit``,
        so a flood cannot stall the caller's loop (the rest stays queued for the next call)."""
        out: list[Message] = []
        while len(out) < limit:
            msg = self.recv(0.0)
            if msg is None:
                break
            out.append(msg)
        return out

    def recv_backlog(self, limit: int, quiet_s: float, max_s: float) -> list[Message]:
        """What :meth:`recv_queued` gives, and then what goes on coming in with no pause of ``quiet_s``,
        for at most ``max_s``: a backlog whole. After a stall of the caller's process, a link that reads
        in a thread of its own (CAN) may still be parsing the backlog when the caller wakes; what a
        drain then missed would come in over the next ticks and pass for news of those ticks."""
        out = self.recv_queued(limit)
        end = self._clock() + max_s
        while len(out) < limit:
            wait = min(quiet_s, end - self._clock())
            if wait <= 0.0:
                break
            msg = self.recv(wait)
            if msg is None:
                break
            out.append(msg)
        return out

    def is_fresh(self, kind: type, truck: int, now: float | None = None) -> bool:
        """Whether (kind, truck) was delivered within 10x its period (``now`` on the link's clock)."""
        return self.freshness.is_fresh(kind, truck, now)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- helpers for subclasses --------------------------------------------------------------------
    def _take(self, decode: Callable[[], Message | None]) -> bool:
        """Run one decode step, count its outcome, queue its message if it is for us; True if it passed."""
        self.stats.frames += 1
        try:
            msg = decode()
        except LinkDecodeError as err:
            self.stats.reject(err.reason)
            return False
        if msg is not None:
            if addressed_to(self.role, self.truck, type(msg), truck_of(msg)):
                self.stats.delivered += 1
                self.freshness.mark(msg)
                self._inbox.append(msg)
            else:
                self.stats.ignored += 1
                if type(msg) is TruckState and self.truck is not None and truck_of(msg) == self.truck:
                    self.stats.own_id += 1
        return True

    def _check_open(self) -> None:
        if self._closed:
            raise LinkClosedError(f"{type(self).__name__} is closed")
