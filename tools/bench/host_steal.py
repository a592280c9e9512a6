"""How much of this machine's CPU time the hypervisor took while a figure was measured.

On a virtual machine a vCPU the host deschedules counts as *steal* time (the eighth field of the ``cpu``
line of ``/proc/stat``). A 50 Hz loop whose core is taken away for a few milliseconds ticks late whatever
it does, so the onboard bench reports the steal of each stretch it measures beside the figure: a tail
measured while the host took 20 % of the CPUs is the host's, one measured at 1 % is the code's.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType

PROC_STAT = Path("/proc/stat")
STEAL_FIELD = 7  # user nice system idle iowait irq softirq steal ...


def cpu_jiffies(stat: Path = PROC_STAT) -> tuple[int, int] | None:
    """(all CPU time, steal time) of every CPU together, in clock ticks; None where there is no /proc/stat."""
    try:
        first = stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not first or first[0] != "cpu":
        return None
    values = [int(v) for v in first[1:]]
    # guest and guest_nice (fields 9 and 10) are already counted in user and nice
    return sum(values[:8]), values[STEAL_FIELD] if len(values) > STEAL_FIELD else 0


class StealMeter:
    """``with StealMeter() as m: ...`` then ``m.percent``: the steal share of all CPU time meanwhile (None
    where it cannot be read, or when no tick elapsed)."""

    def __init__(self, stat: Path = PROC_STAT) -> None:
        self.stat = stat
        self.percent: float | None = None
        self._start: tuple[int, int] | None = None

    def __enter__(self) -> StealMeter:
        self._start = cpu_jiffies(self.stat)
        return self

    def __exit__(self, _t: type[BaseException] | None, _e: BaseException | None, _tb: TracebackType | None) -> None:
        end = cpu_jiffies(self.stat)
        if self._start is None or end is None or end[0] <= self._start[0]:
            return
        self.percent = round(100.0 * (end[1] - self._start[1]) / (end[0] - self._start[0]), 1)
