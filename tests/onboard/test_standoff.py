"""Backing out of a standoff: the escape arc opens the gap, stays on the road, or is not taken; and the way
back onto the road from off the map."""

from __future__ import annotations

import math

from onboard.contract.messages import DriveCommand, TruckState
from onboard.contract.site import load_site
from onboard.control.pursuit import FollowerConfig, TruckGeometry, arc_offset
from onboard.control.safety import OwnState, SafetyLayer
from onboard.control.standoff import close_peers, escape_command, road_return_command
from onboard.estimation.filters import PeerEstimate, PeerTracker
from onboard.estimation.mapmatch import OFF_MAP, MapMatcher

SITE = load_site("default")
NODE = SITE.node_index
ME, PEER, NOW = 0, 1, 50.0


def peer_at(x: float, y: float, speed: float = 0.0, heading: float = 0.0) -> PeerEstimate:
    tracker = PeerTracker(ME)
    tracker.on_state(TruckState(PEER, x, y, heading, speed, NODE["J1"], False, False, 0, 1), NOW)
    est = tracker.estimate(PEER, NOW)
    assert est is not None
    return est


def own_at(x: float, y: float, heading: float) -> OwnState:
    return OwnState(x, y, heading, 0.02, 0.05, NODE["J1"], NODE["J1"], NODE["D"])


def escape(own: OwnState, peer: PeerEstimate, max_off_road_m: float = 0.7):
    layer = SafetyLayer(SITE, ME)
    return escape_command(ME, own, [peer], layer, MapMatcher(SITE), FollowerConfig(), TruckGeometry(), max_off_road_m)


def test_the_in_the_loop_standoff_backs_out_along_an_arc_that_opens_the_gap() -> None:
    own = own_at(2.366, -0.093, -1.693)  # the stalled demo run at J1: facing south, the peer 0.617 m west
    peer = peer_at(1.756, -0.183)
    cmd = escape(own, peer)
    assert cmd is not None and cmd.enable and cmd.speed_mps != 0.0
    assert SafetyLayer(SITE, ME).opens_gap(own, peer, cmd)
    dx, dy = arc_offset(own.heading_rad, math.tan(cmd.steer_rad) / TruckGeometry().wheelbase_m,
                        math.copysign(0.2, cmd.speed_mps))
    before = math.hypot(own.x_m - peer.x_m, own.y_m - peer.y_m)
    assert math.hypot(own.x_m + dx - peer.x_m, own.y_m + dy - peer.y_m) > before + 0.05
    assert abs(cmd.speed_mps) <= 0.25 * FollowerConfig().nominal_speed_mps + 1e-9  # slowly


def test_no_arc_leaves_the_road() -> None:
    # just past P, the end of the road, facing along it with the peer right in front: only reversing
    # opens the gap, and it ends 0.4 m past P
    own = own_at(-0.2, 0.0, 0.0)
    peer = peer_at(0.35, 0.0)
    back = escape(own, peer, max_off_road_m=0.7)
    assert back is not None and back.speed_mps < 0.0
    assert escape(own, peer, max_off_road_m=0.3) is None  # that is off the road: no escape at all


def test_a_peer_driving_after_us_leaves_no_escape() -> None:
    own = own_at(2.0, 0.0, 0.0)
    still = escape(own, peer_at(1.5, 0.0))
    assert still is not None and still.speed_mps > 0.0  # forward, away from it
    # it comes on at 1 m/s, faster than we back out at 0.125 m/s: every arc ends closer to it
    assert escape(own, peer_at(1.5, 0.0, speed=1.0, heading=0.0)) is None


def test_close_peers_are_the_fresh_ones_within_reach() -> None:
    own = own_at(2.0, 0.0, 0.0)
    near, far = peer_at(2.5, 0.0), peer_at(3.5, 0.0)
    assert close_peers(own, [near, far], ME, 0.8) == [near]
    assert close_peers(own, [near], PEER, 0.8) == []  # ourselves, as a peer, never count


def test_off_the_map_the_way_back_is_the_slow_arc_that_ends_nearest_the_road() -> None:
    """Seen in lockstep: a truck 0.85 m off the line stood for good, its move's pure pursuit heading on
    along the line (no nearer, so vetoed). The way back is chosen among the slow arcs, and it comes nearer."""
    matcher = MapMatcher(SITE, off_map_m=0.8)
    layer = SafetyLayer(SITE, ME, road=lambda x, y: matcher.locate(x, y).distance_m)
    x, y = SITE.graph.cell_xy[NODE["D"]] * SITE.scale_m
    own = OwnState(float(x) + 0.3, float(y) + 0.85, 0.0, 0.02, 0.05, OFF_MAP, NODE["D"], NODE["J1"])
    back = road_return_command(ME, own, layer, FollowerConfig(), TruckGeometry())
    assert back is not None and back.enable and back.steer_rad < 0.0  # bending south, towards D-J1
    assert abs(back.speed_mps) <= 0.25 * FollowerConfig().nominal_speed_mps + 1e-9  # slowly
    gains = [layer.road_gain(own, c) for c in (back, DriveCommand(ME, back.speed_mps, 0.0, True))]
    assert gains[0] > 0.03 and gains[0] > gains[1]  # nearer (4.5 cm over the 0.2 m arc), and than straight on
    assert road_return_command(ME, own, SafetyLayer(SITE, ME), FollowerConfig(), TruckGeometry()) is None  # no road
