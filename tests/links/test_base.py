"""The shared boundary: routing by role, freshness, stats, recv's timeout and drain budget, the backend
table, the error tree, and what ``onboard.links`` may import.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections import deque

import pytest

from onboard.contract.messages import (
    KINDS,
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
from onboard.errors import CoophaulError
from onboard.links import LINKS, link_class
from onboard.links.base import Freshness, Link, LinkStats, Role, addressed_to
from onboard.links.errors import (
    LinkClosedError,
    LinkDecodeError,
    LinkEncodeError,
    LinkError,
    LinkInitError,
    LinkSendError,
    Reason,
)

from .harness import REPO, SAMPLES


class QueueLink(Link):
    """A link over a Python deque of callables: each unit is a decode step (returns a message or raises)."""

    def __init__(self, truck: int | None = 1, role: Role = Role.RUNTIME) -> None:
        super().__init__(truck=truck, role=role)
        self.units: deque = deque()
        self.sent: list[Message] = []

    def _send(self, msg: Message) -> None:
        self.sent.append(msg)

    def _poll(self, timeout: float | None) -> bool:
        if not self.units:
            if timeout:
                time.sleep(min(timeout, 0.01))
            return False
        self._take(self.units.popleft())
        return True

    def _close(self) -> None:
        self.units.clear()


@pytest.mark.parametrize(
    ("role", "kind", "subject", "expected"),
    [
        (Role.RUNTIME, FirmwareStatus, 1, True),
        (Role.RUNTIME, FirmwareStatus, 2, False),
        (Role.RUNTIME, PositionFix, 1, True),
        (Role.RUNTIME, TruckState, 2, True),
        (Role.RUNTIME, TruckState, 1, False),  # its own state echoed back
        (Role.RUNTIME, DriveCommand, 1, False),
        (Role.RUNTIME, EStop, 5, True),
        (Role.FIRMWARE, DriveCommand, 1, True),
        (Role.FIRMWARE, DriveCommand, 2, False),
        (Role.FIRMWARE, ArmCommand, 1, True),
        (Role.FIRMWARE, TruckState, 2, False),
        (Role.FIRMWARE, EStop, 9, True),
        (Role.MONITOR, DriveCommand, 3, True),
        (Role.MONITOR, TruckState, 0, True),
    ],
)
def test_routing_table(role: Role, kind: type, subject: int, expected: bool) -> None:
    assert addressed_to(role, 1, kind, subject) is expected


def test_truck_of_every_kind() -> None:
    assert [truck_of(SAMPLES[k]) for k in KINDS] == [1] * len(KINDS)
    assert truck_of(EStop(7, True)) == 7


def test_freshness_is_ten_periods() -> None:
    f = Freshness(clock=lambda: 100.0)
    assert not f.is_fresh(DriveCommand, 1) and f.age(DriveCommand, 1) == float("inf")
    f.mark(DriveCommand(1, 0.0, 0.0, True))
    assert f.last_seen(DriveCommand, 1) == 100.0
    assert f.is_fresh(DriveCommand, 1, now=100.0 + stale_after_s(DriveCommand) - 1e-6)
    assert not f.is_fresh(DriveCommand, 1, now=100.0 + stale_after_s(DriveCommand) + 1e-6)
    assert not f.is_fresh(DriveCommand, 2, now=100.0)
    assert stale_after_s(DriveCommand) == pytest.approx(0.2) and stale_after_s(ArmCommand) == pytest.approx(10.0)


def test_stats_count_every_reason() -> None:
    s = LinkStats()
    s.reject(Reason.BAD_CRC)
    d = s.as_dict()
    assert set(d["rejected"]) == {r.value for r in Reason}  # type: ignore[arg-type]
    assert s.rejected["bad_crc"] == 1 and s.rejected_total == 1
    required = {"bad_crc", "counter_jump", "stale", "unknown_id", "replay", "unsigned", "malformed", "mavlink1"}
    assert required <= {r.value for r in Reason}


def test_recv_counts_rejects_routes_and_delivers_in_order() -> None:
    link = QueueLink(truck=1, role=Role.FIRMWARE)

    def bad() -> Message:
        raise LinkDecodeError(Reason.BAD_CRC)

    link.units.extend([bad, lambda: DriveCommand(2, 0, 0, True), lambda: None, lambda: DriveCommand(1, 0, 0, True)])
    link.units.append(lambda: ArmCommand(1, True))
    assert link.recv(0.0) == DriveCommand(1, 0, 0, True)
    assert link.recv(0.0) == ArmCommand(1, True)
    assert link.recv(0.0) is None
    assert (link.stats.frames, link.stats.delivered, link.stats.ignored) == (5, 2, 1)
    assert link.stats.rejected[Reason.BAD_CRC] == 1
    assert link.is_fresh(ArmCommand, 1) and not link.is_fresh(FirmwareStatus, 1)


def test_recv_timeout_and_drain_budget() -> None:
    link = QueueLink()
    t0 = time.monotonic()
    assert link.recv(0.05) is None
    assert 0.04 <= time.monotonic() - t0 < 0.5

    def bad() -> Message:
        raise LinkDecodeError(Reason.UNKNOWN_ID)

    link.units.extend([bad] * (3 * Link.DRAIN_BUDGET))
    assert link.recv(0.0) is None
    assert link.stats.frames == Link.DRAIN_BUDGET  # a poll that is already late drains a bounded amount
    assert link.recv(0.0) is None and link.recv(0.0) is None
    assert link.stats.rejected[Reason.UNKNOWN_ID] == 3 * Link.DRAIN_BUDGET


def test_recv_queued_takes_what_is_waiting_up_to_its_limit() -> None:
    link = QueueLink(truck=1, role=Role.FIRMWARE)
    link.units.extend([lambda k=k: DriveCommand(1, float(k), 0, True) for k in range(5)])
    assert [m.speed_mps for m in link.recv_queued(3)] == [0.0, 1.0, 2.0]  # in arrival order, at most 3
    assert [m.speed_mps for m in link.recv_queued(3)] == [3.0, 4.0]  # the rest, then nothing waited for
    assert link.recv_queued(3) == []


def test_closed_link() -> None:
    link = QueueLink()
    with link:
        link.send(SAMPLES[EStop])
    assert link.sent == [SAMPLES[EStop]] and link.closed
    with pytest.raises(LinkClosedError):
        link.send(SAMPLES[EStop])
    with pytest.raises(LinkClosedError):
        link.recv()


def test_backend_table() -> None:
    from onboard.links.can_link import CanLink
    from onboard.links.mavlink_link import MavlinkLink

    assert link_class("can") is CanLink and link_class("mavlink") is MavlinkLink
    assert set(LINKS) == {"can", "mavlink"}
    with pytest.raises(LinkInitError, match="udp"):
        link_class("udp")


def test_error_tree() -> None:
    for err in (LinkInitError, LinkEncodeError, LinkSendError, LinkClosedError, LinkDecodeError):
        assert issubclass(err, LinkError)
    assert issubclass(LinkError, CoophaulError) and issubclass(LinkEncodeError, ValueError)
    e = LinkDecodeError(Reason.STALE, "0.3 s old")
    assert e.reason is Reason.STALE and str(e) == "stale: 0.3 s old"


def test_links_import_nothing_they_must_not() -> None:
    code = (
        "import sys, onboard.links, onboard.links.can_link, onboard.links.mavlink_link, "
        "onboard.links.slcan_hub\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'trainer', 'firmware_sim', 'tools')]\n"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_can_runtime_does_not_load_pymavlink() -> None:
    code = "import sys, onboard.links.can_link; sys.exit(1 if 'pymavlink' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO, timeout=60).returncode == 0
