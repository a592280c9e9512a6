"""Path following and the bicycle plant, down to a closed loop around the default site."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest

from onboard.contract.actions import WAIT
from onboard.contract.messages import DriveCommand, PositionFix
from onboard.contract.site import load_site
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import (
    BicycleState,
    FollowerConfig,
    PathFollower,
    TruckGeometry,
    cell_centre_m,
    simulate_step,
)
from onboard.errors import CoophaulError
from onboard.estimation.filters import PoseFilter
from onboard.estimation.mapmatch import MapMatcher

DEFAULT = load_site("default")
G = DEFAULT.graph
DT = 0.02


def cell(name: str) -> int:
    return DEFAULT.node_index[name]


def action_to(frm: int, to: int) -> int:
    return 1 + [int(n) for n in G.neighbors[frm]].index(to)


# --------------------------------------------------------------------------- follower


def test_action_resolution_matches_the_action_set() -> None:
    f = PathFollower(DEFAULT, truck=0)
    j1 = cell("J1")
    assert f.target_of(j1, WAIT) == j1
    for k, nb in enumerate(G.neighbors[j1]):
        assert f.target_of(j1, k + 1) == (j1 if nb < 0 else int(nb))
    p = cell("P")  # one exit: the others are waits
    assert f.target_of(p, 1) == cell("D")
    assert f.target_of(p, 2) == p
    with pytest.raises(ValueError, match="action"):
        f.target_of(p, G.max_degree + 1)
    with pytest.raises(ValueError, match="cell"):
        f.target_of(-1, 1)  # off the map is not the last cell


def test_wait_stops_and_counts_as_arrived() -> None:
    f = PathFollower(DEFAULT, truck=3)
    assert f.command(0.0, 0.0, 0.0) == DriveCommand(truck=3, speed_mps=0.0, steer_rad=0.0, enable=True)
    f.set_action(cell("D"), WAIT, 0.0)
    assert f.waiting and f.arrived(5.0, 5.0)
    assert f.command(1.0, 0.0, 0.0).speed_mps == 0.0


def test_gear_follows_the_target_side_and_is_kept_for_the_move() -> None:
    f = PathFollower(DEFAULT, truck=0)
    d, j1, p = cell("D"), cell("J1"), cell("P")
    f.set_action(d, action_to(d, j1), heading_rad=0.0)  # J1 is east, truck faces east
    assert not f.reverse and f.command(1.0, 0.0, 0.0).speed_mps > 0
    f.set_action(d, action_to(d, p), heading_rad=0.0)  # P is west: back off
    assert f.reverse and f.command(1.0, 0.0, 0.0).speed_mps < 0
    f.set_action(d, action_to(d, p), heading_rad=math.pi)  # same move re-decided: keep reversing
    assert f.reverse


def test_speed_profile_slows_into_the_target_and_stops_there() -> None:
    cfg = FollowerConfig.for_site(DEFAULT)
    f = PathFollower(DEFAULT, truck=0, config=cfg)
    d, j1 = cell("D"), cell("J1")
    f.set_action(d, action_to(d, j1), 0.0)
    speeds = [f.command(1.0 + s, 0.0, 0.0).speed_mps for s in (0.0, 0.5, 0.8, 0.9, 0.95, 0.979, 1.0)]
    assert speeds[0] == pytest.approx(cfg.nominal_speed_mps)
    assert all(b <= a for a, b in itertools.pairwise(speeds))
    assert speeds[3] < cfg.nominal_speed_mps and speeds[-2] == cfg.min_speed_mps
    assert speeds[-1] == 0.0
    assert not f.arrived(1.8, 0.0) and f.arrived(1.9, 0.0) and f.arrived(2.0, 0.3)
    assert not f.arrived(2.0, 0.5)  # too far off the line
    assert f.arrived(1.8, 0.0, reach_m=0.06) and not f.arrived(1.8, 0.0, reach_m=0.04)  # arriving within 0.06 m more


@pytest.mark.parametrize("reverse", [False, True])
def test_pure_pursuit_pulls_back_onto_the_line(reverse: bool) -> None:
    geo = TruckGeometry()
    f = PathFollower(DEFAULT, truck=0, geometry=geo)
    j1 = cell("J1")
    # the single-lane road J1 -> J2 runs east along y = 0; start 0.3 m to its left
    heading = math.pi if reverse else 0.0
    f.set_action(j1, action_to(j1, G.edge_cells[2][1]), heading)
    assert f.reverse == reverse
    first = f.command(2.0, 0.3, heading)
    assert first.steer_rad * (1 if reverse else -1) > 0  # towards the line, either gear
    s = BicycleState(2.0, 0.3, heading)
    for _ in range(int(2.5 / DT)):
        s = simulate_step(s, f.command(s.x_m, s.y_m, s.heading_rad), DT, geo)
    sp = f.setpoint(s.x_m, s.y_m)
    assert abs(sp.cross_track_m) < 0.05
    assert f.arrived(s.x_m, s.y_m)


# --------------------------------------------------------------------------- plant


def test_bicycle_drives_straight_and_limits_acceleration() -> None:
    geo = TruckGeometry(max_accel_mps2=1.0)
    s = BicycleState(0.0, 0.0, 0.0)
    s = simulate_step(s, DriveCommand(0, 0.5, 0.0, True), 0.1, geo)
    assert s.speed_mps == pytest.approx(0.1)
    for _ in range(50):
        s = simulate_step(s, DriveCommand(0, 0.5, 0.0, True), 0.1, geo)
    assert s.speed_mps == pytest.approx(0.5)
    assert s.y_m == 0.0 and s.heading_rad == 0.0 and s.x_m > 2.0


def test_bicycle_turns_on_its_kinematic_radius() -> None:
    geo = TruckGeometry(wheelbase_m=0.3, max_steer_rad=0.5)
    s = BicycleState(0.0, 0.0, 0.0, speed_mps=0.5, steer_rad=0.4)
    radius = geo.wheelbase_m / math.tan(0.4)
    xs, ys = [], []
    for _ in range(400):
        s = simulate_step(s, DriveCommand(0, 0.5, 0.4, True), 0.01, geo)
        xs.append(s.x_m)
        ys.append(s.y_m)
    assert s.yaw_rate_rps == pytest.approx(0.5 / radius)
    centre = np.array([0.0, radius])  # turning left about (0, R)
    r = np.hypot(np.array(xs) - centre[0], np.array(ys) - centre[1])
    np.testing.assert_allclose(r, radius, rtol=2e-3)


def test_bicycle_clips_steering_and_brakes_when_disabled() -> None:
    geo = TruckGeometry(max_steer_rad=0.5, max_steer_rate_rps=100.0, max_brake_mps2=2.0)
    s = simulate_step(BicycleState(0, 0, 0, speed_mps=1.0), DriveCommand(0, 1.0, 2.0, True), 0.01, geo)
    assert s.steer_rad == pytest.approx(0.5)
    s = simulate_step(s, DriveCommand(0, 1.0, 0.0, False), 0.1, geo)
    assert s.speed_mps == pytest.approx(0.8)
    for _ in range(10):
        s = simulate_step(s, DriveCommand(0, 1.0, 0.0, False), 0.1, geo)
    assert s.speed_mps == 0.0
    s = simulate_step(BicycleState(0, 0, 0, speed_mps=0.05), DriveCommand(0, -0.5, 0.0, True), 0.1, geo)
    assert s.speed_mps == 0.0  # a gear change passes through a stop


# --------------------------------------------------------------------------- closed loop


def route_around_default() -> list[int]:
    """P -> D -> J1 -> loop via J3 -> J2 -> L -> Q, then back over the single lane to P."""
    ec = G.edge_cells
    out = [*ec[0], *ec[1][1:], *ec[5][1:], *ec[6][1:], *ec[3][1:], *ec[4][1:]]
    for e in (4, 3, 2, 1, 0):
        out += list(reversed(ec[e]))[1:]
    return out


@dataclass
class Leg:
    target: int
    seconds: float
    truth_cell: int
    truth_error_m: float


@dataclass
class Run:
    legs: list[Leg]
    filter: PoseFilter
    worst_off_line_m: float  # largest distance of the true pose from the flow lines
    outliers: int = 0  # fixes made metres wrong on purpose
    outliers_used: int = 0  # ... that the filter fused anyway
    good_rejected: int = 0  # honest fixes the gate threw away


def closed_loop(seed: int, outlier_every: int = 37) -> Run:
    """Truth through the bicycle; noisy odometry and fixes through the filter; the map-matched
    cell picks each action; pure pursuit drives."""
    rng = np.random.default_rng(seed)
    route = route_around_default()
    geo = TruckGeometry()
    truth = BicycleState(0.0, 0.0, 0.0)
    pf = PoseFilter()
    pf.reset(0.0, 0.02, -0.02, heading_rad=0.1, sigma_xy_m=0.05, sigma_heading_rad=0.2, sigma_speed_mps=0.05)
    matcher, oracle = MapMatcher(DEFAULT), MapMatcher(DEFAULT)
    follower = PathFollower(DEFAULT, truck=0, geometry=geo)
    run = Run([], pf, 0.0)
    legs = run.legs
    k, t, t_leg, tick = 1, 0.0, 0.0, 0
    fixes = 0
    while k < len(route) and t < 150.0:
        x, y, h, _ = pf.pose
        here = matcher.match(x, y).cell
        if follower.waiting or (follower.arrived(x, y) and here == follower.target_cell):
            if not follower.waiting:
                target = route[k]
                centre = cell_centre_m(DEFAULT, target)
                legs.append(
                    Leg(
                        target,
                        t - t_leg,
                        oracle.locate(truth.x_m, truth.y_m).cell,
                        math.dist(centre, (truth.x_m, truth.y_m)),
                    )
                )
                k += 1
                if k == len(route):
                    break
            follower.set_action(here, action_to(here, route[k]), h)
            t_leg = t
        truth = simulate_step(truth, follower.command(x, y, h), DT, geo)
        t += DT
        tick += 1
        pf.on_odometry(truth.speed_mps + rng.normal(0, 0.03), truth.yaw_rate_rps + rng.normal(0, 0.03), t)
        if tick % 5 == 0:
            fixes += 1
            fx, fy = truth.x_m + rng.normal(0, 0.04), truth.y_m + rng.normal(0, 0.04)
            outlier = fixes % outlier_every == 0
            if outlier:
                fx += 2.5  # multipath: a fix metres off
            used = pf.on_fix(PositionFix(0, fx, fy, 0.04), t)
            run.outliers += outlier
            run.outliers_used += outlier and used
            run.good_rejected += not outlier and not used
        run.worst_off_line_m = max(run.worst_off_line_m, oracle.locate(truth.x_m, truth.y_m).distance_m)
    return run


@pytest.mark.parametrize("seed", [0, 1])
def test_closed_loop_visits_every_cell_of_a_round_trip(seed: int) -> None:
    route = route_around_default()
    run = closed_loop(seed)
    legs = run.legs
    step_s = DEFAULT.scale_m / FollowerConfig.for_site(DEFAULT).nominal_speed_mps
    assert [leg.target for leg in legs] == route[1:]
    for leg in legs:
        name = G.cell_name(DEFAULT, leg.target)
        assert leg.truth_cell == leg.target, name  # the truck is really there, not just its estimate
        assert leg.truth_error_m < 0.45, name
        assert leg.seconds < 3.0 * step_s, name
    assert sum(leg.seconds for leg in legs) < 1.3 * step_s * len(legs)
    assert run.worst_off_line_m < 0.45  # never left the road, junction turns included
    assert run.outliers > 10 and run.outliers_used == 0
    assert run.good_rejected <= 0.01 * run.filter.accepted_fixes
    assert run.filter.reinitialisations == 0


def test_the_onboard_modules_stay_a_leaf() -> None:
    """DESIGN.md: onboard imports no torch and nothing from trainer, firmware_sim or tools."""
    code = (
        "import sys, onboard.estimation.filters, onboard.estimation.mapmatch\n"
        "import onboard.control.pursuit, onboard.control.safety\n"
        "bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'trainer', 'firmware_sim', 'tools'})\n"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def drive_move(follower: PathFollower, state: BicycleState, geo: TruckGeometry, seconds: float = 12.0
               ) -> tuple[BicycleState, float]:
    """Close the loop on ground truth until the move arrives; returns the end state and the farthest
    the truck got from every flow line."""
    oracle = MapMatcher(DEFAULT, off_map_m=math.inf)
    worst = 0.0
    for _ in range(round(seconds / DT)):
        if follower.arrived(state.x_m, state.y_m):
            break
        state = simulate_step(state, follower.command(state.x_m, state.y_m, state.heading_rad), DT, geo)
        worst = max(worst, oracle.locate(state.x_m, state.y_m).distance_m)
    return state, worst


def test_the_gear_follows_the_goal_point_when_the_truck_stands_off_the_line() -> None:
    """Seen in the loop: a loaded truck half-way into a turn towards J3 (0.44 m below J1, facing
    south-south-west) is sent west to D instead. The segment is 76° off its nose, the point it must
    steer for 117°: forward it loops out on its turning circle and leaves the road (it stood there,
    off the map, for good); in reverse it backs onto the line and reaches D."""
    profile = DriveProfile(DEFAULT)  # the runtime's follower: keeping right where the road is wide
    geo = profile.geometry
    j1, d = cell("J1"), cell("D")
    x, y, h = 2.28, -0.44, -1.82
    f = profile.make_follower(0)
    f.set_action(j1, action_to(j1, d), h, x, y)
    assert f.reverse
    end, worst = drive_move(f, BicycleState(x, y, h), geo)
    assert f.arrived(end.x_m, end.y_m)
    assert worst < 0.5  # the runtime's off-map distance is 0.8 units
    blind = profile.make_follower(0)  # the segment's direction alone: forward
    blind.set_action(j1, action_to(j1, d), h)
    assert not blind.reverse
    end, worst_blind = drive_move(blind, BicycleState(x, y, h), geo)
    assert worst_blind > 0.8 and not blind.arrived(end.x_m, end.y_m)


def test_a_truck_driven_off_its_move_chooses_the_gear_again_for_the_same_move() -> None:
    """Seen in lockstep under stalls: a loaded truck 0.67 m north of J2, sent into the lane towards J1,
    had the reverse gear its move got where it started. Its reverse on full lock took it off the map, the
    road return brought it back, the policy chose the same move — and the kept gear took it off again,
    for minutes. Re-chosen from where it is (forward, the goal point 73° off its nose), it drives in."""
    profile = DriveProfile(DEFAULT, speedup=6.0)
    geo = profile.geometry
    j2 = cell("J2")
    into_lane = next(c for c in G.neighbors[j2] if c >= 0 and G.cell_edge[c] >= 0
                     and G.cell_xy[c][0] < G.cell_xy[j2][0] and abs(G.cell_xy[c][1]) < 1e-9)
    x, y, h = 7.02, 0.67, -0.94
    kept = profile.make_follower(0)
    kept.set_action(j2, action_to(j2, int(into_lane)), 0.0, 7.0, 0.0)  # chosen facing east, away: reverse
    assert kept.reverse
    kept.set_action(j2, action_to(j2, int(into_lane)), h, x, y)  # the same move again: the gear is kept
    assert kept.reverse
    _, worst_kept = drive_move(kept, BicycleState(x, y, h), geo)
    assert worst_kept > 0.8  # off the map (0.8 units): there the runtime's road return takes over, and back
    kept.reconsider_gear()
    kept.set_action(j2, action_to(j2, int(into_lane)), h, x, y)
    assert not kept.reverse
    end, worst = drive_move(kept, BicycleState(x, y, h), geo)
    assert kept.arrived(end.x_m, end.y_m) and worst < 0.7  # never farther off than where it started


@pytest.mark.parametrize("speedup", [0.0, -1.0, 51.0, math.nan, math.inf])
def test_a_drive_profile_refuses_a_speedup_out_of_range_as_the_options_do(speedup: float) -> None:
    """One range for the options (check_speedup) and the profile itself: a one-line CoophaulError that is a
    ValueError too."""
    with pytest.raises(CoophaulError, match=r"^speedup: must be in 0\.1\.\.50, got") as err:
        DriveProfile(DEFAULT, speedup=speedup)
    assert isinstance(err.value, ValueError)
    assert DriveProfile(DEFAULT, speedup=50.0).speedup == 50.0
