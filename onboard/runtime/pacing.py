"""Waking on time: the control loop's sleep until its next tick.

A plain ``time.sleep`` to the deadline wakes late by the kernel's timer slack and by however long the host
takes to run an idle CPU again. :func:`sleep_until` sleeps until ``spin_s`` before the deadline and polls the
clock for the rest, so the wake-up latency falls inside the polled margin, for the margin's share of a core.

Each poll releases the GIL (a zero-timeout ``select``), so a link's reader thread woken by a frame takes it
then, but keeps the CPU: yielding it (``os.sched_yield``) would hand the core to whatever else is runnable,
which then runs out its time slice.
"""

from __future__ import annotations

import select
import time


def sleep_until(deadline: float, spin_s: float = 0.0) -> None:
    """Return at ``deadline`` (``time.monotonic`` seconds), or at once if it has passed: asleep until ``spin_s``
    before it, then polling the clock, the GIL released between reads and the CPU kept."""
    clock = time.monotonic
    wait = deadline - clock()
    if wait > spin_s:
        time.sleep(wait - spin_s)
    while clock() < deadline:
        release_gil()


def release_gil() -> None:
    """Let another thread of this process run if one waits for the interpreter; not a yield of the CPU (a
    zero-timeout ``select`` on nothing returns at once, with the GIL released around the call)."""
    select.select((), (), (), 0.0)
