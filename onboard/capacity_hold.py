"""The environment's capacity rule, made physical: when a move into a one-truck cell must wait, and where.

The environment (``trainer/env/vector.py``, step 3) blocks a move whose target would hold more
trucks than its capacity, judged *after* all moves — so a truck may move into the excavator in the
same step as the truck there moves out, even towards it. Real trucks would meet nose to nose in
between, and each one's safety layer would then veto the other for good. So the runtime holds
(waits) a move into a cell that holds one truck while a peer is in it — unless that peer is leaving
it away from us, which we may follow — or while a peer with a lower id is entering it too (the
single-lane tie-break of :mod:`onboard.safety`). The policy decides again next step, as after any
blocked move.

A truck that waits at a junction for such a cell stands a little further back from it
(:func:`hold_spot`): the occupant leaves past the junction, often swinging its nose across the
spot the waiting truck arrived on (it backed in from there).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from onboard.control import FollowerConfig, PathFollower, cell_centre_m
from onboard.estimation import PeerEstimate
from onboard.messages import DriveCommand
from onboard.site import Site

HOLD_BACK_UNITS = 0.25  # how much further from the one-truck cell a waiting truck stands, in map units


def peer_target(site: Site, cell: int, action: int) -> int:
    """The cell a peer's broadcast ``(cell, action)`` leads to (its own cell for a wait or a missing exit)."""
    nbr = site.graph.neighbors
    to = int(nbr[cell, action - 1]) if 1 <= action <= nbr.shape[1] else -1
    return cell if to < 0 else to


def _away(site: Site, target: int, p_to: int, cell: int) -> bool:
    """Whether a peer leaving ``target`` for ``p_to`` moves away from a truck coming from ``cell``."""
    xy = site.graph.cell_xy
    return float(np.dot(xy[p_to] - xy[target], xy[target] - xy[cell])) > 0.0


def held(site: Site, truck: int, cell: int, target: int, peers: Sequence[PeerEstimate]) -> bool:
    """Whether truck ``truck``'s move ``cell -> target`` must wait for a one-truck cell to clear."""
    cap = site.graph.capacity
    if target == cell or cap[target] != 1:
        return False
    n_cells = site.graph.n_cells
    for p in peers:
        s = p.state
        if p.stale or not 0 <= s.cell < n_cells:
            continue
        p_to = peer_target(site, s.cell, s.action)
        if s.cell == target:
            leaving_ahead = p_to not in (target, cell) and _away(site, target, p_to, cell)
            if not leaving_ahead:  # it stays, or comes our way: wait until it is out
                return True
        elif p_to == target and s.truck < truck:
            return True
    return False


def hold_spot(site: Site, follower: PathFollower, cell: int, target: int) -> tuple[float, float, float] | None:
    """Where to wait at junction ``cell`` for ``target``: ``(tx, ty, r)`` — at least ``r`` from ``target``'s
    centre ``(tx, ty)``, ``HOLD_BACK_UNITS`` further than this move's keep-right spot. None off a junction."""
    if site.graph.capacity[cell] <= 1:
        return None
    (ax, ay), _ = follower.segment_endpoints(cell, target)
    tx, ty = cell_centre_m(site, target)
    return tx, ty, math.hypot(ax - tx, ay - ty) + HOLD_BACK_UNITS * site.scale_m


def creep(truck: int, x: float, y: float, h: float, spot: tuple[float, float, float],
          config: FollowerConfig) -> DriveCommand:
    """Straight forward or back along the heading, slowly, until ``spot``'s distance from its centre."""
    tx, ty, r = spot
    dx, dy = x - tx, y - ty
    dist = math.hypot(dx, dy)
    short = r - dist
    if short <= config.stop_tol_m or dist == 0.0:
        return DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=True)
    gain = (math.cos(h) * dx + math.sin(h) * dy) / dist  # how much driving forward opens the distance
    if abs(gain) < 0.3:  # sideways to it: a car cannot back off that way
        return DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=True)
    v = min(0.5 * config.nominal_speed_mps, math.sqrt(2.0 * config.approach_decel_mps2 * short / abs(gain)))
    return DriveCommand(truck=truck, speed_mps=math.copysign(max(v, config.min_speed_mps), gain), steer_rad=0.0,
                        enable=True)
