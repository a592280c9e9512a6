"""When a drained message was sent: the receive times a runtime gives the messages it reads in one go.

The runtime reads its links once per control tick and, normally, finds at most one or two
messages of each stream, sent within the last period: stamping them with the tick's time is off
by less than a tick. After a stall of its own process (a page fault storm, a busy core, a
stopped process) it finds a backlog instead: every firmware status, position fix and peer state
sent during the stall, all read at once. Stamped with the time they were read, an old fix
counts as a fix of now, and the pose filter pulls the truck back to where it was, which the
safety layer then trusts.

The wire gives no send time (an 8-byte CAN frame has no room for one, python-can's ``slcan``
stamps a frame when it reads it, as does a UDP socket read by pymavlink), but a link delivers in
the order things were sent, and every stream has a known period (:data:`onboard.contract.messages.RATES`).
So the span of a backlog shows in its streams — ``n`` firmware statuses of one truck span
``n - 1`` status periods — and a message's place in the read order tells when within that span it
was sent. :func:`arrival_times` spreads one link's batch evenly over the longest span its
streams show (never back past the previous drain, when none of it had arrived), newest at the
drain's time; the runtime feeds the links' batches to its filters merged in that time order, so
odometry is integrated at its own spacing and an old fix is fused where it belongs in time.
In the steady state (one message per stream and drain) everything is stamped with the drain's
time.

All this needs the whole backlog in one drain. A link that reads in a thread of its own (CAN: python-can
reads and parses frame by frame) may still be parsing it when the stalled process goes on, and what a
drain then missed would come in over the next ones, taken for news of them. So a drain that comes
:data:`STALL_PERIODS` of its loop's periods or more after the last (:func:`after_stall`) reads on until
each link has been quiet for :data:`BACKLOG_QUIET_S`, :data:`BACKLOG_MAX_S` at most
(``Link.recv_backlog``), as the runtime's loop does.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence

from onboard.contract.messages import EStop, Message, period_s

STALL_PERIODS = 2.0  # a drain this many loop periods after the last follows a stall of the process
BACKLOG_QUIET_S = 0.002  # ... and reads on until each link has been quiet this long
BACKLOG_MAX_S = 0.02  # ... for at most this long


def after_stall(gap_s: float, period_s: float) -> bool:
    """Whether a drain ``gap_s`` after the last one, in a loop of period ``period_s``, follows a stall (and
    must read the links' backlog to its end); never for the first drain (``gap_s`` infinite)."""
    return STALL_PERIODS * period_s < gap_s < math.inf


def stream_of(msg: Message) -> tuple[type, int]:
    """A message's stream: its kind and its sender (the truck it is about, or the e-stop's source)."""
    return type(msg), msg.source if isinstance(msg, EStop) else msg.truck


def backlog_span_s(batch: Sequence[Message]) -> float:
    """How long ``batch`` took to send, as its streams show: ``(n - 1)`` periods of the longest one."""
    counts = Counter(map(stream_of, batch))
    return max(((n - 1) * period_s(kind) for (kind, _), n in counts.items()), default=0.0)


def arrival_times(batch: Sequence[Message], now: float, since: float) -> list[float]:
    """Estimated send times of one link's ``batch`` (in the order it was read at ``now``).

    ``since``: the time of the previous drain (nothing in ``batch`` was there then). The batch is
    spread evenly, in read order, over its :func:`backlog_span_s` (at most ``now - since``), the last
    message at ``now``.
    """
    n = len(batch)
    span = min(backlog_span_s(batch), max(now - since, 0.0)) if n > 1 else 0.0
    if span <= 0.0:
        return [now] * n
    step = span / (n - 1)
    return [now - (n - 1 - i) * step for i in range(n)]


def in_send_order(batches: Sequence[Sequence[Message]], now: float, since: float
                  ) -> list[tuple[float, int, Message]]:
    """Several links' batches as one list of ``(time, batch index, message)`` by :func:`arrival_times`,
    in time order (ties: batch, then read order)."""
    if all(len(b) <= 1 for b in batches):  # the steady state, every tick: everything is news of now
        return [(now, k, msg) for k, batch in enumerate(batches) for msg in batch]
    timed = [(t, k, msg) for k, batch in enumerate(batches)
             for t, msg in zip(arrival_times(batch, now, since), batch, strict=True)]
    timed.sort(key=lambda e: e[0])  # stable: equal times keep batch and read order
    return timed
