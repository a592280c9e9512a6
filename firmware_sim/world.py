"""Ground truth of the site: where every truck really is, what it carries, what has been delivered.

Each truck is a kinematic bicycle (:func:`onboard.control.pursuit.simulate_step`) in metres on the
site's map. Service follows the environment's rule on ground truth: the excavator loads an
empty truck that stands at a load node, one truck at a time, and the fill area empties a loaded
one standing at a dump node. "Stands" means within ``service_radius_units`` of the node and
slower than the profile's stop speed; the service takes ``steps - 0.5`` decision steps of
standing, half a step less than the truck's own count (:mod:`onboard.decider.task_belief`) waits, so a
truck that really stands where it believes it does is served before it drives off.

Separation is judged on ground truth: a *collision* is a pair of trucks closer than the safety
layer's minimum separation (counted once per approach), which the onboard safety layer exists to
prevent; the closest approach is kept too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from onboard.contract.messages import DriveCommand
from onboard.contract.site import Site
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import BicycleState, simulate_step
from onboard.control.safety import SafetyConfig

SERVICE_RADIUS_UNITS = 0.4
SEPARATION_HYSTERESIS_M = 0.05
MAX_SUBSTEP_S = 0.005


def floor_mm(d: float) -> float:
    """A distance for reports, rounded down to the millimetre: one under a limit never reads as the limit
    (0.5996 m is a violation of 0.6 m and reads 0.599, not 0.6)."""
    return math.floor(d * 1000.0) / 1000.0 if math.isfinite(d) else d


@dataclass
class TruckTruth:
    truck: int
    state: BicycleState
    loaded: bool = False
    dwell_s: float = 0.0  # standing at a service node, towards the current service
    odometer_m: float = 0.0


@dataclass
class WorldEvent:
    t: float
    kind: str  # loaded | dumped | collision | aborted_service
    trucks: tuple[int, ...]
    detail: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {"t": round(self.t, 3), "kind": self.kind, "trucks": list(self.trucks), **self.detail}


class World:
    """The physical site; :meth:`step` advances it under the commands the firmware applies."""

    def __init__(self, site: Site, profile: DriveProfile, n_trucks: int | None = None,
                 min_separation_m: float | None = None) -> None:
        self.site = site
        self.profile = profile
        self.n_trucks = site.n_trucks if n_trucks is None else n_trucks
        if not 1 <= self.n_trucks <= site.n_trucks:
            raise ValueError(f"trucks: site {site.name!r} has {site.n_trucks} trucks, asked for {self.n_trucks}")
        self.geometry = profile.geometry
        self.min_separation_m = SafetyConfig().min_separation_m if min_separation_m is None else min_separation_m
        profile.check_starts(self.n_trucks, self.min_separation_m)
        self.trucks = [TruckTruth(i, BicycleState(*profile.start_pose(i))) for i in range(self.n_trucks)]
        g = site.graph
        s = site.scale_m
        self._load_xy = [tuple(g.cell_xy[c] * s) for c in np.flatnonzero(g.load_cells)]
        self._dump_xy = [tuple(g.cell_xy[c] * s) for c in np.flatnonzero(g.dump_cells)]
        self._radius = SERVICE_RADIUS_UNITS * s
        self.load_need_s = max(site.task.load_steps - 0.5, 0.5) * profile.step_s
        self.dump_need_s = max(site.task.dump_steps - 0.5, 0.5) * profile.step_s
        self.delivered = 0
        self.collisions = 0
        self.min_distance_m = math.inf
        self.closest: dict[str, object] = {}
        self.events: list[WorldEvent] = []
        self.t = 0.0
        self._close: set[tuple[int, int]] = set()

    @property
    def target_loads(self) -> int:
        return self.site.task.target_loads

    @property
    def finished(self) -> bool:
        return self.delivered >= self.target_loads

    def step(self, commands: list[DriveCommand], dt: float) -> None:
        """Advance by ``dt`` seconds, each truck under its applied command (substeps keep it accurate)."""
        n = max(1, math.ceil(dt / MAX_SUBSTEP_S))
        h = dt / n
        for _ in range(n):
            for tr, cmd in zip(self.trucks, commands, strict=True):
                before = tr.state
                tr.state = simulate_step(before, cmd, h, self.geometry)
                tr.odometer_m += math.hypot(tr.state.x_m - before.x_m, tr.state.y_m - before.y_m)
            self.t += h
            self._service(h)
            self._separation()

    def _standing_at(self, tr: TruckTruth, spots: list[tuple[float, float]]) -> bool:
        if abs(tr.state.speed_mps) > self.profile.stop_speed_mps:
            return False
        return any(math.hypot(tr.state.x_m - x, tr.state.y_m - y) <= self._radius for x, y in spots)

    def _service(self, dt: float) -> None:
        # One truck at a time at each kind of service point: the one that has stood there longest.
        for spots, want_loaded, need, kind in ((self._load_xy, False, self.load_need_s, "loaded"),
                                               (self._dump_xy, True, self.dump_need_s, "dumped")):
            waiting = [tr for tr in self.trucks if tr.loaded == want_loaded and self._standing_at(tr, spots)]
            served = max(waiting, key=lambda tr: tr.dwell_s, default=None)
            for tr in self.trucks:
                if tr.loaded != want_loaded:
                    continue
                if tr is served:
                    tr.dwell_s += dt
                    if tr.dwell_s >= need:
                        tr.dwell_s = 0.0
                        tr.loaded = not want_loaded
                        if kind == "dumped":
                            self.delivered += 1
                        self.events.append(WorldEvent(self.t, kind, (tr.truck,), {"delivered": self.delivered}))
                elif tr.dwell_s > 0.0:
                    if not self._standing_at(tr, spots):
                        self.events.append(WorldEvent(self.t, "aborted_service", (tr.truck,),
                                                      {"dwell_s": round(tr.dwell_s, 3)}))
                    tr.dwell_s = 0.0

    def _separation(self) -> None:
        trucks = self.trucks
        for i in range(len(trucks)):
            for j in range(i):
                a, b = trucks[i].state, trucks[j].state
                d = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
                if d < self.min_distance_m:
                    self.min_distance_m = d
                    self.closest = {"t": round(self.t, 3), "trucks": [j, i], "distance_m": round(d, 3),
                                    "at": [[round(b.x_m, 2), round(b.y_m, 2)], [round(a.x_m, 2), round(a.y_m, 2)]]}
                pair = (j, i)
                if d < self.min_separation_m:
                    if pair not in self._close:
                        self._close.add(pair)
                        self.collisions += 1
                        self.events.append(WorldEvent(self.t, "collision", pair, {"distance_m": round(d, 3)}))
                elif d >= self.min_separation_m + SEPARATION_HYSTERESIS_M:
                    self._close.discard(pair)

    def snapshot(self) -> list[dict[str, object]]:
        return [{"truck": tr.truck, "x_m": round(tr.state.x_m, 3), "y_m": round(tr.state.y_m, 3),
                 "heading_rad": round(tr.state.heading_rad, 3), "speed_mps": round(tr.state.speed_mps, 3),
                 "loaded": tr.loaded, "odometer_m": round(tr.odometer_m, 2)} for tr in self.trucks]
