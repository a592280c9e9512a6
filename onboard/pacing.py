"""Waking on time: the control loop's sleep until its next tick.

A plain ``time.sleep`` to the deadline wakes late by the kernel's timer slack and, on a virtual
machine, by however long the host takes to run an idle vCPU again — 0.2–0.4 ms typically here, and
milliseconds in the host's busy moments (BENCHMARKS.md, "Loop jitter"). :func:`sleep_until` sleeps
until ``spin_s`` before the deadline and polls the clock for the rest: the wake-up latency falls inside
the polled margin. The price is the margin's share of a core: 1 ms of each 20 ms period is 5 %.

Each poll releases the GIL (a zero-timeout ``select``), so a link's reader thread woken by a frame takes it
then, but keeps the CPU. Yielding the CPU on every poll (``os.sched_yield``, as this loop did until
2026-12-21) hands the core to whatever else is runnable there, which then runs out its time slice: with
other work on the truck's cores a tick woke 2–4 ms late at the median, against 0.01 ms polling without
yielding (BENCHMARKS.md, "Polling without yielding").

What the tick will need can be brought back into the caches in that margin (``on_wake``: the runtime runs
its actor once, :meth:`onboard.policy.OnnxActor.warm`), so that a decision after 20 ms asleep costs what
one taken right after another does, not several times it.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable

WAKE_LEAD_S = 0.3e-3  # ``on_wake`` runs this long before the deadline: about what a cold actor run costs here


def sleep_until(deadline: float, spin_s: float = 0.0, on_wake: Callable[[], object] | None = None) -> None:
    """Return at ``deadline`` (``time.monotonic`` seconds), or at once if it has passed: asleep until
    ``spin_s`` before it, then polling the clock, the GIL released between reads and the CPU kept;
    ``on_wake()`` is called once in that margin, :data:`WAKE_LEAD_S` before the deadline (only after a
    sleep: a late tick has no time for it)."""
    clock = time.monotonic
    wait = deadline - clock()
    if wait > spin_s:
        time.sleep(wait - spin_s)
        if on_wake is not None:
            wake_at = deadline - WAKE_LEAD_S
            while clock() < wake_at:
                _release_gil()
            on_wake()
    while clock() < deadline:
        _release_gil()


def _release_gil() -> None:
    """Let another thread of this process run if one waits for the interpreter; not a yield of the CPU (a
    zero-timeout ``select`` on nothing returns at once, with the GIL released around the call)."""
    select.select((), (), (), 0.0)
