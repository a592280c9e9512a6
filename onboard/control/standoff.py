"""Getting out of a standoff (two trucks on their moves, each inside the other's minimum separation),
out of a moving peer's path, and back onto the road from off the map.

The safety layer lets a truck inside the separation make only a move that opens the gap
(:meth:`onboard.control.safety.SafetyLayer.opens_gap`). Pure pursuit towards the move's target often is not
one: at a junction two car-like trucks can stand each in the other's way — one wants to go where the
other stands, and neither can turn on the spot — and then both stand for good, since nothing else
moves them. The environment has no such state: a junction holds any number of trucks.

So a truck whose move has been vetoed for minimum separation alone for a while *backs out*: among
slow arcs forward and in reverse at full lock either way and straight, it drives the one that the
safety layer accepts, that keeps it on the road, and that ends farthest from the nearest peer, until
the gap is ``clear_m`` or it has no such arc left; then it resumes its move. Each truck decides this
alone, from the same peer estimates it brakes on; two trucks backing out of each other's way both open
the gap. No arc is invented that the layer would veto: the layer still judges every command.

A waiting truck that makes way for a moving peer while standing in that peer's path (its position, then
the segment of its broadcast move) likewise drives the slow arc that takes it farthest off the path
(:func:`clear_path_command`): straight along its heading, it could only go further out or back at the peer.

A truck off the map (:data:`onboard.control.safety.Veto.OFF_MAP`) likewise drives the slow arc that ends nearest
the road (:func:`road_return_command`), until it is well back on it (the runtime: within
``RETURN_UNTIL_UNITS`` of a flow line), and then decides again.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

from onboard.contract.messages import DriveCommand
from onboard.control.pursuit import FollowerConfig, TruckGeometry, arc_offset
from onboard.control.safety import OwnState, SafetyLayer
from onboard.estimation.filters import PeerEstimate
from onboard.estimation.mapmatch import MapMatcher

ESCAPE_AFTER_STEPS = 1.0  # a move vetoed for minimum separation this many decision steps backs out
ESCAPE_EXTRA_M = 0.2  # ... until the nearest peer is min separation + this away
ESCAPE_SPEED_FRACTION = 0.25  # ... at this fraction of the nominal speed
CLEAR_PATH_ARC_M = 0.4  # a waiting truck in a moving peer's way judges its arcs over this length ...
CLEAR_PATH_MIN_GAIN_M = 0.01  # ... and drives one only if it ends at least this much farther off the peer's path


def slow_arcs(truck: int, config: FollowerConfig, geometry: TruckGeometry) -> list[DriveCommand]:
    """The manoeuvres a recovery picks from: slow, forward and in reverse, straight and at full lock either way."""
    v = max(ESCAPE_SPEED_FRACTION * config.nominal_speed_mps, config.min_speed_mps)
    return [DriveCommand(truck=truck, speed_mps=direction * v, steer_rad=steer, enable=True)
            for direction in (1.0, -1.0) for steer in (0.0, geometry.max_steer_rad, -geometry.max_steer_rad)]


def close_peers(own: OwnState, peers: Sequence[PeerEstimate], truck: int, within_m: float,
                stale: bool = False) -> list[PeerEstimate]:
    """The fresh peers nearer than ``within_m`` (``stale``: the stale ones, where last heard of)."""
    return [p for p in peers if p.stale == stale and p.truck != truck
            and math.hypot(own.x_m - p.x_m, own.y_m - p.y_m) < within_m]


def escape_command(
    truck: int,
    own: OwnState,
    close: Sequence[PeerEstimate],
    safety: SafetyLayer,
    matcher: MapMatcher,
    config: FollowerConfig,
    geometry: TruckGeometry,
    max_off_road_m: float,
) -> DriveCommand | None:
    """The slow arc that opens the gap to every peer in ``close`` most while ending on the road
    (within ``max_off_road_m`` of a flow line), or None when no arc does."""
    best, best_gap = None, -math.inf
    for cmd in slow_arcs(truck, config, geometry):
        if not all(safety.opens_gap(own, p, cmd) for p in close):
            continue
        ex, ey = safety.arc_end(own, cmd)
        if matcher.locate(ex, ey).distance_m > max_off_road_m:
            continue
        gap = min(math.hypot(ex - p.x_m, ey - p.y_m) for p in close)
        if gap > best_gap:
            best, best_gap = cmd, gap
    return best


def distance_to_path(x: float, y: float, path: Sequence[tuple[float, float]]) -> float:
    """Distance (m) from a point to a polyline."""
    best = math.inf
    for (ax, ay), (bx, by) in itertools.pairwise(path):
        dx, dy = bx - ax, by - ay
        n2 = dx * dx + dy * dy
        t = 0.0 if n2 == 0.0 else min(max(((x - ax) * dx + (y - ay) * dy) / n2, 0.0), 1.0)
        best = min(best, math.hypot(x - ax - t * dx, y - ay - t * dy))
    return best


def clear_path_command(truck: int, own: OwnState, path: Sequence[tuple[float, float]], safety: SafetyLayer,
                       matcher: MapMatcher, config: FollowerConfig, geometry: TruckGeometry,
                       max_off_road_m: float) -> DriveCommand | None:
    """The slow arc that takes a waiting truck farthest off a moving peer's ``path`` (its position, then its
    move's segment) over ``CLEAR_PATH_ARC_M`` while staying on the road (within ``max_off_road_m`` of a flow
    line); None when no arc gains ``CLEAR_PATH_MIN_GAIN_M``. The safety layer judges it like any command.

    Making way straight along its heading, a truck standing beside the start of a peer's lane can only
    drive further out (off the road: it stands) or back towards the peer; the peer's move, vetoed for
    minimum separation, backs out and comes back for good (seen at both junctions under stalls). An arc
    swings it out of the lane."""
    d0 = distance_to_path(own.x_m, own.y_m, path)
    best, best_d = None, d0 + CLEAR_PATH_MIN_GAIN_M
    wheelbase = geometry.wheelbase_m
    for cmd in slow_arcs(truck, config, geometry):
        curvature = math.tan(cmd.steer_rad) / wheelbase
        d = d0
        for k in (1, 2):  # judged where the arc is half-way and at its end: it must not swing nearer on the way
            dx, dy = arc_offset(own.heading_rad, curvature, math.copysign(CLEAR_PATH_ARC_M * k / 2, cmd.speed_mps))
            ex, ey = own.x_m + dx, own.y_m + dy
            d = distance_to_path(ex, ey, path) if matcher.locate(ex, ey).distance_m <= max_off_road_m else -math.inf
            if d < d0:
                break
        if d > best_d:
            best, best_d = cmd, d
    return best


def road_return_command(truck: int, own: OwnState, safety: SafetyLayer, config: FollowerConfig,
                        geometry: TruckGeometry, prefer: DriveCommand | None = None) -> DriveCommand | None:
    """Off the map, the slow arc that brings the truck nearest the road (the layer's
    :meth:`~onboard.control.safety.SafetyLayer.road_gain`), or None when none comes nearer. ``prefer`` (the arc
    driven last) is kept while it still comes nearer, so the truck does not rock between gears.

    A truck that has drifted past the off-map distance (a wide swing on a reverse, a make-way shove)
    is vetoed for every move whose arc does not head back; its own move's pure pursuit need not be one,
    and then it stood there for good."""
    if prefer is not None and safety.road_gain(own, prefer) > 0.0:
        return prefer
    best, best_gain = None, 0.0
    for cmd in slow_arcs(truck, config, geometry):
        gain = safety.road_gain(own, cmd)
        if gain > best_gain:
            best, best_gain = cmd, gain
    return best
