"""Real-time scheduling for the runtime's loop thread (``--rt-priority``, on by default).

Under the default scheduler a task that wakes up may take the CPU from the running loop for a while. At
``SCHED_FIFO`` the loop's thread runs until it sleeps. Only that thread: the links' reader threads stay at
the normal scheduler, so they never take the CPU from the loop. The kernel keeps 5 % of each second for other
tasks however busy real-time ones are (``sched_rt_runtime_us``), so a loop gone wrong cannot lock the truck's
computer. Where the process may not use ``SCHED_FIFO`` the runtime says so in one line and runs at the normal
scheduler.
"""

from __future__ import annotations

import os

from onboard.errors import CoophaulError

MAX_PRIORITY = 99  # SCHED_FIFO's range on Linux: 1..99
DEFAULT_RT_PRIORITY = 10  # the loop's priority unless --rt-priority says otherwise: above any normal task


def check_priority(priority: int) -> None:
    """``--rt-priority``: 0 (off) or a SCHED_FIFO priority, refused in one line otherwise."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise CoophaulError(f"--rt-priority: must be 0 (off) or a SCHED_FIFO priority 1..{MAX_PRIORITY}, "
                            f"got {priority}")


def use_fifo(priority: int) -> None:
    """Put the calling thread at ``SCHED_FIFO`` ``priority``; a one-line error where it is not allowed."""
    check_priority(priority)
    if not hasattr(os, "sched_setscheduler"):
        raise CoophaulError("--rt-priority: this platform has no SCHED_FIFO (Linux has)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise CoophaulError(f"--rt-priority {priority}: not permitted: run the runtime as root, give it "
                            "CAP_SYS_NICE, or raise its real-time limit (ulimit -r, or LimitRTPRIO= in its "
                            "systemd unit)") from None
    except OSError as exc:
        raise CoophaulError(f"--rt-priority {priority}: cannot set SCHED_FIFO: {exc.strerror}") from None


def loop_policy() -> str:
    """The calling thread's scheduling policy, for the summary: ``fifo N`` or ``other``."""
    if not hasattr(os, "sched_getscheduler"):
        return "other"
    if os.sched_getscheduler(0) == os.SCHED_FIFO:
        return f"fifo {os.sched_getparam(0).sched_priority}"
    return "other"
