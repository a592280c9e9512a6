"""What the runtime measures about itself: vetoes, loop timing, latency, memory.

Kept apart from the loop so that the loop reads as control, and so that the SIL, the bench and
the tests read one summary format (:meth:`RuntimeStats.as_dict`).
"""

from __future__ import annotations

import gc
import math
import sys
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
