"""Waking on time: the control loop's sleep until its next tick.

A plain ``time.sleep`` to the deadline wakes late by the kernel's timer slack and, on a virtual
machine, by however long the host takes to run an idle vCPU again — 0.2–0.4 ms typically here, and
milliseconds in the host's busy moments (BENCHMARKS.md, "Loop jitter"). :func:`sleep_until` sleeps
until ``spin_s`` before the deadline and polls the clock for the rest, yielding the CPU (and the GIL,
so the links' reader threads still take their frames) on every poll: the wake-up latency falls inside
the polled margin. The price is the margin's share of a core: 1 ms of each 20 ms period is 5 %.
"""

from __future__ import annotations

import os
import time


def sleep_until(deadline: float, spin_s: float = 0.0) -> None:
    """Return at ``deadline`` (``time.monotonic`` seconds), or at once if it has passed: asleep until
    ``spin_s`` before it, then polling the clock with :func:`os.sched_yield` between reads."""
    wait = deadline - time.monotonic()
    if wait > spin_s:
        time.sleep(wait - spin_s)
    while time.monotonic() < deadline:
        os.sched_yield()
