"""The CAN link: :class:`Link` over any python-can bus (``virtual``, ``slcan``, ``socketcan``, ...).

Every truck's runtime and firmware share one bus; frames are broadcast and each
node keeps what is addressed to it (see :class:`~onboard.links.base.Role`), so
peers exchange TruckState with no central node. A reader thread drains the bus
into a bounded buffer, so a frame's age is measured from when it reached this
process (or the kernel, for socketcan), not from when the caller got round to it.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from typing import Any, ClassVar

import can

from onboard.contract.messages import Message
from onboard.links.base import Link, Role
from onboard.links.can_codec import DEFAULT_MAX_COUNTER_DELTA, CanDecoder, CanEncoder
from onboard.links.can_schema import CanSchema, load_schema
from onboard.links.errors import LinkError, LinkInitError, LinkSendError
from onboard.links.slcan_bus import READ_TIMEOUT_S, SlcanBus

# Interfaces refused outright: udp_multicast sends beyond 127.0.0.0/8, which coophaul never does.
FORBIDDEN_INTERFACES = frozenset({"udp_multicast"})

DEFAULT_SEND_TIMEOUT_S = 0.05  # a 50 Hz loop must not stall on a busy bus
# pyserial reports a write timeout whenever the writing thread was preempted for longer than the
# timeout, even if every byte went out; on a loaded machine a short timeout turns CPU load into
# send errors, so serial adapters get a longer one.
SEND_TIMEOUTS_S: dict[str, float] = {"slcan": 0.5}


# A frame stamped further than this from our wall clock was stamped on another clock (some
# adapters count from their own power-up); its age is then taken from when the reader got it.
MAX_TIMESTAMP_SKEW_S = 60.0


def frame_time(frame: can.Message, arrival: float) -> float:
    """When the frame reached us, on the wall clock: the interface's stamp if it is on that clock."""
    return frame.timestamp if 0.0 <= arrival - frame.timestamp <= MAX_TIMESTAMP_SKEW_S else arrival


class _FrameBuffer:
    """Bounded, thread-safe frame queue between the reader thread and ``recv``; drops the oldest."""

    def __init__(self, maxlen: int) -> None:
        self._q: deque[tuple[can.Message, float]] = deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self.dropped = 0
        self.error: BaseException | None = None

    def put(self, frame: can.Message) -> None:
        stamped = (frame, frame_time(frame, time.time()))
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(stamped)
            self._cv.notify()

    def fail(self, err: BaseException) -> None:
        with self._cv:
            self.error = err
            self._cv.notify_all()

    def get(self, timeout: float | None) -> tuple[can.Message, float] | None:
        with self._cv:
            if not self._q and self.error is None and timeout != 0.0:
                self._cv.wait_for(lambda: self._q or self.error is not None, timeout)
            return self._q.popleft() if self._q else None


class CanLink(Link):
    """A node on a CAN bus: E2E-protected frames as laid out in ``onboard/contract/coophaul.dbc``."""

    guarantees: ClassVar[str] = (
        "Delivers each accepted message at most once; frames of one identifier in the order the bus "
        "carried them. Detects, per frame: corruption and frames moved to another identifier (CRC-8 over "
        "data id + payload), repetition (same counter), loss beyond max_counter_delta-1 frames (counter "
        "jump; the receiver resyncs, so one fault costs one frame), delay (older than 10x the kind's "
        "period), unknown identifiers and wrong DLCs; all are counted, none raised. No authentication: "
        "E2E protects against faults, not an attacker on the bus (use signed MAVLink for that). No "
        "retransmission. On python-can 'virtual' the bus is in-process, reliable and ordered; through "
        "the slcan hub it is ordered and drops frames only for a client that stops reading."
    )

    def __init__(
        self,
        bus: can.BusABC,
        *,
        truck: int | None,
        role: Role = Role.RUNTIME,
        max_counter_delta: int | None = DEFAULT_MAX_COUNTER_DELTA,
        schema: CanSchema | None = None,
        owns_bus: bool = True,
        buffer_frames: int = 8192,
        send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S,
    ) -> None:
        """Wrap an open python-can ``bus``; ``owns_bus`` shuts it down on :meth:`close`."""
        super().__init__(truck=truck, role=role)
        self.bus = bus
        self.schema = schema or load_schema()
        self.encoder = CanEncoder(self.schema)
        self.decoder = CanDecoder(self.schema, max_counter_delta=max_counter_delta)
        self._owns_bus = owns_bus
        self._send_timeout = send_timeout_s
        self._rx = _FrameBuffer(buffer_frames)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_bus, name=f"coophaul-can-rx {bus.channel_info}", daemon=True)
        self._reader.start()

    @classmethod
    def open(
        cls,
        interface: str = "virtual",
        channel: str = "coophaul",
        *,
        truck: int | None,
        role: Role = Role.RUNTIME,
        max_counter_delta: int | None = DEFAULT_MAX_COUNTER_DELTA,
        send_timeout_s: float | None = None,
        handshake_timeout_s: float = 2.0,
        **bus_kwargs: Any,
    ) -> CanLink:
        """Open ``can.Bus(interface=..., channel=..., **bus_kwargs)`` and wrap it.

        ``virtual``: ``channel`` names an in-process bus. ``slcan``: ``channel`` is a
        serial device or pty path (e.g. a port of :mod:`onboard.links.slcan_hub`);
        the 2 s post-open sleep python-can does for USB adapters is skipped unless
        ``sleep_after_open`` is given, and instead the adapter must answer a version
        query within ``handshake_timeout_s``: slcan commands are handled in order, so
        the answer proves the channel is open and frames sent from now on reach us.
        ``socketcan``: ``channel`` is ``can0`` etc.

        ``send_timeout_s`` None picks the interface's default (:data:`SEND_TIMEOUTS_S`).
        """
        if interface in FORBIDDEN_INTERFACES:
            raise LinkInitError(f"CAN interface {interface!r} is not allowed: it sends beyond 127.0.0.0/8")
        if interface == "slcan":
            bus_kwargs.setdefault("sleep_after_open", 0.0)
        try:
            # slcan: python-can's adapter with a reader that takes a chunk at a time (onboard.links.slcan_bus)
            bus = (SlcanBus(channel, **bus_kwargs) if interface == "slcan"
                   else can.Bus(interface=interface, channel=channel, **bus_kwargs))
            if interface == "slcan" and bus.get_version(handshake_timeout_s) == (None, None):
                bus.shutdown()
                raise LinkInitError(f"CAN slcan:{channel}: no slcan adapter answered within {handshake_timeout_s} s")
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as err:
            raise LinkInitError(f"CAN {interface}:{channel}: cannot open bus: {err}") from err
        if send_timeout_s is None:
            send_timeout_s = SEND_TIMEOUTS_S.get(interface, DEFAULT_SEND_TIMEOUT_S)
        return cls(bus, truck=truck, role=role, max_counter_delta=max_counter_delta, send_timeout_s=send_timeout_s)

    def _read_bus(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.bus.recv(READ_TIMEOUT_S)
            except Exception as err:  # the bus is gone; recv() raises it in the owner's thread
                if not self._stop.is_set():
                    self._rx.fail(err)
                return
            if frame is not None:
                self._rx.put(frame)

    def _send(self, msg: Message) -> None:
        for arb, data in self.encoder.encode(msg):
            self.send_raw(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def send_raw(self, frame: can.Message) -> None:
        """Put one frame on the bus as is (tools and tests that craft frames; no E2E added)."""
        self._check_open()
        try:
            self.bus.send(frame, timeout=self._send_timeout)
        except (can.CanError, OSError, ValueError) as err:
            raise LinkSendError(f"CAN {self.bus.channel_info}: cannot send 0x{frame.arbitration_id:X}: {err}") from err

    def _poll(self, timeout: float | None) -> bool:
        got = self._rx.get(timeout)
        self.stats.dropped = self._rx.dropped
        if got is None:
            if self._rx.error is not None:
                raise LinkError(f"CAN {self.bus.channel_info}: bus failed: {self._rx.error}") from self._rx.error
            return False
        frame, stamp = got
        decode = self.decoder.decode
        self._take(
            lambda: decode(
                frame.arbitration_id,
                frame.data,
                stamp,
                extended=frame.is_extended_id,
                remote=frame.is_remote_frame,
                fd=frame.is_fd,
                error=frame.is_error_frame,
            )
        )
        return True

    def _close(self) -> None:
        self._stop.set()
        self._reader.join(timeout=2.0)
        if self._owns_bus:
            # Closing a dead bus must not mask the error that made the caller close it.
            with contextlib.suppress(can.CanError, OSError):
                self.bus.shutdown()
