"""Where a decision's time went (onboard.runtime.stats.DecisionSplit): on the CPU, or off it — preempted,
blocked, or taken by the host: a spin, a wait on a lock and on the interpreter held by another thread, made to
happen for real on this thread, and the classification rule from given marks. (How often the host's scheduler
preempts a spin is the host's, not a test of this code.)"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from onboard.runtime.stats import DecisionSplit


def timed(split: DecisionSplit, work: Callable[[], object]) -> float:
    before = DecisionSplit.mark()
    t0 = time.perf_counter()
    work()
    wall_us = (time.perf_counter() - t0) * 1e6
    split.add(before, DecisionSplit.mark(), wall_us)
    return wall_us


def spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_a_spin_is_on_cpu_and_a_wait_on_a_lock_is_blocked() -> None:
    split = DecisionSplit(budget_us=1000.0)
    lock = threading.Lock()
    lock.acquire()
    threading.Timer(0.01, lock.release).start()
    timed(split, lambda: spin(0.005))
    timed(split, lock.acquire)  # the rest of 10 ms, after the spin: waiting for another thread to let go
    timed(split, lambda: None)  # under budget: in the parts, not counted over it
    s = split.summary()
    assert s["switches_counted"] is True
    assert s["on_cpu"]["n"] == s["off_cpu"]["n"] == 3
    assert s["over_budget"]["blocked"] == 1  # the lock
    assert s["over_budget"]["on_cpu"] + s["over_budget"]["host"] + s["over_budget"]["preempted"] == 1  # the spin
    assert s["off_cpu"]["max"] >= 3000.0 and s["switches"]["voluntary"] >= 1


def test_a_thread_holding_the_interpreter_blocks_the_decision() -> None:
    """The runtime's case: the decision lets go of the interpreter (onnxruntime does, sleeping does) while
    another thread of the process runs Python; it gets it back only when that thread lets go."""
    stop = threading.Event()

    def busy() -> None:
        while not stop.is_set():
            sum(range(200))  # pure Python: holds the interpreter until asked to switch

    t = threading.Thread(target=busy)
    t.start()
    try:
        time.sleep(0.05)
        split = DecisionSplit(budget_us=1000.0)
        for _ in range(5):
            timed(split, lambda: time.sleep(0.0))
    finally:
        stop.set()
        t.join()
    s = split.summary()
    assert s["over_budget"]["blocked"] >= 3, s  # ~5 ms each: the interpreter's switch interval
    assert s["off_cpu"]["max"] >= 2000.0


def test_the_parts_add_up_to_the_wall_time_and_the_classes_follow_the_switches() -> None:
    split = DecisionSplit(budget_us=100.0)
    # marks: (cpu ns, voluntary, involuntary, page faults)
    split.add((0, 5, 5, 9), (150_000, 5, 5, 12), 200.0)  # mostly on the CPU, 3 page faults
    split.add((0, 5, 5, 9), (20_000, 6, 7, 9), 300.0)  # off it, waited once (and preempted): blocked
    split.add((0, 5, 5, 9), (20_000, 5, 7, 9), 300.0)  # off it, preempted only
    split.add((0, 5, 5, 9), (20_000, 5, 5, 9), 300.0)  # off it with no switch: the host
    split.add((0, 5, 5, 9), (50_000, 5, 5, 10), 60.0)  # under budget; its CPU time capped at its wall time
    s = split.summary()
    assert s["over_budget"] == {"on_cpu": 1, "blocked": 1, "preempted": 1, "host": 1}
    assert list(split.on_cpu_us.values()) == [150.0, 20.0, 20.0, 20.0, 50.0]
    assert list(split.off_cpu_us.values()) == [50.0, 280.0, 280.0, 280.0, 10.0]
    assert s["switches"] == {"voluntary": 1, "involuntary": 4}
    assert s["page_faults"] == {"all": 4, "over_budget": 3}


def test_touching_new_memory_is_counted_as_page_faults() -> None:
    import mmap

    split = DecisionSplit(budget_us=1e9)
    timed(split, lambda: mmap.mmap(-1, 64 << 20).write(b"x" * (64 << 20)))  # 64 MB never touched before
    assert split.summary()["page_faults"]["all"] >= 1000
