"""What the runtime measures about itself: vetoes, loop timing, latency, memory.

Kept apart from the loop so that the loop reads as control, and so that the SIL, the bench and
the tests read one summary format (:meth:`RuntimeStats.as_dict`).
"""

from __future__ import annotations

import gc
import math
import resource
import sys
import time
from collections import deque
from collections.abc import Iterable

import numpy as np

# Packages the runtime must never load: the trainer side (torch) and the tools around the truck.
FORBIDDEN_PACKAGES = ("torch", "trainer", "firmware_sim", "tools")


def forbidden_modules_loaded(modules: Iterable[str] | None = None) -> list[str]:
    """Top-level packages of :data:`FORBIDDEN_PACKAGES` present in ``sys.modules``."""
    names = sys.modules if modules is None else modules
    return sorted({m.split(".")[0] for m in names if m.split(".")[0] in FORBIDDEN_PACKAGES})


def settle_heap() -> None:
    """Collect once, then move every object alive after start-up out of the collector's sight
    (``gc.freeze``): the site, the filters and the model are never garbage, and a full
    collection that walked them would be a pause in the 50 Hz loop. Short-lived objects of
    each tick are still collected as usual."""
    gc.collect()
    gc.freeze()


_STATUS_MB = {"VmRSS:": "rss", "VmHWM:": "peak", "RssAnon:": "anon", "RssFile:": "file", "RssShmem:": "shmem"}


def memory_mb() -> dict[str, float]:
    """This process's memory from one read of /proc (MB): ``rss`` and its ``peak``, and the resident set by kind —
    ``anon``, its own heap and stacks; ``file``, pages of mapped files, mostly shared libraries, shared with every
    process that maps them and more of them resident the more of the library files the page cache holds (a venv
    installed a minute ago: ~17 MB more here for the same process); ``shmem``. ``rss`` and ``peak`` are nan, and
    the kinds absent, where /proc is not."""
    out = {"rss": math.nan, "peak": math.nan}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, rest = line.partition("\t")
                name = _STATUS_MB.get(key)
                if name is not None:
                    out[name] = int(rest.split()[0]) / 1024.0
    except OSError:
        pass
    return out


class Samples:
    """A fixed-size ring of float samples (no allocation per sample) with percentiles."""

    def __init__(self, capacity: int = 1 << 17) -> None:
        self._buf = np.zeros(capacity, dtype=np.float64)
        self._n = 0

    def add(self, value: float) -> None:
        self._buf[self._n % self._buf.shape[0]] = value
        self._n += 1

    @property
    def count(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        return self._buf[: min(self._n, self._buf.shape[0])]

    def summary(self, scale: float = 1.0, digits: int = 3) -> dict[str, float | int]:
        v = self.values()
        if v.size == 0:
            return {"n": 0}
        p50, p99 = np.percentile(v, [50, 99])
        return {"n": self._n, "p50": round(float(p50) * scale, digits), "p99": round(float(p99) * scale, digits),
                "max": round(float(v.max()) * scale, digits)}


# where a slow decision's time went, by what kept it longest (DecisionSplit.over_budget)
SPLIT_CAUSES = ("on_cpu", "preempted", "blocked", "host")
DECISION_BUDGET_US = 5000.0  # the decision p99 target: decisions slower than this are sorted by cause

# this thread's context switches (Linux, BSD); getrusage holds the interpreter's lock, unlike a read of /proc
_RUSAGE_WHO: int | None = getattr(resource, "RUSAGE_THREAD", None)


class DecisionSplit:
    """Where the wall time of each decision went: on this thread's CPU (``time.thread_time``), or off it
    (the rest). Off the CPU, the thread's own context switches say why: *preempted* (involuntary switches:
    runnable, another task held the CPU), *blocked* (voluntary: it waited, on the interpreter's lock for
    one, which another thread of the process held), or *host* (off the CPU with no switch at all: the
    vCPU itself was taken away by the hypervisor, which the guest sees as steal). Marked just outside the
    timed window, by the thread that decides, with calls that keep the interpreter's lock (a read of
    /proc would let another thread take it there).

    ``on_cpu_us`` and ``off_cpu_us`` keep each decision's parts; decisions over ``budget_us`` are counted by
    the cause that kept them longest (``over_budget``): on the CPU if most of their time was, else the
    switches' (blocked if it waited at all; where switches are not counted, ``switches_counted`` false,
    every slow decision off the CPU reads as host). A slow decision's cause, without a profiler on the truck."""

    def __init__(self, capacity: int = 1 << 14, budget_us: float = DECISION_BUDGET_US) -> None:
        self.on_cpu_us = Samples(capacity)
        self.off_cpu_us = Samples(capacity)
        self.budget_us = budget_us
        self.over_budget = dict.fromkeys(SPLIT_CAUSES, 0)
        self.switches = {"involuntary": 0, "voluntary": 0}  # during the decisions, all of them
        self.page_faults = {"all": 0, "over_budget": 0}  # during them (the kernel's time for one is on_cpu)

    @staticmethod
    def mark() -> tuple[int, int, int, int]:
        """This thread's counters now: its CPU time (ns), its voluntary and involuntary context switches and its
        page faults so far (-1 each of the last three where the platform does not count them per thread). The
        wall time is the caller's own timing of the decision (:meth:`add`'s ``wall_us``)."""
        if _RUSAGE_WHO is None:
            return time.thread_time_ns(), -1, -1, -1
        ru = resource.getrusage(_RUSAGE_WHO)
        return time.thread_time_ns(), ru.ru_nvcsw, ru.ru_nivcsw, ru.ru_minflt + ru.ru_majflt

    def add(self, start: tuple[int, int, int, int], end: tuple[int, int, int, int], wall_us: float) -> None:
        """One decision, from the marks either side of it and its own timed wall time."""
        cpu = min(wall_us, (end[0] - start[0]) * 1e-3)
        off = wall_us - cpu
        self.on_cpu_us.add(cpu)
        self.off_cpu_us.add(off)
        voluntary, involuntary, faults = end[1] - start[1], end[2] - start[2], end[3] - start[3]
        slow = wall_us > self.budget_us
        if start[1] >= 0:
            self.switches["voluntary"] += voluntary
            self.switches["involuntary"] += involuntary
            self.page_faults["all"] += faults
            if slow:
                self.page_faults["over_budget"] += faults
        if slow:
            if cpu >= off:
                cause = "on_cpu"
            elif voluntary > 0:
                cause = "blocked"
            elif involuntary > 0:
                cause = "preempted"
            else:
                cause = "host"
            self.over_budget[cause] += 1

    def summary(self) -> dict[str, object]:
        return {"on_cpu": self.on_cpu_us.summary(1.0, 1), "off_cpu": self.off_cpu_us.summary(1.0, 1),
                "switches": dict(self.switches), "page_faults": dict(self.page_faults),
                "switches_counted": _RUSAGE_WHO is not None, "budget_us": self.budget_us,
                "over_budget": dict(self.over_budget)}


class VetoLog:
    """Veto reasons seen by the loop: episodes (a reason becoming active), ticks vetoed, and a change log.

    Vetoes before the truck first runs unvetoed are *startup* (waiting for the firmware, the first
    fix, the peers) and counted apart, so the operating counts say what the policy ran into.
    """

    def __init__(self, max_events: int = 400) -> None:
        self.operating = False
        self.episodes: dict[str, int] = {}
        self.ticks: dict[str, int] = {}
        self.startup: dict[str, int] = {}
        self.events: deque[tuple[float, list[str]]] = deque(maxlen=max_events)
        self._active: tuple[str, ...] = ()

    def record(self, wall_time: float, reasons: tuple[str, ...]) -> bool:
        """Note this tick's reasons; returns True when the set changed (worth a log line)."""
        if not reasons and not self.operating:
            self.operating = True
        if self.operating:
            for r in reasons:
                self.ticks[r] = self.ticks.get(r, 0) + 1
                if r not in self._active:
                    self.episodes[r] = self.episodes.get(r, 0) + 1
        else:
            for r in reasons:
                if r not in self._active:
                    self.startup[r] = self.startup.get(r, 0) + 1
        changed = reasons != self._active
        if changed:
            self.events.append((round(wall_time, 3), list(reasons)))
        self._active = reasons
        return changed

    @property
    def active(self) -> tuple[str, ...]:
        return self._active
