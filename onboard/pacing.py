"""Waking on time: the control loop's sleep until its next tick.

A plain ``time.sleep`` to the deadline wakes late by the kernel's timer slack and, on a virtual
machine, by however long the host takes to run an idle vCPU again — 0.2–0.4 ms typically here, and
milliseconds in the host's busy moments (BENCHMARKS.md, "Loop jitter"). :func:`sleep_until` sleeps
until ``spin_s`` before the deadline and polls the clock for the rest: the wake-up latency falls inside
the polled margin. The price is the margin's share of a core: 2 ms of each 20 ms period is 10 %.

It can sleep in steps of at most ``chunk_s`` (``--sleep-chunk-ms``; by default in one): this host wakes a
process that slept 1 ms sooner than one that slept 18 ms. Waking 1.7 ms late or more fell from 2.0–8.8 % of
the periods to 0.7–2.0 % in a loop of its own, for about 3 % of a core (a wake-up costs some 35 µs of CPU
here), but in the jitter SIL no effect showed beside the host's steal time (BENCHMARKS.md, "Rehearsing the
decision").

Each poll releases the GIL (a zero-timeout ``select``), so a link's reader thread woken by a frame takes it
then, but keeps the CPU. Yielding the CPU on every poll (``os.sched_yield``, as this loop did until
2026-12-21) hands the core to whatever else is runnable there, which then runs out its time slice: with
other work on the truck's cores a tick woke 2–4 ms late at the median, against 0.01 ms polling without
yielding (BENCHMARKS.md, "Polling without yielding").

What the tick will need can be brought back into the caches in that margin (``on_wake``: the runtime
rehearses a decision, :mod:`onboard.rehearsal`), so that a decision after 20 ms asleep costs about what one
taken right after another does, not 2–3 times it. It is called twice: as soon as the sleep ends, which brings
back what the last 20 ms evicted and costs what a cold decision does (0.1–0.4 ms here), then
:data:`REFRESH_LEAD_S` before the deadline, warm and short, which refreshes it. A single call there would,
cold, often run past the deadline; a first call at a fixed lead would often be skipped, since a sleep here
ends 0.2–0.4 ms late. The time is the margin's, polled away otherwise.

A sleep that ends later than the whole margin leaves no time for a rehearsal, and the tick's decision is then
cold (3–5 times the cost). Here the host ends 1–5 % of the sleeps 1.7 ms late or more even when it steals little,
so those cold decisions set the decisions' p99. Only the ticks that take a decision need the rehearsal, and the
runtime foresees those a tick ahead (:meth:`~onboard.truck_runtime.TruckRuntime.decision_ahead`: in lockstep,
all of the greedy swarm's decisions, at 1.7 ticks per decision). Before such a tick the loop polls for longer
(``--decision-spin-ms``, 5 ms), which a late sleep rarely eats up whole; the other ticks keep ``--spin-ms``. At
speed-up 6 one tick in 12 is foreseen so, about 1 % of a core more; at the RC truck's own speed, one in 70.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable

REFRESH_LEAD_S = 0.3e-3  # ``on_wake``'s second call starts this long before the deadline


def margin_before(t_next: float, spin_s: float, decision_spin_s: float,
                  decision_ahead: Callable[[float], bool]) -> tuple[float, bool]:
    """The polled margin before the tick at ``t_next`` and whether that tick was foreseen to decide:
    ``decision_spin_s`` where ``decision_ahead(t_next)`` says a decision may come there (asked only when that
    margin is the longer), else ``spin_s``. The runtime's loop and the paced bench choose so."""
    foreseen = decision_spin_s > spin_s and decision_ahead(t_next)
    return (decision_spin_s if foreseen else spin_s), foreseen


def sleep_until(deadline: float, spin_s: float = 0.0, on_wake: Callable[[], object] | None = None,
                chunk_s: float = 0.0) -> None:
    """Return at ``deadline`` (``time.monotonic`` seconds), or at once if it has passed: asleep until
    ``spin_s`` before it (in sleeps of at most ``chunk_s`` if it is positive, else in one), then polling the
    clock, the GIL released between reads and the CPU kept;
    ``on_wake()`` is called in that margin as soon as the sleep ends and again :data:`REFRESH_LEAD_S` before
    the deadline, each time only while that moment is still ahead (and only after a sleep: a late tick has no
    time for it)."""
    clock = time.monotonic
    wait = deadline - clock()
    if wait > spin_s:
        if chunk_s > 0.0:
            wake = deadline - spin_s
            while (left := wake - clock()) > 0.0:
                time.sleep(min(left, chunk_s))
        else:
            time.sleep(wait - spin_s)
        if on_wake is not None:
            refresh_at = deadline - REFRESH_LEAD_S
            if clock() < refresh_at:
                on_wake()
            if clock() < refresh_at:  # not gone by in the first call (cold, or the host's)
                while clock() < refresh_at:
                    _release_gil()
                on_wake()
    while clock() < deadline:
        _release_gil()


def _release_gil() -> None:
    """Let another thread of this process run if one waits for the interpreter; not a yield of the CPU (a
    zero-timeout ``select`` on nothing returns at once, with the GIL released around the call)."""
    select.select((), (), (), 0.0)
