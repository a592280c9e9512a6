"""The environment's capacity rule, made physical: when a move into a one-truck cell must wait, and where.

The environment (``trainer/env/vector.py``, step 3) blocks a move whose target would hold more
trucks than its capacity, judged *after* all moves — so a truck may move into the excavator in the
same step as the truck there moves out, even towards it. Real trucks would meet nose to nose in
between, and each one's safety layer would then veto the other for good. So the runtime holds
(waits) a move into a cell that holds one truck while a peer is in it — unless that peer is leaving
it away from us, which we may follow — or while a peer with a lower id is entering it too (the
single-lane tie-break of :mod:`onboard.control.safety`). The policy decides again next step, as after any
blocked move. The check is made when the move is chosen and again at every tick until the truck is
in the cell: a peer that arrives in it meanwhile (it decided earlier, or its broadcast was late) and is
not leaving away from us turns our move into that wait, before the two meet nose to nose.

A truck that waits at a junction for such a cell drives to a waiting spot (:func:`hold_spot`,
:func:`approach`): the start of its own move's lane, a little further back. Not where it happened to
stop: that is often the spot where the occupant, leaving, will arrive (the waiting truck backed out
of the cell along the same lane), and two trucks would then stand nose to nose for good.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from onboard.contract.actions import WAIT, next_cell
from onboard.contract.messages import DriveCommand
from onboard.contract.site import Site
from onboard.control.pursuit import FollowerConfig, PathFollower, TruckGeometry, pursuit_steer
from onboard.estimation.filters import PeerEstimate

HOLD_BACK_UNITS = 0.25  # how much further from the one-truck cell a waiting truck stands, in map units
APPROACH_LOCK_SHARE = 0.9  # approach() drives an arc only up to this share of full lock: else straight first


def _away(site: Site, target: int, p_to: int, cell: int) -> bool:
    """Whether a peer leaving ``target`` for ``p_to`` moves away from a truck coming from ``cell``."""
    xy = site.graph.cell_xy
    return float(np.dot(xy[p_to] - xy[target], xy[target] - xy[cell])) > 0.0


def occupied(site: Site, cell: int, target: int, peers: Sequence[PeerEstimate]) -> bool:
    """Whether a fresh peer is in one-truck cell ``target`` and not leaving it away from a truck coming
    from ``cell``."""
    if target == cell or site.graph.capacity[target] != 1:
        return False
    n_cells = site.graph.n_cells
    for p in peers:
        s = p.state
        if p.stale or s.cell != target or not 0 <= s.cell < n_cells:
            continue
        p_to = next_cell(site.graph.exits, s.cell, s.action)
        leaving_ahead = p_to not in (target, cell) and _away(site, target, p_to, cell)
        if not leaving_ahead:  # it stays, or comes our way: wait until it is out
            return True
    return False


def held(site: Site, truck: int, cell: int, target: int, peers: Sequence[PeerEstimate]) -> bool:
    """Whether truck ``truck``'s move ``cell -> target`` must wait for a one-truck cell to clear: it is
    :func:`occupied`, or a peer with a lower id is entering it too."""
    if target == cell or site.graph.capacity[target] != 1:
        return False
    if occupied(site, cell, target, peers):
        return True
    n_cells = site.graph.n_cells
    for p in peers:
        s = p.state
        if p.stale or not 0 <= s.cell < n_cells or s.cell == target:
            continue
        if s.truck < truck and next_cell(site.graph.exits, s.cell, s.action) == target:
            return True
    return False


def hold_spot(site: Site, follower: PathFollower, cell: int, target: int) -> tuple[float, float] | None:
    """Where to wait at junction ``cell`` for ``target``: the keep-right start of the move ``cell -> target``,
    ``HOLD_BACK_UNITS`` further back along it — the lane of that move, clear of the spots where trucks
    leaving ``target`` (or passing through) arrive. None off a junction (a one-truck cell: stay put)."""
    if site.graph.capacity[cell] <= 1:
        return None
    (ax, ay), (bx, by) = follower.segment_endpoints(cell, target)
    length = math.hypot(bx - ax, by - ay)
    if length == 0.0:
        return None
    back = HOLD_BACK_UNITS * site.scale_m / length
    return ax - (bx - ax) * back, ay - (by - ay) * back


def approach(truck: int, x: float, y: float, h: float, spot: tuple[float, float], config: FollowerConfig,
             geometry: TruckGeometry, *, clear_lock: bool = False) -> DriveCommand:
    """Slowly to ``spot`` (forward if it lies ahead, else in reverse), steering by pure pursuit onto it;
    stands once within ``arrive_tol_m``.

    Pure pursuit drives the arc from here, tangent to the heading, through the spot. A spot inside the
    turning circle (beside the truck, nearer than that arc at full lock) has no such arc: the truck circles
    it, or rocks back and forth beside it. With ``clear_lock`` it first drives straight away from such a
    spot along its heading (in reverse for a spot ahead, forward for one behind) until the arc is within
    ``APPROACH_LOCK_SHARE`` of full lock — only where that room is the truck's own (a service node's cell:
    a waiting spot's truck would drive off towards the cell it waits for)."""
    tx, ty = spot
    dx, dy = tx - x, ty - y
    dist = math.hypot(dx, dy)
    if dist <= config.arrive_tol_m:
        return DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=True)
    ch, sh = math.cos(h), math.sin(h)
    ahead = ch * dx + sh * dy >= 0.0
    v = min(0.5 * config.nominal_speed_mps, math.sqrt(2.0 * config.approach_decel_mps2 * dist))
    lock = math.tan(geometry.max_steer_rad) / geometry.wheelbase_m  # the sharpest curvature it can drive
    # the arc's curvature is 2 * (the spot's offset to the left) / dist²
    if clear_lock and 2.0 * abs(ch * dy - sh * dx) > APPROACH_LOCK_SHARE * lock * dist * dist:
        v = max(v, config.min_speed_mps)
        return DriveCommand(truck=truck, speed_mps=-v if ahead else v, steer_rad=0.0, enable=True)
    steer, alpha = pursuit_steer(x, y, h, tx, ty, not ahead, geometry)
    v = max(v, config.min_speed_mps) * max(config.misalign_speed_floor, abs(math.cos(alpha)))
    return DriveCommand(truck=truck, speed_mps=v if ahead else -v, steer_rad=steer, enable=True)


def make_way(truck: int, x: float, y: float, h: float, peers: Sequence[PeerEstimate], config: FollowerConfig,
             gap_m: float) -> DriveCommand | None:
    """A waiting truck closer than ``gap_m`` to a peer that is trying to move drives straight away from it
    (forward or in reverse, whichever opens the gap), slowly; None when no peer needs the room.

    Waiting trucks stand where their last move ended; at a crowded junction that can be in the way of a
    peer's next move, which the peer's safety layer then vetoes for good (the waiting truck never moves,
    so nothing opens the gap). The environment has no such deadlock — a junction holds any number of
    trucks — so the waiting truck, which loses nothing by moving a little, makes way. A peer that is
    itself waiting is not made way for, so two waiting trucks do not push each other about.
    """
    for p in peers:
        s = p.state
        if p.stale or s.truck == truck or s.action == WAIT:
            continue
        dx, dy = x - p.x_m, y - p.y_m
        d = math.hypot(dx, dy)
        if d >= gap_m or d == 0.0:
            continue
        gain = (math.cos(h) * dx + math.sin(h) * dy) / d  # > 0: driving forward opens the gap
        if abs(gain) < 0.3:  # sideways to it: a car cannot back off that way
            return DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=True)
        v = max(0.5 * config.nominal_speed_mps, config.min_speed_mps)
        return DriveCommand(truck=truck, speed_mps=math.copysign(v, gain), steer_rad=0.0, enable=True)
    return None
