"""The control loop's wake-up (:func:`onboard.pacing.sleep_until`) and its option."""

from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import threading
import time

import pytest

from onboard.errors import CoophaulError
from onboard.pacing import sleep_until
from onboard.runtime_config import add_arguments, config_from_args


@pytest.mark.parametrize("spin_s", [0.0, 0.002, 0.05])
def test_sleep_until_returns_at_the_deadline_not_before(spin_s: float) -> None:
    for wait in (0.0005, 0.003, 0.02):
        deadline = time.monotonic() + wait
        sleep_until(deadline, spin_s)
        assert time.monotonic() >= deadline


def test_a_deadline_already_past_returns_at_once() -> None:
    t0 = time.monotonic()
    sleep_until(t0 - 1.0, 0.001)
    assert time.monotonic() - t0 < 0.05


def test_a_thread_woken_while_it_polls_gets_the_interpreter_at_once() -> None:
    """The polled margin yields the GIL: a link's reader thread woken by a frame runs then, not when the
    interpreter's switch interval (here 50 ms) next forces a switch. The frame comes from another process,
    which writes the time it sent it (the monotonic clock is the machine's)."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.05)
    r, w = os.pipe()
    woke: list[tuple[float, float]] = []

    def reader() -> None:
        sent = struct.unpack("d", os.read(r, 8))[0]
        woke.append((sent, time.monotonic()))

    try:
        thread = threading.Thread(target=reader, daemon=True)
        thread.start()
        writer = subprocess.Popen([sys.executable, "-c", "import os, struct, sys, time; time.sleep(0.3); "
                                   f"os.write({w}, struct.pack('d', time.monotonic()))"], pass_fds=(w,))
        sleep_until(time.monotonic() + 1.0, spin_s=1.0)  # all of it polled
        writer.wait(10)
        thread.join(5)
    finally:
        sys.setswitchinterval(old)
        os.close(r)
        os.close(w)
    assert woke, "the reader never ran"
    sent, got = woke[0]
    assert got - sent < 0.02, f"the reader waited {1e3 * (got - sent):.1f} ms for the interpreter"


CPU_SHARE = """
import os, subprocess, sys, time
from onboard.pacing import sleep_until
cpu = min(os.sched_getaffinity(0))
os.sched_setaffinity(0, {cpu})
hog = subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{cpu}}}); os.nice(10)\\n"
                        "while True: pass"])
try:
    time.sleep(0.3)
    c0, t0 = time.thread_time(), time.monotonic()
    sleep_until(time.monotonic() + 0.5, spin_s=0.5)
    print((time.thread_time() - c0) / (time.monotonic() - t0))
finally:
    hog.kill()
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")
def test_the_polled_margin_keeps_the_cpu_from_other_work_on_its_core() -> None:
    """A lower-priority process busy on the same core gets what the scheduler's weights give it (about 10 %
    at nice 10), not the core: yielding it on every poll, this loop used to get 1-2 % of its own margin and
    woke late by the other's time slice."""
    done = subprocess.run([sys.executable, "-c", CPU_SHARE], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    share = float(done.stdout)
    assert share > 0.5, f"the polling thread had {100 * share:.0f} % of its core during the margin"


def _config(*extra: str):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return config_from_args(p.parse_args(["--root", "/tmp/x", "--truck", "0", "--can-interface", "virtual", *extra]))


def test_spin_defaults_to_a_millisecond_and_zero_sleeps_only() -> None:
    assert _config().spin_ms == 1.0
    assert _config("--spin-ms", "0").spin_ms == 0.0


@pytest.mark.parametrize("bad", ["-1", "25", "nan"])
def test_a_spin_outside_one_control_period_is_refused_in_one_line(bad: str) -> None:
    with pytest.raises(CoophaulError, match=r"--spin-ms: must be in 0\.\.20 \(one control period\)"):
        _config("--spin-ms", bad)


def test_on_wake_runs_once_in_the_polled_margin_just_before_the_deadline() -> None:
    """The runtime warms its actor there (``--no-warm-actor`` turns it off): once per sleep, WAKE_LEAD_S before
    the deadline, never before the sleep's end; and not at all when there was no time to sleep."""
    from onboard.pacing import WAKE_LEAD_S

    calls: list[float] = []
    deadline = time.monotonic() + 0.03
    sleep_until(deadline, 0.005, lambda: calls.append(time.monotonic()))
    returned = time.monotonic()
    # (no upper bound: on a loaded machine the sleep itself may overshoot the deadline)
    assert len(calls) == 1 and deadline - WAKE_LEAD_S <= calls[0] <= returned
    assert returned >= deadline
    late: list[float] = []
    sleep_until(time.monotonic() + 0.001, 0.005, lambda: late.append(time.monotonic()))  # inside the margin already
    sleep_until(time.monotonic() - 1.0, 0.005, lambda: late.append(time.monotonic()))  # past
    assert late == []
    assert _config().warm_actor and not _config("--no-warm-actor").warm_actor


def test_the_runtime_warms_its_actor_only_while_it_may_decide() -> None:
    from onboard.messages import FirmwareStatus, PositionFix
    from onboard.site import load_site
    from onboard.truck_runtime import TruckRuntime

    class Counting:
        def __init__(self) -> None:
            self.warmed = 0

        def act(self, obs: object) -> int:
            return 0

        def warm(self) -> None:
            self.warmed += 1

    site = load_site("default")
    actor = Counting()
    core = TruckRuntime(site, 0, actor, expected_peers=[])
    core.warm()
    assert actor.warmed == 0  # not operating yet: no decision can come
    x, y = (float(v) * site.scale_m for v in site.graph.cell_xy[site.node_index[site.starts[0]]])
    for k in range(60):
        t = 0.02 * k
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, x, y, 0.02), t)
        core.tick(t)
    assert core.operating
    core.warm()
    assert actor.warmed == 1
    core.task_done = True
    core.warm()
    assert actor.warmed == 1  # the task is over: no decision comes
    TruckRuntime(site, 0, object(), expected_peers=[]).warm()  # type: ignore[arg-type]  # an actor without warm
