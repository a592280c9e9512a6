"""Compensation for a slow control loop of the truck's own: where the commands already sent will have taken it.

A truck whose runtime and firmware are far apart in time (a slow bus, a busy gateway) sees its odometry late and
drives each command late. Its pose filter then says where the truck was a loop delay ``D`` ago (the way up and
the way down together), and the commands of the last ``D`` are still to act or in flight. A Smith predictor
runs those commands through the drive's own model (:func:`onboard.control.pursuit.simulate_step`) from the
filter's state: what comes out is where the truck will be when this tick's command starts to act, which is the
pose the follower should steer from and the safety layer judge.

:class:`CommandHistory` holds the commands a truck sent; :meth:`CommandHistory.predict` runs them.
:class:`LoopDelayEstimator` finds ``D`` as the truck drives: the delay at which the commanded speeds, through the
drive's acceleration and braking limits, best explain the wheel speeds the firmware reports. It needs no
timestamps and no echo on either link, and it measures what matters here: from a command leaving to its effect
coming back, the firmware's own lag and the drive's included.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from onboard.contract.messages import DriveCommand
from onboard.control.pursuit import BicycleState, TruckGeometry, simulate_step, slewed_speed


class CommandHistory:
    """The drive commands sent over the last ``horizon_s``, with their send times."""

    def __init__(self, geometry: TruckGeometry, horizon_s: float = 2.0) -> None:
        self.geometry = geometry
        self.horizon_s = horizon_s
        self._sent: deque[tuple[float, DriveCommand]] = deque()

    def add(self, t: float, cmd: DriveCommand) -> None:
        sent = self._sent
        sent.append((t, cmd))
        while len(sent) > 2 and sent[1][0] < t - self.horizon_s:
            sent.popleft()  # keep the one before the horizon: it was in force at its start

    def predict(self, x: float, y: float, heading: float, speed: float, now: float,
                window_s: float) -> tuple[float, float, float, float]:
        """``(x, y, heading, speed)`` after the commands sent in the last ``window_s`` have acted, from that
        state; each command acts until the next was sent (the last until ``now``)."""
        if window_s <= 0.0 or not self._sent:
            return x, y, heading, speed
        start = now - min(window_s, self.horizon_s)
        sent = self._sent
        steer = 0.0
        for t, cmd in sent:  # the steering in force at the window's start: the last command before it
            if t > start:
                break
            steer = cmd.steer_rad if cmd.enable else steer
        state = BicycleState(x, y, heading, speed, steer)
        geo = self.geometry
        n = len(sent)
        for i, (t, cmd) in enumerate(sent):
            end = sent[i + 1][0] if i + 1 < n else now
            lo = max(t, start)
            if end <= lo:
                continue
            state = simulate_step(state, cmd, end - lo, geo)
        return state.x_m, state.y_m, state.heading_rad, state.speed_mps


class LoopDelayEstimator:
    """The own loop's round trip ``D``, fitted from the reported wheel speeds against the commands sent.

    For each candidate delay of ``k`` ticks (0 up to ``max_delay_s``) it runs the drive's speed, as the firmware
    slews it, under the command sent ``k`` ticks before, and one candidate a tick ahead of that (a firmware that
    acts on a command and reports within the same period: a delay under one tick, read as 0). Each wheel-speed
    report adds its squared miss to every candidate's error (forgotten over ``memory_s``); without the candidate
    ahead, a prompt truck that backs and fills at a steady rhythm fits a delay of one rhythm's period.

    The estimate is the candidate that misses least, taken only once the speeds have told the candidates apart
    (the best under ``contrast`` of the median error: at a steady speed every candidate fits alike) and where the
    best explains the reports (its error under ``fit`` of the reports' own energy, and not at the end of the
    range: wheels that do not follow the commands at all, a truck stuck or held up, fit no delay). Otherwise the
    last estimate stands. A tick only records its command; the candidates catch up when the next report comes,
    outside the tick's own time."""

    def __init__(self, geometry: TruckGeometry, period_s: float, max_delay_s: float = 1.0,
                 memory_s: float = 20.0, contrast: float = 0.5, fit: float = 0.25, judge_every: int = 5) -> None:
        self.period_s = period_s
        self.geometry = geometry
        self.accel, self.brake = geometry.max_accel_mps2, geometry.max_brake_mps2
        n = round(max_delay_s / period_s) + 1
        self.delays_s = np.arange(-1, n) * period_s  # the candidate a tick ahead first
        self._n = n
        self._ring = np.zeros(2 * n)  # the commanded speeds of the last n ticks, twice over (0 while braking)
        self._i = 0
        self._pending: list[tuple[float, float]] = []  # commands recorded since the candidates last caught up
        self._v = np.zeros(n)  # each candidate's model speed
        self._err = np.zeros(n + 1)
        self._last = 0.0  # the last command's speed
        self._energy = 0.0  # the reports' own sum of squares, forgotten alike
        self._t_tick: float | None = None
        self._t_obs: float | None = None
        self.memory_s, self.contrast, self.fit, self.judge_every = memory_s, contrast, fit, judge_every
        self.delay_s = 0.0
        self.reports = 0

    def on_command(self, now: float, cmd: DriveCommand) -> None:
        """This tick's command."""
        self._pending.append((now, cmd.speed_mps if cmd.enable else 0.0))

    def _catch_up(self) -> None:
        """Run every candidate through the ticks recorded since the last report."""
        n, v = self._n, self._v
        for now, speed in self._pending:
            if self._t_tick is not None:
                dt = min(max(now - self._t_tick, 0.0), 4.0 * self.period_s)
                i = self._i
                target = self._ring[i + 1:i + n + 1][::-1]  # candidate k: the command of k ticks before the last
                slowing = (np.abs(target) < np.abs(v)) | (target * v < 0.0)
                step = np.where(slowing, self.brake * dt, self.accel * dt)
                before = v.copy()
                v += np.clip(target - v, -step, step)
                v[before * v < 0.0] = 0.0  # braking passes through zero before reversing
            self._t_tick = now
            self._i = i = (self._i + 1) % n
            self._ring[i] = self._ring[i + n] = speed
            self._last = speed
        self._pending.clear()

    def on_wheel_speed(self, now: float, speed_mps: float) -> None:
        """A wheel-speed report received at ``now``."""
        if self._pending:
            self._catch_up()
        keep = 1.0 if self._t_obs is None else math.exp(-max(now - self._t_obs, 0.0) / self.memory_s)
        self._t_obs = now
        v = self._v
        # the candidate a tick ahead: the prompt one, with the last command acting a period more
        ahead = slewed_speed(float(v[0]), self._last, self.geometry, self.period_s)
        err = self._err
        err *= keep
        err[0] += (ahead - speed_mps) ** 2
        err[1:] += np.square(v - speed_mps)
        self._energy = self._energy * keep + speed_mps * speed_mps
        self.reports += 1
        if self.reports % self.judge_every == 0:
            best = int(np.argmin(err))
            e = float(err[best])
            if best < self._n and e < self.contrast * float(np.median(err)) and e < self.fit * self._energy:
                self.delay_s = max(0.0, float(self.delays_s[best]))
