"""The own loop's delay: the Smith predictor's command replay and the round-trip estimate from wheel speeds."""

from __future__ import annotations

import math
import random
from collections import deque

import pytest

from onboard.contract.messages import DriveCommand
from onboard.control.delay import CommandHistory, LoopDelayEstimator
from onboard.control.pursuit import BicycleState, TruckGeometry, simulate_step

PERIOD = 0.02
GEO = TruckGeometry()


def _cmd(speed: float, steer: float = 0.0, enable: bool = True) -> DriveCommand:
    return DriveCommand(truck=0, speed_mps=speed, steer_rad=steer, enable=enable)


def test_the_replay_is_the_drive_model_run_over_the_commands_of_the_window() -> None:
    history = CommandHistory(GEO)
    commands = [_cmd(0.5, 0.2 * math.sin(i / 7.0)) for i in range(100)]
    for i, c in enumerate(commands):
        history.add(i * PERIOD, c)
    now = 100 * PERIOD
    start = BicycleState(1.0, 2.0, 0.3, 0.4, commands[69].steer_rad)
    expected = start
    for c in commands[70:]:  # the last 0.6 s: the commands sent at 1.4 s .. 1.98 s, each for one period
        expected = simulate_step(expected, c, PERIOD, GEO)
    got = history.predict(1.0, 2.0, 0.3, 0.4, now, 0.6)
    assert got == pytest.approx((expected.x_m, expected.y_m, expected.heading_rad, expected.speed_mps), abs=1e-9)
    assert history.predict(1.0, 2.0, 0.3, 0.4, now, 0.0) == (1.0, 2.0, 0.3, 0.4)  # nothing to compensate


def test_braking_in_flight_is_replayed() -> None:
    history = CommandHistory(GEO)
    for i in range(50):
        history.add(i * PERIOD, _cmd(0.5) if i < 40 else _cmd(0.0, enable=False))
    x, _, _, v = history.predict(0.0, 0.0, 0.0, 0.5, 50 * PERIOD, 0.3)
    # 0.1 s more at 0.5 m/s, then 0.2 s braking at 2 m/s^2 from 0.5 to 0.1, each period at its end speed
    assert v == pytest.approx(0.1, abs=1e-9)
    assert x == pytest.approx(0.05 + sum(0.5 - 0.04 * k for k in range(1, 11)) * PERIOD, abs=1e-9)


def _drive(delay_ticks: int, seconds: float, plan: list[tuple[float, float]], noise: float,
           seed: int = 0, stuck: bool = False) -> LoopDelayEstimator:
    """A truck whose commands reach its drive ``delay_ticks`` late (way down and up together): the estimator sees
    each tick's command and the wheel speed the firmware reports, noisy."""
    rng = random.Random(seed)
    est = LoopDelayEstimator(GEO, PERIOD)
    pipe: deque[DriveCommand] = deque([_cmd(0.0)] * delay_ticks)
    truth = BicycleState(0.0, 0.0, 0.0)
    for i in range(int(seconds / PERIOD)):
        t = i * PERIOD
        speed = next(v for until, v in plan if t < until)
        cmd = _cmd(speed)
        est.on_command(t, cmd)
        pipe.append(cmd)
        truth = simulate_step(truth, pipe.popleft(), PERIOD, GEO)
        est.on_wheel_speed(t + 0.5 * PERIOD, (0.0 if stuck else truth.speed_mps) + rng.gauss(0.0, noise))
    return est


STOP_AND_GO = [(1.0, 0.0), (3.0, 0.5), (4.0, 0.0), (6.0, 0.5), (7.0, 0.1), (9.0, 0.4), (math.inf, 0.0)]


@pytest.mark.parametrize("delay_ticks", [0, 3, 15, 30])
def test_the_round_trip_is_found_from_how_the_wheels_follow_the_commands(delay_ticks: int) -> None:
    est = _drive(delay_ticks, 10.0, STOP_AND_GO, noise=0.01)
    assert est.delay_s == pytest.approx(delay_ticks * PERIOD, abs=1.5 * PERIOD)


def test_a_steady_speed_tells_no_delay_and_the_estimate_stands() -> None:
    est = _drive(30, 10.0, [(math.inf, 0.0)], noise=0.01)  # standing: every candidate fits alike
    assert est.delay_s == 0.0


def test_wheels_that_do_not_follow_the_commands_fit_no_delay() -> None:
    est = _drive(0, 10.0, STOP_AND_GO, noise=0.01, stuck=True)  # commanded to go, the wheels stand: stuck, or lifted
    assert est.delay_s == 0.0
