"""--rt-priority: the loop's thread at SCHED_FIFO in a real runtime process by default, the readers left as they
were; where the process may not, a one-line notice and the normal scheduler; a priority out of range refused."""

from __future__ import annotations

import ctypes
import json
import os
import resource
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from onboard.errors import CoophaulError
from onboard.runtime.realtime import check_priority, loop_policy, use_fifo

from .conftest import REPO, run_python
from .test_bundle_refusal import _root_with

PR_CAPBSET_DROP, CAP_SYS_NICE = 24, 23  # linux/prctl.h, linux/capability.h


def _may_use_fifo() -> bool:
    """Whether this process may set SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit): tried in a thread."""
    out: list[bool] = []

    def probe() -> None:
        try:
            use_fifo(1)
            out.append(True)
        except CoophaulError:
            out.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return out[0]


def test_priorities_out_of_range_are_refused() -> None:
    for bad in (-1, 100):
        with pytest.raises(CoophaulError, match=r"--rt-priority: must be 0 \(off\) or a SCHED_FIFO priority 1\.\.99"):
            check_priority(bad)
    check_priority(0)
    check_priority(99)


def test_a_thread_set_to_fifo_says_so_and_the_others_are_left_alone() -> None:
    if not _may_use_fifo():
        pytest.skip("this process may not use SCHED_FIFO (not root, no CAP_SYS_NICE, no rtprio limit)")
    seen: list[str] = []

    def loop() -> None:
        use_fifo(10)
        seen.append(loop_policy())

    t = threading.Thread(target=loop)
    t.start()
    t.join()
    assert seen == ["fifo 10"]
    assert loop_policy() == "other"  # this thread: another one's policy is its own


def test_the_runtime_runs_its_loop_at_fifo_by_default(tmp_path: Path, greedy_bundle: tuple[Path, Path, Path]) -> None:
    if not _may_use_fifo():
        pytest.skip("this process may not use SCHED_FIFO (not root, no CAP_SYS_NICE, no rtprio limit)")
    bundle, _, pub = greedy_bundle
    root = _root_with(bundle, tmp_path / "root", 0, pub)
    summary = tmp_path / "summary.json"
    proc = run_python(["-m", "onboard.runtime", "--root", str(root), "--truck", "0", "--pub", str(pub), "--link", "can",
                       "--can-interface", "virtual", "--max-seconds", "1", "--summary", str(summary)])
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary.read_text())
    assert s["loop_policy"] == "fifo 10" and s["ticks"] > 10


def _without_rt_rights() -> None:
    """In the child before it runs the runtime: no CAP_SYS_NICE after exec (dropped from the bounding set,
    prctl PR_CAPBSET_DROP), and a real-time limit of 0; what an ordinary user's process has."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP, CAP_SYS_NICE)")
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root, to take CAP_SYS_NICE away from the runtime")
def test_a_runtime_that_may_not_says_so_in_one_line_and_runs_at_the_normal_scheduler(
        tmp_path: Path, greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, pub = greedy_bundle
    root = _root_with(bundle, tmp_path / "root", 0, pub)
    summary = tmp_path / "summary.json"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "onboard.runtime", "--root", str(root), "--truck", "0", "--pub",
                           str(pub), "--link", "can", "--can-interface", "virtual", "--max-seconds", "1",
                           "--summary", str(summary)], capture_output=True, text=True, timeout=60, cwd=REPO, env=env,
                          preexec_fn=_without_rt_rights)
    assert proc.returncode == 0, proc.stderr
    notices = [ln for ln in proc.stderr.splitlines() if "--rt-priority" in ln]
    assert len(notices) == 1 and "not permitted" in notices[0] and "normal scheduler" in notices[0], proc.stderr
    s = json.loads(summary.read_text())
    assert s["loop_policy"] == "other" and s["ticks"] > 10
