"""One truck's simulated low-level firmware: the safety rules a motor controller enforces by itself.

* Controls are off until an :class:`~onboard.contract.messages.ArmCommand` arms the drive; disarming brakes.
* A DriveCommand is applied only while fresh: if commands stop for longer than ``watchdog_s``
  the drive brakes (and says so by counting a watchdog trip) until commands come back.
* An engaged :class:`~onboard.contract.messages.EStop` from any source brakes and latches until that
  source releases it; the status reports it.
* Set-points are applied through the bicycle model's acceleration and steering-rate limits
  (:func:`onboard.control.pursuit.simulate_step`), so a command cannot jump the truck's speed.

It reports :class:`~onboard.contract.messages.FirmwareStatus` (armed, e-stop, wheel speed and gyro yaw
rate with noise, battery) and :class:`~onboard.contract.messages.PositionFix` (a positioning system:
Gaussian noise, occasional outliers, configurable dropout) about its truck's ground truth.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from onboard.contract.messages import ArmCommand, DriveCommand, EStop, FirmwareStatus, Message, PositionFix
from onboard.control.pursuit import BicycleState


@dataclass(frozen=True)
class FirmwareConfig:
    """Noise and limits of the simulated firmware and positioning; lengths in map units scale with the site."""

    watchdog_s: float = 0.2
    """Drive commands older than this are not applied: the firmware brakes."""
    wheel_speed_sigma: float = 0.01
    """Wheel-speed noise, map units/s at speed-up 1 (scaled by scale_m and the speed-up), plus 1 % of speed."""
    yaw_rate_sigma_rps: float = 0.01
    """Gyro noise at speed-up 1 (scaled by the speed-up)."""
    fix_sigma: float = 0.02
    """True position-fix noise (map units, per axis)."""
    fix_reported_sigma: float = 0.03
    """The sigma each fix claims (a positioning system is a little pessimistic about itself)."""
    outlier_probability: float = 0.01
    """Chance that a fix is an outlier (a multipath jump) of 1 to 2 map units."""
    fix_dropout: float = 0.0
    """Chance that a fix is not sent at all."""
    battery_v: float = 7.4


class TruckFirmware:
    """The firmware of one truck: messages in, applied command and reports out; clock-free."""

    def __init__(self, truck: int, *, scale_m: float = 1.0, speedup: float = 1.0,
                 config: FirmwareConfig | None = None, seed: int = 0) -> None:
        self.truck = truck
        self.config = config or FirmwareConfig()
        self._rng = random.Random(seed * 1000 + truck)
        c = self.config
        self._speed_sigma = c.wheel_speed_sigma * scale_m * speedup
        self._yaw_sigma = c.yaw_rate_sigma_rps * speedup
        self._fix_sigma = c.fix_sigma * scale_m
        self._fix_reported = c.fix_reported_sigma * scale_m
        self._scale = scale_m
        self.armed = False
        self.estop_sources: set[int] = set()
        self.last_command: DriveCommand | None = None
        self.t_command = -math.inf
        self.watchdog_trips = 0
        self.fixes_sent = self.fixes_dropped = self.outliers = 0
        self._watchdog_tripped = False
        self._brake = DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=False)

    @property
    def estop(self) -> bool:
        return bool(self.estop_sources)

    def on_message(self, msg: Message, now: float) -> None:
        if isinstance(msg, DriveCommand) and msg.truck == self.truck:
            self.last_command, self.t_command = msg, now
        elif isinstance(msg, ArmCommand) and msg.truck == self.truck:
            self.armed = msg.arm
        elif isinstance(msg, EStop):
            if msg.engaged:
                self.estop_sources.add(msg.source)
            else:
                self.estop_sources.discard(msg.source)

    def applied(self, now: float) -> DriveCommand:
        """The set-point the motor controller drives towards now: the last command, or a brake."""
        cmd = self.last_command
        fresh = cmd is not None and now - self.t_command <= self.config.watchdog_s
        if self.armed and cmd is not None and not fresh and not self._watchdog_tripped:
            self.watchdog_trips += 1
        self._watchdog_tripped = self.armed and cmd is not None and not fresh
        if not self.armed or self.estop or not fresh or cmd is None or not cmd.enable:
            return self._brake
        return cmd

    def status(self, truth: BicycleState) -> FirmwareStatus:
        rng = self._rng
        v = truth.speed_mps
        return FirmwareStatus(
            truck=self.truck,
            armed=self.armed,
            estop=self.estop,
            wheel_speed_mps=v + rng.gauss(0.0, self._speed_sigma + 0.01 * abs(v)),
            yaw_rate_rps=truth.yaw_rate_rps + rng.gauss(0.0, self._yaw_sigma),
            battery_v=self.config.battery_v,
        )

    def fix(self, truth: BicycleState) -> PositionFix | None:
        rng, c = self._rng, self.config
        if rng.random() < c.fix_dropout:
            self.fixes_dropped += 1
            return None
        x = truth.x_m + rng.gauss(0.0, self._fix_sigma)
        y = truth.y_m + rng.gauss(0.0, self._fix_sigma)
        if rng.random() < c.outlier_probability:
            r, a = rng.uniform(1.0, 2.0) * self._scale, rng.uniform(-math.pi, math.pi)
            x, y = x + r * math.cos(a), y + r * math.sin(a)
            self.outliers += 1
        self.fixes_sent += 1
        return PositionFix(truck=self.truck, x_m=x, y_m=y, sigma_m=self._fix_reported)

    def stats(self) -> dict[str, int | bool]:
        return {"armed": self.armed, "estop": self.estop, "watchdog_trips": self.watchdog_trips,
                "fixes_sent": self.fixes_sent, "fixes_dropped": self.fixes_dropped, "outliers": self.outliers}
