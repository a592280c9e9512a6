"""The runtime's control logic closed around the simulated firmware and world, in one process.

Real pieces throughout: the exported ONNX actor, CAN links on python-can's in-process ``virtual``
bus (DBC frames, CRC, counters), the firmware and the world of :mod:`firmware_sim`; only the clock
is simulated (every call takes ``now``), so seconds of driving take a fraction of that.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.firmware import TruckFirmware
from firmware_sim.world import World
from onboard.contract.actions import WAIT
from onboard.contract.messages import DriveCommand, FirmwareStatus, PositionFix, TruckState
from onboard.contract.site import load_site
from onboard.control.drive_profile import DriveProfile
from onboard.decider.capacity_hold import held
from onboard.decider.policy import OnnxActor
from onboard.decider.task_belief import TaskBelief
from onboard.links.base import Link, Role
from onboard.links.can_link import CanLink
from onboard.runtime.truck import TruckRuntime
from trainer.env.vector import VectorEnv

SITE = load_site("default")
NODE = SITE.node_index
G = SITE.graph


def _pump(link: Link, first_wait: float = 0.05) -> list:
    """Everything that has arrived on ``link``, waiting a little for the first (the reader is a thread)."""
    out, msg = [], link.recv(first_wait)
    while msg is not None:
        out.append(msg)
        msg = link.recv(0.0)
    return out


def test_one_truck_closed_loop_over_can_virtual(greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle = greedy_bundle[0]
    profile = DriveProfile(SITE, speedup=8.0)
    channel = f"closed-loop-{uuid.uuid4().hex[:8]}"
    fw_link = CanLink.open("virtual", channel, truck=0, role=Role.FIRMWARE)
    rt_link = CanLink.open("virtual", channel, truck=0, role=Role.RUNTIME)
    try:
        world = World(SITE, profile)
        fw = TruckFirmware(0, scale_m=SITE.scale_m, speedup=profile.speedup, seed=5)
        core = TruckRuntime(SITE, 0, OnnxActor(bundle / "truck_0.onnx"), profile, expected_peers=())
        t, dt = 1000.0, 0.02
        moved_before_arm = None
        while t < 1000.0 + 40.0 and core.task.delivered < 2:
            t += dt
            for msg in _pump(fw_link, first_wait=0.05 if t > 1000.03 else 0.0):
                fw.on_message(msg, t)
            if moved_before_arm is None and fw.armed:
                moved_before_arm = world.trucks[0].odometer_m
            world.step([fw.applied(t), DriveCommand(1, 0.0, 0.0, False)], dt)
            fw_link.send(fw.status(world.trucks[0].state))
            if round((t - 1000.0) / dt) % 5 == 0:
                fix = fw.fix(world.trucks[0].state)
                if fix is not None:
                    fw_link.send(fix)
            for msg in _pump(rt_link):
                core.on_message(msg, t)
            result = core.tick(t)
            for msg in (result.arm, result.drive):
                if msg is not None:
                    rt_link.send(msg)
        assert moved_before_arm == 0.0  # controls were off until the runtime armed the firmware
        assert core.task.delivered == 2 and world.delivered == 2  # belief and ground truth agree
        assert world.trucks[0].loaded == core.task.loaded
        assert core.decider.decisions >= 20 and fw.watchdog_trips == 0
        assert rt_link.stats.rejected_total == 0 and fw_link.stats.rejected_total == 0
    finally:
        fw_link.close()
        rt_link.close()


def test_task_belief_follows_the_environments_service_rule() -> None:
    """Drive the environment with a scripted action sequence; the belief, fed the cells it stands in, must agree."""
    env = VectorEnv(site=SITE)
    env.reset()
    belief = TaskBelief()
    # truck 1: Q -> L, then wait there until loaded, then L -> J2 -> lane ... ; truck 0 waits at P
    to_l = 1 + [int(c) for c in G.neighbors[NODE["Q"]]].index(NODE["L"])
    to_j2 = 1 + [int(c) for c in G.neighbors[NODE["L"]]].index(NODE["J2"])
    script = [to_l, WAIT, WAIT, WAIT, to_j2]
    for a in script:
        cell = int(env.state.cell[1, 0])
        belief.on_decision(SITE, cell, at_node=True)
        assert belief.in_service == bool(env.state.timer[1, 0] > 0) and belief.loaded == bool(env.state.loaded[1, 0])
        env.step(np.array([[WAIT], [a]]))
    assert belief.loaded and int(env.state.cell[1, 0]) == NODE["J2"]


def test_a_service_ends_with_nothing_done_when_a_decision_finds_the_truck_no_longer_at_the_node() -> None:
    """The world aborts a service when the truck leaves before its time, and so does the belief. Seen in the
    loop under stalls: a truck's estimate said "at the fill" when it was not (its firmware had driven on
    through a stall of its computer); the runtimes then reported 8 loads where the world had dumped 7."""
    ex = NODE["L"]
    belief = TaskBelief()
    belief.on_decision(SITE, ex, at_node=True)
    assert belief.in_service
    belief.on_decision(SITE, ex, at_node=False)  # not there after all
    assert not belief.in_service and not belief.loaded and belief.aborted == 1
    events = [belief.on_decision(SITE, ex, at_node=True) for _ in range(SITE.task.load_steps + 1)]
    assert events[-1] == "loaded" and belief.loaded and belief.aborted == 1  # back at it: loaded in full


def test_a_truck_in_service_a_little_beyond_the_start_radius_is_still_served() -> None:
    """A service starts within 0.3 units of the node and goes on within 0.4 (the world's service radius):
    estimate noise at the edge does not abort it."""
    from onboard.decider.decider import AT_NODE_UNITS, STILL_AT_NODE_UNITS

    ex = NODE["L"]
    core = TruckRuntime(SITE, 0, _Always(WAIT), DriveProfile(SITE), expected_peers=())
    t = _operating_at(core, ex, 0.0, 5.0)
    x, y = (float(v) for v in G.cell_xy[ex] * SITE.scale_m)
    core.task = TaskBelief(service_left=SITE.task.load_steps)
    r = 0.5 * (AT_NODE_UNITS + STILL_AT_NODE_UNITS) * SITE.scale_m
    core.controller.pose.reset(t, x + r, y, 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.05)
    core.force_decision()
    assert core.tick(t + 0.02).decided
    assert core.task.in_service and core.task.aborted == 0
    core.controller.pose.reset(t + 0.02, x + 1.2 * STILL_AT_NODE_UNITS * SITE.scale_m, y, 0.0, sigma_xy_m=0.02,
                    sigma_heading_rad=0.05)
    core.force_decision()
    assert core.tick(t + 0.04).decided
    assert not core.task.in_service and core.task.aborted == 1 and not core.task.loaded


def test_keep_right_puts_two_trucks_in_one_junction_side_by_side() -> None:
    profile = DriveProfile(SITE)
    f0, f1 = profile.make_follower(0), profile.make_follower(1)
    lane = G.edge_cells[2]  # J1 ==5== J2
    # the environment's swap through J1: truck 0 arrives from the lane, truck 1 waits there having come from D
    _, end0 = f0.segment_endpoints(lane[1], NODE["J1"])
    _, end1 = f1.segment_endpoints(NODE["D"], NODE["J1"])
    gap = math.dist(end0, end1)
    assert gap == pytest.approx(2 * profile.keep_right_m)
    assert gap > 0.6 + 0.2  # the safety layer's minimum separation, with room for estimate noise
    # a one-truck cell is driven on the line
    assert f0.segment_endpoints(NODE["J2"], NODE["L"])[1] == tuple(G.cell_xy[NODE["L"]] * SITE.scale_m)


def _core_with_peer(peer_cell: int, peer_action: int, me: int = 1) -> tuple[TruckRuntime, list]:
    core = TruckRuntime(SITE, me, _Waits(), DriveProfile(SITE))
    other = 1 - me
    core.controller.peers.on_state(TruckState(other, 0.0, 0.0, 0.0, 0.0, peer_cell, False, False, 0, peer_action), 10.0)
    return core, core.controller.peers.estimates(10.0)


def test_a_move_into_a_one_truck_cell_waits_while_it_is_occupied() -> None:
    j2, lane4, q = NODE["J2"], G.edge_cells[2][4], NODE["Q"]
    to = lambda a, b: 1 + [int(c) for c in G.neighbors[a]].index(b)  # noqa: E731
    core, peers = _core_with_peer(NODE["L"], WAIT)  # the peer is being loaded
    assert held(SITE, core.truck, j2, NODE["L"], peers)
    core, peers = _core_with_peer(NODE["L"], to(NODE["L"], j2))  # it leaves towards us: still wait
    assert held(SITE, core.truck, j2, NODE["L"], peers)
    core, peers = _core_with_peer(NODE["L"], to(NODE["L"], q))  # it leaves the other way: follow it in
    assert not held(SITE, core.truck, j2, NODE["L"], peers)
    core, peers = _core_with_peer(j2, to(j2, lane4))  # it is at the junction: the excavator is free
    assert not held(SITE, core.truck, j2, NODE["L"], peers)
    core, peers = _core_with_peer(NODE["Q"], to(q, NODE["L"]), me=1)  # both entering: the lower id goes first
    assert held(SITE, core.truck, j2, NODE["L"], peers)
    core, peers = _core_with_peer(NODE["Q"], to(q, NODE["L"]), me=0)
    assert not held(SITE, core.truck, j2, NODE["L"], peers)


class _Waits:
    def act(self, obs: np.ndarray) -> int:
        return WAIT


def test_an_estop_stops_the_runtime_and_it_says_why() -> None:
    from onboard.contract.messages import EStop, PositionFix

    core = TruckRuntime(SITE, 0, _Waits(), DriveProfile(SITE), expected_peers=())
    t = 5.0
    for _ in range(30):
        t += 0.02
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, 0.0, 0.0, 0.03), t)
        r = core.tick(t)
    assert not r.decision.vetoed
    assert core.on_message(EStop(source=9, engaged=True), t) is True  # the caller may relay it
    r = core.tick(t + 0.02)
    assert r.drive.enable is False and [v.value for v in r.decision.reasons] == ["estop"]


class _Always:
    def __init__(self, action: int) -> None:
        self.action = action

    def act(self, obs: np.ndarray) -> int:
        return self.action


def _operating_at(core: TruckRuntime, cell: int, heading: float, t: float) -> float:
    """Bring ``core`` up standing at ``cell``'s centre (armed, fixed, its peer heard); returns the time."""
    x, y = G.cell_xy[cell] * SITE.scale_m
    core.controller.start(t)  # (at its start node) then placed where the test wants it
    core.controller.pose.reset(t, float(x), float(y), heading, sigma_xy_m=0.02, sigma_heading_rad=0.05)
    core.controller.matcher.reset(cell)
    core.controller.cell = core.controller.move_from = core.controller.move_to = cell
    for _ in range(10):
        t += 0.02
        core.on_message(FirmwareStatus(core.truck, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(core.truck, float(x), float(y), 0.02), t)
        core.tick(t)
    return t


def test_a_move_under_way_into_a_one_truck_cell_becomes_a_wait_when_a_peer_gets_there_first() -> None:
    """Truck 0 sets off from J2 for the excavator while truck 1 is still on its way there from Q (it has the
    right of way by id, so it goes); when truck 1's broadcast then shows it at the excavator, coming out
    towards J2, truck 0 stops short of it and waits at its waiting spot instead of meeting it nose to nose."""
    j2, ex, q = NODE["J2"], NODE["L"], NODE["Q"]
    to = lambda a, b: 1 + [int(c) for c in G.neighbors[a]].index(b)  # noqa: E731
    core = TruckRuntime(SITE, 0, _Always(to(j2, ex)), DriveProfile(SITE))
    qx, qy = G.cell_xy[q] * SITE.scale_m
    peer = TruckState(1, float(qx), float(qy), math.pi, 0.3, q, True, False, 0, to(q, ex))
    core.controller.peers.on_state(peer, 5.0)
    t = _operating_at(core, j2, 0.0, 5.0)
    core.controller.peers.on_state(peer, t)
    core.force_decision()
    core.tick(t)
    ctl = core.controller
    assert (ctl.move_from, ctl.move_to) == (j2, ex) and core.counts()["holds"] == 0  # entering is free: it goes
    ex_x, ex_y = G.cell_xy[ex] * SITE.scale_m
    ctl.peers.on_state(TruckState(1, float(ex_x), float(ex_y), math.pi, 0.0, ex, True, False, 0, to(ex, j2)), t)
    r = core.tick(t + 0.02)
    assert core.controller.aborted_moves == 1 and core.counts()["holds"] == 1
    assert (core.controller.move_from, core.controller.move_to, core.controller.action) == (j2, j2, WAIT)
    assert r.decision.command.speed_mps <= 0.0  # not on towards the excavator: standing, or backing to its spot
    assert held(SITE, 0, j2, ex, core.controller.peers.estimates(t + 0.02))  # the decision it will take again agrees


def test_a_waiting_truck_drives_to_its_waiting_spot_and_stays_on_the_road() -> None:
    from onboard.control.pursuit import BicycleState, simulate_step
    from onboard.decider.capacity_hold import approach, hold_spot

    profile = DriveProfile(SITE)
    f = profile.make_follower(0)
    j2, ex = NODE["J2"], NODE["L"]
    spot = hold_spot(SITE, f, j2, ex)
    assert spot is not None
    (ax, ay), (bx, by) = f.segment_endpoints(j2, ex)
    # on the move's own lane (keep right), a little further from the excavator than its start
    assert math.dist(spot, (bx, by)) > math.dist((ax, ay), (bx, by))
    assert hold_spot(SITE, f, ex, j2) is None  # a one-truck cell has no room to wait aside: stay put
    # from the other side of the junction, facing away (it backed out of the excavator along the far lane)
    jx, jy = G.cell_xy[j2] * SITE.scale_m
    s = BicycleState(float(jx) - 0.25, float(jy) + 0.5, -1.1)
    matcher_dist = []
    from onboard.estimation.mapmatch import MapMatcher

    m = MapMatcher(SITE)
    for _ in range(1500):  # 30 s at 50 Hz
        cmd = approach(0, s.x_m, s.y_m, s.heading_rad, spot, f.config, f.geometry)
        s = simulate_step(s, cmd, 0.02, f.geometry)
        matcher_dist.append(m.locate(s.x_m, s.y_m).distance_m)
    assert math.dist((s.x_m, s.y_m), spot) <= f.config.arrive_tol_m + 0.02
    assert abs(s.speed_mps) < 0.02
    assert max(matcher_dist) < 0.8 * SITE.scale_m  # never off the map on the way


def test_a_waiting_truck_makes_way_for_a_peer_that_wants_to_move_and_only_then() -> None:
    from onboard.decider.capacity_hold import make_way
    from onboard.estimation.filters import PeerTracker

    f = DriveProfile(SITE).make_follower(0)
    tracker = PeerTracker(0)

    def peer_at(x: float, y: float, action: int) -> list:
        tracker.on_state(TruckState(1, x, y, 0.0, 0.0, NODE["J1"], False, False, 0, action), 1.0)
        return tracker.estimates(1.0)

    # we wait at (2, 0.4) facing east; a peer 0.6 m south-west of us wants to move: drive on, away from it
    cmd = make_way(0, 2.0, 0.4, 0.0, peer_at(1.6, -0.05, 1), f.config, 0.8)
    assert cmd is not None and cmd.enable and cmd.speed_mps > 0.0 and cmd.steer_rad == 0.0
    # facing west it backs off instead
    cmd = make_way(0, 2.0, 0.4, math.pi, peer_at(1.6, -0.05, 1), f.config, 0.8)
    assert cmd is not None and cmd.speed_mps < 0.0
    # sideways to it a car cannot open the gap: it stands (still a command, so nothing else moves it)
    cmd = make_way(0, 2.0, 0.4, -math.pi / 2 + 0.1, peer_at(1.4, 0.4, 1), f.config, 0.8)  # facing south, peer west
    assert cmd is not None and cmd.speed_mps == 0.0
    assert make_way(0, 2.0, 0.4, 0.0, peer_at(1.6, -0.05, WAIT), f.config, 0.8) is None  # it waits too
    assert make_way(0, 2.0, 0.4, 0.0, peer_at(1.0, -0.05, 1), f.config, 0.8) is None  # far enough already



@pytest.mark.parametrize("lossy", [False, True], ids=["every-state", "states-lost"])
def test_a_move_vetoed_for_minimum_separation_backs_out_of_the_standoff_after_a_step(lossy: bool) -> None:
    """Truck 0 at J1 sets off down the road to J3; a peer stands 0.45 m ahead on it, itself on a move.
    For one decision step the safety layer brakes truck 0; then it backs out — slowly, in reverse, on
    an arc the layer lets through. ``lossy``: three of every six of the peer's states are lost, so it is stale
    for a tick or more every 0.6 s (a 0.4 s silence, past the 0.3 s the layer allows a close peer), as under 30 %
    loss: the standoff still ends within two steps (at the RC truck's 2 s step it used to begin anew each time)."""
    j1 = NODE["J1"]
    j13 = next(c for c in range(G.n_cells) if G.cell_name(SITE, c) == "J1-J3@1")  # first cell towards J3
    to = lambda a, b: 1 + [int(c) for c in G.neighbors[a]].index(b)  # noqa: E731
    core = TruckRuntime(SITE, 0, _Always(to(j1, j13)), DriveProfile(SITE))
    x, y = (float(v) for v in G.cell_xy[j1] * SITE.scale_m)
    (ex, ey) = (float(v) for v in G.cell_xy[j13] * SITE.scale_m)
    h = math.atan2(ey - y, ex - x)
    peer = TruckState(1, x + 0.45 * math.cos(h), y + 0.45 * math.sin(h), h, 0.0, j1, False, False, 0, to(j1, j13))
    qx, qy = (float(v) for v in G.cell_xy[NODE["Q"]] * SITE.scale_m)
    core.controller.peers.on_state(replace(peer, x_m=qx, y_m=qy, cell=NODE["Q"]), 5.0)  # far away while it comes up
    t = _operating_at(core, j1, h, 5.0)
    core.force_decision()
    steps = int(core.step_s / 0.02)
    vetoed, backing, stale = 0, [], 0
    for i in range(2 * steps):
        t += 0.02
        if i % 5 == 0 and not (lossy and (i // 5) % 6 in (1, 2, 3)):
            core.controller.peers.on_state(peer, t)
        gap = 0.45 - 0.02 * sum(backing)  # where it would be had it backed out at the commanded speed
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, x - (gap - 0.45) * math.cos(h), y - (gap - 0.45) * math.sin(h), 0.02), t)
        r = core.tick(t)
        if r.decision.vetoed and lossy:
            assert set(r.decision.reasons) <= {"min_separation", "peer_stale"}, r.decision.reasons
            stale += "peer_stale" in r.decision.reasons
            vetoed += not backing
        elif r.decision.vetoed:
            assert not backing and r.decision.reasons == ("min_separation",)
            vetoed += 1
        elif core.counts()["behaviour_ticks"]["standoff-escape"] and r.drive.speed_mps != 0.0:
            assert r.drive.enable and r.drive.speed_mps < 0.0  # reverse: away from the peer ahead
            assert abs(r.drive.speed_mps) <= 0.25 * core.controller.follower.config.nominal_speed_mps + 1e-9
            backing.append(r.drive.speed_mps)
    assert vetoed >= steps - 1 and backing and core.counts()["standoff_escapes"] >= 1
    assert (stale > 10) == lossy  # the lost states did make the peer stale, again and again


@pytest.mark.parametrize("junction, mover, waiter", [
    ("J2", (7.05, -0.03, -1.21), (7.24, 0.61, 1.63)),
    ("J1", (2.09, -0.03, -1.17), (2.35, 0.6, 1.53)),
])
def test_a_truck_making_way_from_the_start_of_a_peers_lane_swings_off_it_and_the_peer_goes_on(
        junction: str, mover: tuple[float, float, float], waiter: tuple[float, float, float]) -> None:
    """Seen in the loop under stalls, at both junctions, from these poses: truck 0, loaded, at the junction
    facing south, sent west (in reverse: the way is more than 90° off its nose, and its lane starts on the
    north side); truck 1, also loaded and wanting west, waits (truck 0 goes first) and makes way — straight
    along its heading, north, until the road ends, 0.6 m out, beside the start of truck 0's lane. Truck 0's
    move was vetoed, backed out, came back, for good. Now truck 1 swings off truck 0's path on an arc, and
    truck 0 goes. Both runtimes in one process, each with its own filters, exchanging their broadcasts."""
    from onboard.control.pursuit import BicycleState, simulate_step
    from onboard.estimation.mapmatch import MapMatcher

    j = NODE[junction]
    west = min((int(c) for c in G.neighbors[j] if c >= 0), key=lambda c: G.cell_xy[c][0])
    to = 1 + [int(c) for c in G.neighbors[j]].index(west)
    profile = DriveProfile(SITE, speedup=6.0)
    cores = [TruckRuntime(SITE, k, _Always(to), profile) for k in (0, 1)]
    sims = [BicycleState(*mover), BicycleState(*waiter)]
    matcher = MapMatcher(SITE)
    t = 5.0
    for core, s in zip(cores, sims, strict=True):
        core.controller.start(t)
        core.controller.pose.reset(t, s.x_m, s.y_m, s.heading_rad, sigma_xy_m=0.02, sigma_heading_rad=0.05)
        core.controller.matcher.reset(j)
        core.controller.cell = core.controller.move_from = core.controller.move_to = j
        core.task = TaskBelief(loaded=True)
    left, closest = None, math.inf
    for i in range(int(40 * cores[0].step_s / 0.02)):  # 40 decision steps (J1: truck 0 backs out a few times first)
        t += 0.02
        results = []
        for k, (core, s) in enumerate(zip(cores, sims, strict=True)):
            core.on_message(FirmwareStatus(k, True, False, s.speed_mps, s.yaw_rate_rps, 7.4), t)
            if i % 5 == k:
                core.on_message(PositionFix(k, s.x_m, s.y_m, 0.02), t)
            results.append(core.tick(t))
        for k, r in enumerate(results):
            if r.state is not None:
                cores[1 - k].controller.peers.on_state(r.state, t + 0.02)
            sims[k] = simulate_step(sims[k], r.drive, 0.02, cores[k].controller.follower.geometry)
        closest = min(closest, math.hypot(sims[0].x_m - sims[1].x_m, sims[0].y_m - sims[1].y_m))
        assert matcher.locate(sims[1].x_m, sims[1].y_m).distance_m < 0.8 * SITE.scale_m  # the waiter stays on the road
        if cores[0].controller.cell == west:
            left = i
            break
    assert left is not None, (sims, [c.counts() for c in cores])
    assert cores[1].counts()["made_way_off_path_ticks"] > 0
    assert closest > 0.5  # never nearer than the separation less the estimate margins


def test_a_truck_off_the_map_drives_slowly_back_onto_the_road() -> None:
    """Seen in lockstep: a truck that had swung 0.85 m off the line stood there for good — every move
    vetoed off the map, and a waiting truck's command is to stand. Now it drives the slow arc that ends
    nearest the road, each tick, judged by the safety layer, until it is well back on the road (half a map
    unit from the line, not just over the map's edge), and then decides again where it is."""
    from onboard.control.behaviours import RETURN_UNTIL_UNITS
    from onboard.control.pursuit import BicycleState, simulate_step

    d = NODE["D"]
    core = TruckRuntime(SITE, 0, _Always(WAIT), DriveProfile(SITE), expected_peers=())
    t = _operating_at(core, d, 0.0, 5.0)
    x, y = (float(v) for v in G.cell_xy[d] * SITE.scale_m)
    s = BicycleState(x + 0.3, y + 0.85, 0.0)  # 0.85 m north of D-J1, facing along it
    core.controller.pose.reset(t, s.x_m, s.y_m, s.heading_rad, sigma_xy_m=0.02, sigma_heading_rad=0.05)
    slow = 0.25 * core.controller.follower.config.nominal_speed_mps + 1e-9
    decisions, returning, back = core.decider.decisions, 0, False
    for _ in range(500):  # 10 s at 50 Hz
        t += 0.02
        core.on_message(FirmwareStatus(0, True, False, s.speed_mps, 0.0, 7.4), t)
        core.on_message(PositionFix(0, s.x_m, s.y_m, 0.02), t)
        before = core.counts()["behaviour_ticks"]["road-return"]
        r = core.tick(t)
        if core.counts()["behaviour_ticks"]["road-return"] == before:  # no longer driving back
            back = True
            break
        assert r.decision.reasons in ((), ("off_map",)), r.decision.reasons
        if core.controller.cell < 0:
            assert core.decider.decisions == decisions  # none off the map
        decisions = core.decider.decisions
        if not r.decision.vetoed:
            assert 0.0 < abs(r.drive.speed_mps) <= slow  # moving, slowly
            returning += 1
        s = simulate_step(s, r.drive, 0.02, core.controller.follower.geometry)
    assert back and core.controller.cell >= 0 and returning > 0, (s, core.counts()["behaviour_ticks"]["road-return"])
    on_road = core.controller.matcher.locate(s.x_m, s.y_m).distance_m
    assert on_road <= RETURN_UNTIL_UNITS * SITE.scale_m + 0.02  # well on it
    assert core.tick(t + 0.02).decided  # and at the next tick it decides again, from where it is now


@pytest.mark.parametrize("dx, dy, heading", [(0.35, 0.08, 2.24), (0.0, 0.36, 0.0), (-0.2, -0.3, 1.0)],
                         ids=["past-it-facing-away", "beside-it", "behind-below"])
def test_a_truck_waiting_to_be_served_off_the_service_node_drives_onto_it_and_is_served(
        dx: float, dy: float, heading: float) -> None:
    """Seen in the loop (under stalls, CAN): a loaded truck stood 0.35 m from the fill's centre, its policy
    waiting there to dump — but a service starts only within 0.3 units, so it never did, and its peer, held
    for the one-truck cell, waited behind it for good. A move may end 0.4 units off the line, and a move
    re-decided on the way out leaves the truck wherever it stopped. Now it drives onto the centre, and dumps."""
    from onboard.control.pursuit import BicycleState, simulate_step
    from onboard.decider.decider import AT_NODE_UNITS

    d = NODE["D"]
    core = TruckRuntime(SITE, 0, _Always(WAIT), DriveProfile(SITE), expected_peers=())
    t = _operating_at(core, d, 0.0, 5.0)
    core.task = TaskBelief(loaded=True)
    cx, cy = (float(v) for v in G.cell_xy[d] * SITE.scale_m)
    s = BicycleState(cx + dx, cy + dy, heading)
    core.controller.pose.reset(t, s.x_m, s.y_m, s.heading_rad, sigma_xy_m=0.02, sigma_heading_rad=0.05)
    events = []
    for _ in range(int(4 * core.step_s / 0.02)):  # four decision steps
        t += 0.02
        core.on_message(FirmwareStatus(0, True, False, s.speed_mps, s.yaw_rate_rps, 7.4), t)
        core.on_message(PositionFix(0, s.x_m, s.y_m, 0.02), t)
        serving = core.task.in_service  # a decision drives from the tick after it
        r = core.tick(t)
        assert not r.decision.vetoed, r.decision.reasons
        assert core.controller.cell == d  # it never leaves the fill's cell on the way
        events.append(r.event)
        if serving:
            assert r.drive.speed_mps == 0.0  # standing while it dumps
        s = simulate_step(s, r.drive, 0.02, core.controller.follower.geometry)
    assert "dumped" in events and core.task.delivered == 1 and not core.task.loaded, events
    assert core.counts()["behaviour_ticks"]["settle"] > 0
    assert math.hypot(s.x_m - cx, s.y_m - cy) <= AT_NODE_UNITS * SITE.scale_m


def test_the_state_broadcast_goes_out_at_once_when_the_speed_changes() -> None:
    """Peers extrapolate a truck's last broadcast. At 10 Hz alone, a truck that set off in reverse at full
    speed (36 m/s² at speed-up 6) had closed 0.3 m before its next broadcast showed it moving, and two such
    trucks came to 0.50 m in lockstep. Steady: every 5th tick; speeding up: every tick the speed has moved
    by a fifth of nominal since the last one said."""
    profile = DriveProfile(SITE, speedup=6.0)
    core = TruckRuntime(SITE, 0, _Always(WAIT), profile, expected_peers=())
    t = _operating_at(core, NODE["D"], 0.0, 5.0)

    def run(speeds: list[float]) -> list[bool]:
        nonlocal t
        sent = []
        for v in speeds:
            t += 0.02
            core.on_message(FirmwareStatus(0, True, False, v, 0.0, 7.4), t)
            sent.append(core.tick(t).state is not None)
        return sent

    run([0.0] * 5)
    steady = run([0.0] * 50)
    assert sum(steady) == 10 and core.controller.state_updates == 0  # 10 Hz
    ramp = run([0.72 * k for k in range(1, 5)])  # 0 -> 2.9 m/s in four ticks
    assert sum(ramp) >= 3 and core.controller.state_updates >= 2
    stop = run([0.72 * k for k in range(3, -1, -1)])  # and back to a stand
    assert sum(stop) >= 3
    run([0.0] * 10)  # the filter's speed settles
    early = core.controller.state_updates
    assert sum(run([0.0] * 40)) == 8 and core.controller.state_updates == early  # 10 Hz again


class _WantsIn:
    """Greedy: into the excavator; 30 % of its probability on another exit."""

    def __init__(self, into: int, other: int) -> None:
        self.into, self.other = into, other

    def act(self, obs: np.ndarray) -> int:
        return self.into

    def probs(self, obs: np.ndarray) -> np.ndarray:
        p = np.zeros(G.max_degree + 1, dtype=np.float32)
        p[self.into], p[self.other] = 0.7, 0.3
        return p


def test_a_move_held_on_an_unchanging_observation_is_a_standstill_and_a_draw_breaks_it() -> None:
    """Truck 1 stays in the excavator (being loaded, for good here): truck 0's every decision to go in is
    held; after five decisions on the same observation it draws from its actor's probabilities instead."""
    j2, ex = NODE["J2"], NODE["L"]
    to = lambda a, b: 1 + [int(c) for c in G.neighbors[a]].index(b)  # noqa: E731
    other = next(to(j2, c) for c in G.neighbors[j2] if c >= 0 and c != ex)
    core = TruckRuntime(SITE, 0, _WantsIn(to(j2, ex), other), DriveProfile(SITE))
    ex_x, ex_y = G.cell_xy[ex] * SITE.scale_m
    peer = TruckState(1, float(ex_x), float(ex_y), math.pi, 0.0, ex, False, True, 0, WAIT)
    core.controller.peers.on_state(peer, 5.0)
    t = _operating_at(core, j2, 0.0, 5.0)
    for _ in range(12):
        core.controller.peers.on_state(peer, t)
        core.force_decision()
        core.tick(t)
        t += core.step_s
        # it stays put
        core.controller.pose.reset(t, float(G.cell_xy[j2, 0]), float(G.cell_xy[j2, 1]), 0.0, sigma_xy_m=0.02)
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        if core.controller.move_to not in (j2, ex):
            break
    assert core.counts()["holds"] >= 5 and core.decider.standstill.draws >= 1
    assert core.controller.move_to not in (j2, ex)  # drawn: the other exit, taken


def test_a_command_the_safety_layer_slows_goes_out_several_times_and_only_then() -> None:
    """One lost frame must not leave the drive on its last, faster command: the tick the safety layer brakes a
    moving truck sends its command SLOWED_COPIES times; driving on, and braking on, it sends one."""
    from onboard.contract.messages import EStop
    from onboard.control.controller import SLOWED_COPIES

    j2, ex = NODE["J2"], NODE["L"]
    to = 1 + [int(c) for c in G.neighbors[j2]].index(ex)
    core = TruckRuntime(SITE, 0, _Always(to), DriveProfile(SITE), expected_peers=())
    t = _operating_at(core, j2, 0.0, 5.0)
    x, y = (float(v) for v in G.cell_xy[j2] * SITE.scale_m)
    core.force_decision()
    copies = []
    for _ in range(10):
        t += 0.02
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, x, y, 0.02), t)
        r = core.tick(t)
        copies.append(r.drive_copies)
    assert r.drive.enable and r.drive.speed_mps > 0.0 and set(copies) == {1}, (r.drive, copies)
    core.on_message(EStop(source=9, engaged=True), t)
    braked, braking = core.tick(t + 0.02), core.tick(t + 0.04)
    assert not braked.drive.enable and braked.drive_copies == SLOWED_COPIES
    assert not braking.drive.enable and braking.drive_copies == 1
