"""The control loop's wake-up (:func:`onboard.runtime.pacing.sleep_until`) and its option."""

from __future__ import annotations

import argparse
import time

import pytest

from onboard.errors import CoophaulError
from onboard.runtime.config import add_arguments, config_from_args
from onboard.runtime.pacing import sleep_until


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


def _config(*extra: str):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return config_from_args(p.parse_args(["--root", "/tmp/x", "--truck", "0", "--can-interface", "virtual", *extra]))


def test_spin_defaults_to_two_milliseconds_and_zero_sleeps_only() -> None:
    assert _config().spin_ms == 2.0
    assert _config("--spin-ms", "0").spin_ms == 0.0


@pytest.mark.parametrize("bad", ["-1", "25", "nan"])
def test_a_spin_outside_one_control_period_is_refused_in_one_line(bad: str) -> None:
    with pytest.raises(CoophaulError, match=r"--spin-ms: must be in 0\.\.20 \(one control period\)"):
        _config("--spin-ms", bad)


def test_the_loop_is_real_time_by_default_and_zero_turns_it_off() -> None:
    assert _config().rt_priority == 10
    assert _config("--rt-priority", "0").rt_priority == 0


def test_a_runtime_may_decide_only_while_operating_and_not_done() -> None:
    from onboard.contract.messages import FirmwareStatus, PositionFix
    from onboard.contract.site import load_site
    from onboard.runtime.truck import TruckRuntime

    class Fixed:
        def act(self, obs: object) -> int:
            return 0

    site = load_site("default")
    core = TruckRuntime(site, 0, Fixed(), expected_peers=[])
    ctl = core.controller
    assert not ctl.may_decide  # not operating yet: no decision can come
    x, y = (float(v) * site.scale_m for v in site.graph.cell_xy[site.node_index[site.starts[0]]])
    for k in range(60):
        t = 0.02 * k
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, x, y, 0.02), t)
        core.tick(t)
    assert ctl.operating and ctl.may_decide
    ctl.task_done = True
    assert not ctl.may_decide  # the task is over: no decision comes
