"""Path following: a discrete action becomes a flow-line setpoint and drive commands.

An action (see :mod:`onboard.contract.actions`) taken in cell ``c`` names a neighbouring
target cell; the path is the straight segment between the two cell centres,
the same flow line the environment moves a truck along in one step. A
car-like truck follows it by **pure pursuit** from the rear axle (the pose
filter's reference point): steer so that a circular arc passes through a goal
point one look-ahead distance further along the line.

Two choices that a straight reading of "pure pursuit" leaves open:

* The goal point is taken on the segment's *extension* past the target, so the
  look-ahead never shrinks to zero on arrival (which would make steering
  twitch); speed, not the goal point, is what brings the truck to a stop.
* A target behind the truck (the goal point more than ``max_forward_turn_rad``
  off its heading when the move starts) is reached in reverse. Backing off on a
  road — the only way to leave a single-lane standoff or a load point — is an
  ordinary action, and a car-like truck cannot turn on the spot. Reverse pure
  pursuit is forward pure pursuit with the heading turned by pi and the steering
  sign flipped, which is exact for the kinematic bicycle.

:func:`simulate_step` is the kinematic bicycle those commands are meant for,
with slew-limited speed and steering; tests and the firmware simulation close
the loop through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from onboard.contract.actions import next_cell
from onboard.contract.messages import DriveCommand
from onboard.contract.site import Site


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def arc_offset(heading_rad: float, curvature_per_m: float, s_m: float) -> tuple[float, float]:
    """Where a kinematic bicycle at constant curvature ends up after driving ``s_m`` (signed: negative
    in reverse) from heading ``heading_rad``, relative to where it started."""
    h = heading_rad
    if abs(curvature_per_m) < 1e-9:
        return s_m * math.cos(h), s_m * math.sin(h)
    k = curvature_per_m
    return (math.sin(h + k * s_m) - math.sin(h)) / k, (math.cos(h) - math.cos(h + k * s_m)) / k


def pursuit_steer(x_m: float, y_m: float, heading_rad: float, goal_x_m: float, goal_y_m: float, reverse: bool,
                  geometry: TruckGeometry) -> tuple[float, float]:
    """Pure pursuit onto a goal point from the rear-axle pose: ``(steer_rad, alpha)``, where ``alpha`` is
    the goal's bearing off the direction of motion (the heading, turned round when ``reverse``)."""
    h = heading_rad + math.pi if reverse else heading_rad
    gx, gy = goal_x_m - x_m, goal_y_m - y_m
    alpha = _wrap(math.atan2(gy, gx) - h)
    steer = math.atan2(2.0 * geometry.wheelbase_m * math.sin(alpha), max(math.hypot(gx, gy), 1e-6))
    if reverse:
        steer = -steer
    return min(max(steer, -geometry.max_steer_rad), geometry.max_steer_rad), alpha


@dataclass(frozen=True)
class TruckGeometry:
    """The truck as a kinematic bicycle, reference point at the rear axle."""

    wheelbase_m: float = 0.3
    """Rear to front axle."""
    max_steer_rad: float = 0.6
    """Largest front-wheel angle either way (about 34°, usual for RC trucks). With the default
    wheelbase the turning radius is 0.44 m, tight enough that the default site's 116° turn at
    J3 (taken in reverse as a 64° turn) stays within 0.4 m of the flow lines."""
    max_accel_mps2: float = 1.0
    """Drive acceleration limit."""
    max_brake_mps2: float = 2.0
    """Braking deceleration limit (also used when a command disables the drive)."""
    max_steer_rate_rps: float = 4.0
    """Steering servo slew rate."""


@dataclass(frozen=True)
class FollowerConfig:
    """Tuning of :class:`PathFollower`; lengths in metres, see :meth:`for_site`."""

    nominal_speed_mps: float = 0.5
    """Cruise speed: one environment step is one map unit at this speed."""
    lookahead_m: float = 0.5
    """Pure-pursuit look-ahead along the flow line."""
    approach_decel_mps2: float = 0.5
    """Speed profile ``sqrt(2 a d)`` into the target: slow down approaching it."""
    min_speed_mps: float = 0.05
    """Floor of the approach profile, so the truck does not creep forever."""
    stop_tol_m: float = 0.02
    """Along-track distance to the target at which speed is zero."""
    arrive_tol_m: float = 0.15
    """Along-track distance short of the target centre that counts as arrived."""
    lateral_tol_m: float = 0.4
    """Cross-track error still counted as arrived: a car-like truck turning at a junction
    sharper than its turning circle allows cannot be on the line yet, and the next segment
    starts from the cell centre again, so the error does not accumulate."""
    max_forward_turn_rad: float = math.pi / 2
    """A move whose way ahead (see :meth:`PathFollower.set_action`) is more than this off the heading
    is driven in reverse."""
    reverse_speed_scale: float = 1.0
    """Reverse speed as a fraction of forward speed."""
    misalign_speed_floor: float = 0.3
    """Speed is scaled by ``cos(alpha)`` when the goal is off the nose, down to this fraction."""

    @classmethod
    def for_site(cls, site: Site, **overrides: float) -> FollowerConfig:
        """Defaults scaled to the site's map unit (they are tuned for ``scale_m = 1``)."""
        s = site.scale_m
        base = cls()
        scaled = cls(
            nominal_speed_mps=base.nominal_speed_mps * s,
            lookahead_m=base.lookahead_m * s,
            approach_decel_mps2=base.approach_decel_mps2 * s,
            min_speed_mps=base.min_speed_mps * s,
            stop_tol_m=base.stop_tol_m * s,
            arrive_tol_m=base.arrive_tol_m * s,
            lateral_tol_m=base.lateral_tol_m * s,
        )
        return replace(scaled, **overrides)


@dataclass(slots=True)
class PathSetpoint:
    """Where the truck is relative to its current flow-line segment."""

    along_m: float  # progress from the segment start (may be < 0 or > length)
    remaining_m: float  # along-track distance still to go to the target centre
    cross_track_m: float  # signed, left of the direction of travel positive
    goal_x_m: float  # pure-pursuit goal point
    goal_y_m: float


class PathFollower:
    """Action -> target cell -> pure-pursuit :class:`DriveCommand` for one truck.

    Call :meth:`set_action` whenever the policy decides (each environment step),
    :meth:`command` at the control rate.
    """

    def __init__(
        self,
        site: Site,
        truck: int,
        geometry: TruckGeometry | None = None,
        config: FollowerConfig | None = None,
    ) -> None:
        self.site = site
        self.truck = truck
        self.geometry = geometry or TruckGeometry()
        self.config = config or FollowerConfig.for_site(site)
        # plain Python lists: read once per decision, where numpy scalar indexing costs more than the maths
        self._n_cells = site.graph.n_cells
        self._n_exits = site.graph.max_degree
        self._xy: list[tuple[float, float]] = [(float(x), float(y)) for x, y in site.graph.cell_xy * site.scale_m]
        self.from_cell = -1
        self.target_cell = -1
        self.reverse = False
        self.carry_m = 0.0  # the way on past the target, driven through without braking (:meth:`carry_on`)
        self._regear = False
        self._ax = self._ay = self._ux = self._uy = self._len = 0.0

    def target_of(self, cell: int, action: int) -> int:
        """The cell ``action`` leads to from ``cell`` (itself for a wait or a missing exit)."""
        if not 0 <= cell < self._n_cells:
            raise ValueError(f"cell: {cell} is not a cell of site {self.site.name!r} (off the map?)")
        if not 0 <= action <= self._n_exits:
            raise ValueError(f"action: {action} is not in 0..{self._n_exits}")
        return next_cell(self.site.graph.exits, cell, action)

    @property
    def waiting(self) -> bool:
        return self.target_cell < 0 or self.target_cell == self.from_cell

    def set_action(self, cell: int, action: int, heading_rad: float, x_m: float | None = None,
                   y_m: float | None = None) -> int:
        """Start executing ``action`` from ``cell``; returns the target cell.

        The gear: reverse when the way ahead is more than ``max_forward_turn_rad`` off the heading.
        Given the truck's position, the way ahead is the bearing of the pure-pursuit goal point from
        it — what the truck will steer for; without, the segment's direction. They differ when the
        truck stands off the segment's start: a truck that turned half-way into another move (say,
        facing south 0.4 m below a junction) and is now sent west along the line would find the
        segment only 76° off its nose, yet the point it must steer for 117° behind it — forward, it
        would loop out on its turning circle, off the road; in reverse it backs onto the line.

        Repeating the move already in progress keeps its gear, so a policy that
        re-decides mid-move does not make the truck hunt between forward and reverse — unless
        :meth:`reconsider_gear` was called since (the truck has been driven off the move meanwhile).
        """
        target = self.target_of(cell, action)
        self.carry_m = 0.0
        if (cell, target) == (self.from_cell, self.target_cell) and not self._regear:
            return target
        self.from_cell, self.target_cell, self._regear = cell, target, False
        (ax, ay), (bx, by) = self.segment_endpoints(cell, target)
        dx, dy = float(bx - ax), float(by - ay)
        length = math.hypot(dx, dy)
        self._ax, self._ay, self._len = float(ax), float(ay), length
        if length > 0.0:
            ux, uy = self._ux, self._uy = dx / length, dy / length
            wx, wy = ux, uy  # the way ahead: the segment's direction, or towards the goal point
            if x_m is not None and y_m is not None:
                sp = self.setpoint(x_m, y_m)
                gx, gy = sp.goal_x_m - x_m, sp.goal_y_m - y_m
                if math.hypot(gx, gy) > 1e-9:
                    wx, wy = gx, gy
            off = (math.cos(heading_rad) * wx + math.sin(heading_rad) * wy) / math.hypot(wx, wy)
            self.reverse = off < math.cos(self.config.max_forward_turn_rad)
        else:
            self._ux, self._uy = math.cos(heading_rad), math.sin(heading_rad)
            self.reverse = False
        return target

    def continues(self, action: int, max_turn_rad: float) -> float:
        """The length of the move ``action`` from this move's target when it goes on forward from this forward move,
        turning less than ``max_turn_rad``: the way the truck may drive through the target without braking. 0 for
        a wait, a reverse, a sharper turn."""
        if self.waiting or self.reverse or self._len == 0.0:
            return 0.0
        nxt = self.target_of(self.target_cell, action)
        if nxt == self.target_cell or nxt == self.from_cell:
            return 0.0
        (ax, ay), (bx, by) = self.segment_endpoints(self.target_cell, nxt)
        length = math.hypot(bx - ax, by - ay)
        if length == 0.0 or (self._ux * (bx - ax) + self._uy * (by - ay)) / length < math.cos(max_turn_rad):
            return 0.0
        return length

    def carry_on(self, carry_m: float) -> None:
        """Drive through this move's target without braking for ``carry_m`` more (the next move's length), until the
        next :meth:`set_action`."""
        self.carry_m = carry_m

    def reconsider_gear(self) -> None:
        """Choose the gear afresh at the next :meth:`set_action`, even for the move in progress: the truck
        was driven by something else meanwhile (back onto the road), so the gear chosen where the move
        started may now point it away — reversing on full lock off the map again, in a loop."""
        self._regear = True

    def segment_endpoints(self, cell: int, target: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """Start and end (metres) of the segment a move ``cell -> target`` follows: the two cell centres.

        The seam for a follower that places trucks beside the flow line (keeping right on a wide road).
        """
        return self._xy[cell], self._xy[target]

    def setpoint(self, x_m: float, y_m: float) -> PathSetpoint:
        rx, ry = x_m - self._ax, y_m - self._ay
        along = rx * self._ux + ry * self._uy
        cross = self._ux * ry - self._uy * rx
        sg = along + self.config.lookahead_m
        return PathSetpoint(
            along_m=along,
            remaining_m=self._len - along,
            cross_track_m=cross,
            goal_x_m=self._ax + sg * self._ux,
            goal_y_m=self._ay + sg * self._uy,
        )

    def arrived(self, x_m: float, y_m: float, reach_m: float = 0.0) -> bool:
        """At the target: along-track within ``arrive_tol_m`` (plus ``reach_m``: arriving within that much more
        travel), cross-track within ``lateral_tol_m``.

        Always true while waiting.
        """
        if self.waiting:
            return True
        sp = self.setpoint(x_m, y_m)
        return (sp.remaining_m <= self.config.arrive_tol_m + reach_m
                and abs(sp.cross_track_m) <= self.config.lateral_tol_m)

    def command(self, x_m: float, y_m: float, heading_rad: float) -> DriveCommand:
        """Pure-pursuit speed and steering from the estimated rear-axle pose."""
        if self.waiting:
            return DriveCommand(truck=self.truck, speed_mps=0.0, steer_rad=0.0, enable=True)
        c = self.config
        ux, uy = self._ux, self._uy
        along = (x_m - self._ax) * ux + (y_m - self._ay) * uy  # :meth:`setpoint`, inline: once per tick
        sg = along + c.lookahead_m
        steer, alpha = pursuit_steer(x_m, y_m, heading_rad, self._ax + sg * ux, self._ay + sg * uy, self.reverse,
                                     self.geometry)
        go = self._len - along - c.stop_tol_m + self.carry_m
        cross = ux * (y_m - self._ay) - uy * (x_m - self._ax)
        if go <= 0.0 and abs(cross) > c.lateral_tol_m:  # at the target along the line but off it: creep back on
            speed = -c.min_speed_mps if self.reverse else c.min_speed_mps
        elif go <= 0.0:
            speed = 0.0
        else:
            speed = min(c.nominal_speed_mps, math.sqrt(2.0 * c.approach_decel_mps2 * go))
            speed *= max(c.misalign_speed_floor, math.cos(min(abs(alpha), math.pi / 2)))
            speed = max(speed, c.min_speed_mps)
            if self.reverse:
                speed = -speed * c.reverse_speed_scale
        return DriveCommand(truck=self.truck, speed_mps=speed, steer_rad=steer, enable=True)


# --------------------------------------------------------------------------- plant


@dataclass(frozen=True, slots=True)
class BicycleState:
    """Ground truth of a kinematic bicycle (rear-axle reference)."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float = 0.0  # signed: negative in reverse
    steer_rad: float = 0.0
    yaw_rate_rps: float = 0.0  # over the last step: what a gyro would read


def _slew(value: float, target: float, rate: float, dt: float) -> float:
    step = rate * dt
    return value + min(max(target - value, -step), step)


def slewed_speed(v0: float, v_set: float, geometry: TruckGeometry, dt: float) -> float:
    """The drive's speed ``dt`` after ``v0`` towards ``v_set``: accelerating at ``max_accel_mps2``, slowing at
    ``max_brake_mps2``, and braking through zero before it reverses."""
    slowing = abs(v_set) < abs(v0) or v_set * v0 < 0.0
    v = _slew(v0, v_set, geometry.max_brake_mps2 if slowing else geometry.max_accel_mps2, dt)
    return 0.0 if v0 * v < 0.0 else v


def simulate_step(
    state: BicycleState, cmd: DriveCommand, dt: float, geometry: TruckGeometry | None = None
) -> BicycleState:
    """Advance the bicycle by ``dt`` under ``cmd``; ``enable=False`` brakes at ``max_brake_mps2``.

    Speed and steering slew towards their set-points (accelerating at
    ``max_accel_mps2``, slowing at ``max_brake_mps2``); the pose integrates
    with the midpoint heading, exact enough at control-rate steps.
    """
    geo = geometry or TruckGeometry()
    v0 = state.speed_mps
    if cmd.enable:
        v_set = cmd.speed_mps
        steer_set = min(max(cmd.steer_rad, -geo.max_steer_rad), geo.max_steer_rad)
    else:
        v_set, steer_set = 0.0, state.steer_rad
    v = slewed_speed(v0, v_set, geo, dt)
    steer = _slew(state.steer_rad, steer_set, geo.max_steer_rate_rps, dt)
    yaw_rate = v * math.tan(steer) / geo.wheelbase_m
    hm = state.heading_rad + 0.5 * yaw_rate * dt
    return BicycleState(
        x_m=state.x_m + v * math.cos(hm) * dt,
        y_m=state.y_m + v * math.sin(hm) * dt,
        heading_rad=_wrap(state.heading_rad + yaw_rate * dt),
        speed_mps=v,
        steer_rad=steer,
        yaw_rate_rps=yaw_rate,
    )


def cell_centre_m(site: Site, cell: int) -> tuple[float, float]:
    """Centre of ``cell`` in metres."""
    x, y = np.asarray(site.graph.cell_xy[cell]) * site.scale_m
    return float(x), float(y)
