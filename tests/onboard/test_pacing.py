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
from onboard.pacing import margin_before, sleep_until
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


def test_spin_defaults_to_two_milliseconds_and_zero_sleeps_only() -> None:
    assert _config().spin_ms == 2.0
    assert _config("--spin-ms", "0").spin_ms == 0.0


@pytest.mark.parametrize("flag", ["--spin-ms", "--decision-spin-ms"])
@pytest.mark.parametrize("bad", ["-1", "25", "nan"])
def test_a_spin_outside_one_control_period_is_refused_in_one_line(flag: str, bad: str) -> None:
    with pytest.raises(CoophaulError, match=flag + r": must be in 0\.\.20 \(one control period\)"):
        _config(flag, bad)


def test_a_tick_foreseen_to_decide_is_polled_for_five_milliseconds_by_default() -> None:
    assert _config().decision_spin_ms == 5.0 and _config("--decision-spin-ms", "3").decision_spin_ms == 3.0


def test_the_longer_margin_is_taken_only_before_a_tick_foreseen_to_decide() -> None:
    asked: list[float] = []

    def ahead(t: float) -> bool:
        asked.append(t)
        return t > 1.0

    assert margin_before(2.0, 0.002, 0.005, ahead) == (0.005, True)
    assert margin_before(0.5, 0.002, 0.005, ahead) == (0.002, False)
    assert margin_before(2.0, 0.002, 0.002, ahead) == (0.002, False)  # no longer margin: not even asked
    assert asked == [2.0, 0.5]


def test_on_wake_runs_when_the_sleep_ends_and_again_just_before_the_deadline() -> None:
    """The runtime rehearses a decision there (``--no-rehearsal`` turns it off): once as soon as the sleep
    ends, again REFRESH_LEAD_S before the deadline; neither once its moment is gone (a first call that runs
    past the second's moment is the only one); none when there was no time to sleep."""
    from onboard.pacing import REFRESH_LEAD_S

    calls: list[float] = []
    deadline = time.monotonic() + 0.03
    sleep_until(deadline, 0.005, lambda: calls.append(time.monotonic()))
    returned = time.monotonic()
    # (no upper bounds: on a loaded machine the sleep itself may overshoot)
    assert len(calls) == 2, calls
    assert deadline - 0.005 <= calls[0] < deadline - REFRESH_LEAD_S <= calls[1] <= returned
    assert returned >= deadline
    slow: list[float] = []
    deadline = time.monotonic() + 0.03
    sleep_until(deadline, 0.005, lambda: (slow.append(time.monotonic()), time.sleep(0.005)))
    assert len(slow) == 1  # the first call ran past the second's moment: it is not taken late
    late: list[float] = []
    sleep_until(time.monotonic() + 0.001, 0.005, lambda: late.append(time.monotonic()))  # inside the margin already
    sleep_until(time.monotonic() - 1.0, 0.005, lambda: late.append(time.monotonic()))  # past
    short = time.monotonic() + 0.03
    sleep_until(short, REFRESH_LEAD_S / 2, lambda: late.append(time.monotonic()))  # a margin shorter than the lead
    assert late == []
    assert _config().rehearse and not _config("--no-rehearsal").rehearse


def test_a_runtime_may_decide_only_while_operating_and_not_done() -> None:
    from onboard.messages import FirmwareStatus, PositionFix
    from onboard.site import load_site
    from onboard.truck_runtime import TruckRuntime

    class Fixed:
        def act(self, obs: object) -> int:
            return 0

    site = load_site("default")
    core = TruckRuntime(site, 0, Fixed(), expected_peers=[])
    assert not core.may_decide  # not operating yet: no decision can come
    x, y = (float(v) * site.scale_m for v in site.graph.cell_xy[site.node_index[site.starts[0]]])
    for k in range(60):
        t = 0.02 * k
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, x, y, 0.02), t)
        core.tick(t)
    assert core.operating and core.may_decide
    core.task_done = True
    assert not core.may_decide  # the task is over: no decision comes


def test_the_sleep_goes_in_steps_of_at_most_the_chunk_and_still_ends_in_the_margin(
        monkeypatch: pytest.MonkeyPatch) -> None:
    asked: list[float] = []
    real_sleep = time.sleep

    def recording(s: float) -> None:
        asked.append(s)
        real_sleep(s)

    monkeypatch.setattr(time, "sleep", recording)
    deadline = time.monotonic() + 0.012
    sleep_until(deadline, 0.002, None, chunk_s=0.001)
    assert time.monotonic() >= deadline
    assert all(0.0 < s <= 0.001 for s in asked) and 2 <= len(asked) <= 10, asked  # 10 ms asleep, steps of 1 ms
    asked.clear()
    sleep_until(time.monotonic() + 0.012, 0.002)  # no chunk: one sleep
    assert len(asked) == 1 and 0.0 < asked[0] <= 0.010


def test_the_sleep_goes_in_one_by_default_and_a_chunk_stays_within_a_period() -> None:
    assert _config().sleep_chunk_ms == 0.0 and _config("--sleep-chunk-ms", "1").sleep_chunk_ms == 1.0
    for bad in ("-1", "21"):
        with pytest.raises(CoophaulError, match=r"--sleep-chunk-ms: must be in 0\.\.20 \(one control period\)"):
            _config("--sleep-chunk-ms", bad)
