"""How the trucks drive on a site: what the onboard runtime and the simulated world must agree on.

* **Speed-up.** The defaults of :class:`~onboard.control.pursuit.TruckGeometry` and
  :class:`~onboard.control.pursuit.FollowerConfig` are an RC truck at 0.5 map units/s, i.e. 2 s per
  decision step on the default site. A *speed-up* ``k`` plays the same motion ``k`` times
  sooner: speeds times ``k``, accelerations times ``k²``, steering rate times ``k``, lengths
  unchanged. The kinematic bicycle is invariant under that scaling, so a truck follows the
  same paths, only faster — what lets a software-in-the-loop run of a whole test task take
  seconds instead of minutes while the control loop, message rates and staleness limits stay
  at their real-time values.
* **Decision step.** The time to cover one map unit at nominal speed (DESIGN.md: one
  environment step moves a truck one cell).
* **Start pose.** A truck starts on its start node facing that node's exit 0, so the world
  that places it and the runtime that initialises its pose filter agree without a heading sensor.
* **Keeping right.** The environment lets any number of trucks share a junction or a cell of a
  two-lane road; real trucks cannot stand on one point. Where a cell holds more than one
  truck, a truck keeps ``keep_right_units`` to the right of the flow line, so two trucks that
  the environment puts in one cell stand side by side, farther apart than the safety layer's
  minimum separation, and two trucks that swap places through a junction pass each other.
  Cells that hold one truck (single-lane roads, the excavator, the fill area) are driven on the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

from onboard.contract.site import Site
from onboard.control.pursuit import FollowerConfig, PathFollower, TruckGeometry
from onboard.control.safety import SafetyConfig
from onboard.errors import CoophaulError, SiteError

SPEEDUP_MIN, SPEEDUP_MAX = 0.1, 50.0  # the speed-ups a drive profile accepts


class SpeedupError(CoophaulError, ValueError):
    """A speed-up outside what a drive profile accepts."""


def check_speedup(value: float, option: str = "--speedup") -> float:
    """``value`` if it is a speed-up a drive profile accepts, else a one-line error naming ``option``."""
    if not SPEEDUP_MIN <= value <= SPEEDUP_MAX:  # NaN fails too
        raise SpeedupError(f"{option}: must be in {SPEEDUP_MIN:g}..{SPEEDUP_MAX:g}, got {value}")
    return value


@dataclass(frozen=True)
class DriveProfile:
    """Speeds, start poses and lane offsets for one site."""

    site: Site
    speedup: float = 1.0
    """Motion played this many times faster than the nominal RC truck (see the module doc)."""
    keep_right_units: float = 0.5
    """Offset to the right of the flow line in cells that hold more than one truck, in map units."""

    def __post_init__(self) -> None:
        check_speedup(self.speedup, "speedup")

    @cached_property
    def geometry(self) -> TruckGeometry:
        k = self.speedup
        g = TruckGeometry()
        return replace(
            g,
            max_accel_mps2=g.max_accel_mps2 * k * k,
            max_brake_mps2=g.max_brake_mps2 * k * k,
            max_steer_rate_rps=g.max_steer_rate_rps * k,
        )

    @cached_property
    def follower(self) -> FollowerConfig:
        k = self.speedup
        base = FollowerConfig.for_site(self.site)
        return replace(
            base,
            nominal_speed_mps=base.nominal_speed_mps * k,
            approach_decel_mps2=base.approach_decel_mps2 * k * k,
            min_speed_mps=base.min_speed_mps * k,
        )

    @property
    def step_s(self) -> float:
        """One decision step: one map unit at nominal speed."""
        return self.site.scale_m / self.follower.nominal_speed_mps

    @property
    def keep_right_m(self) -> float:
        return self.keep_right_units * self.site.scale_m

    @property
    def stop_speed_mps(self) -> float:
        """Below this a truck counts as standing (for service at the excavator and the fill area)."""
        return 0.02 * self.site.scale_m * self.speedup

    def start_pose(self, truck: int) -> tuple[float, float, float]:
        """``(x_m, y_m, heading_rad)`` where truck ``truck`` starts: its start node, facing exit 0."""
        g = self.site.graph
        node = self.site.node_index[self.site.starts[truck]]
        x, y = g.cell_xy[node] * self.site.scale_m
        nxt = int(g.neighbors[node, 0])
        nx, ny = g.cell_xy[nxt] * self.site.scale_m
        return float(x), float(y), math.atan2(float(ny - y), float(nx - x))

    def check_starts(self, n_trucks: int | None = None, min_separation_m: float | None = None) -> None:
        """Refuse start poses the physical world cannot place: two of the first ``n_trucks`` trucks (default: all
        the site's) closer than ``min_separation_m`` (default: the safety layer's). The environment lets several
        trucks start on one start node; real trucks placed on one point would collide at once."""
        n = self.site.n_trucks if n_trucks is None else n_trucks
        limit = SafetyConfig().min_separation_m if min_separation_m is None else min_separation_m
        poses = [self.start_pose(i)[:2] for i in range(n)]
        for j in range(n):
            for i in range(j):
                d = math.dist(poses[i], poses[j])
                if d < limit:
                    a, b = self.site.starts[i], self.site.starts[j]
                    raise SiteError(f"{self.site.source}: trucks[{j}].start: {b!r} is {d:.3f} m from truck {i}'s "
                                    f"start {a!r}; real trucks need {limit:g} m between them (the environment "
                                    "lets trucks share a start, the physical world cannot place them)")

    def make_follower(self, truck: int) -> KeepRightFollower:
        return KeepRightFollower(self.site, truck, self.geometry, self.follower, self.keep_right_m)


class KeepRightFollower(PathFollower):
    """A :class:`PathFollower` whose segments keep right by ``offset_m`` at cells that hold several trucks."""

    def __init__(
        self,
        site: Site,
        truck: int,
        geometry: TruckGeometry | None = None,
        config: FollowerConfig | None = None,
        offset_m: float = 0.0,
    ) -> None:
        super().__init__(site, truck, geometry, config)
        self.offset_m = offset_m
        self._wide: list[bool] = (site.graph.capacity > 1).tolist()
        self._segments: dict[tuple[int, int], tuple[tuple[float, float], tuple[float, float]]] = {}

    def segment_endpoints(self, cell: int, target: int) -> tuple[tuple[float, float], tuple[float, float]]:
        seg = self._segments.get((cell, target))
        if seg is None:  # a few dozen moves on a site: each worked out once
            seg = self._segments[cell, target] = self._kept_right(cell, target)
        return seg

    def _kept_right(self, cell: int, target: int) -> tuple[tuple[float, float], tuple[float, float]]:
        (ax, ay), (bx, by) = super().segment_endpoints(cell, target)
        length = math.hypot(bx - ax, by - ay)
        if length == 0.0 or self.offset_m == 0.0:
            return (ax, ay), (bx, by)
        # right of the direction of travel, map frame with y up: (uy, -ux)
        rx, ry = (by - ay) / length * self.offset_m, -(bx - ax) / length * self.offset_m
        if self._wide[cell]:
            ax, ay = ax + rx, ay + ry
        if self._wide[target]:
            bx, by = bx + rx, by + ry
        return (ax, ay), (bx, by)
