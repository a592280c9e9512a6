"""The safety layer, tested openpilot-style: one contract, inherited by every veto.

:class:`VetoContract` holds the tests every veto must pass — it triggers, names
itself (and only itself), brakes, and clears — and each ``Test*`` class below
only says how to cause and how to remove its condition in a :class:`World`
that is otherwise all clear. The world is built from the real pieces (a
:class:`PeerTracker` fed ``TruckState`` messages, the default site's cell
graph); nothing under test is mocked.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import ClassVar

import pytest

from onboard.contract.messages import DriveCommand, EStop, FirmwareStatus, PositionFix, TruckState, stale_after_s
from onboard.contract.site import load_site
from onboard.control.safety import (
    OwnState,
    SafetyConfig,
    SafetyDecision,
    SafetyLayer,
    Veto,
    silent_peer_limit_s,
)
from onboard.estimation.filters import PeerTracker, PoseFilter
from onboard.estimation.mapmatch import OFF_MAP

SITE = load_site("default")
G = SITE.graph
NODE = SITE.node_index
LANE = G.edge_cells[2]  # J1 ==5== J2: (J1, @1, @2, @3, @4, J2)
ME = 0
PEER = 1


def action_to(frm: int, to: int) -> int:
    return 1 + [int(n) for n in G.neighbors[frm]].index(to)


def xy(cell: int) -> tuple[float, float]:
    x, y = G.cell_xy[cell] * SITE.scale_m
    return float(x), float(y)


class World:
    """Truck 0 and its peer, everything fresh and far apart: the layer must pass commands through."""

    def __init__(self, own_from: int = NODE["D"], own_to: int = NODE["J1"]) -> None:
        self.now = 100.0
        self.layer = SafetyLayer(SITE, ME, SafetyConfig(min_separation_m=0.6))
        self.tracker = PeerTracker(ME)
        x, y = xy(own_from)
        self.own = OwnState(
            x_m=x,
            y_m=y,
            heading_rad=0.0,
            position_sigma_m=0.03,
            fix_age_s=0.05,
            cell=own_from,
            move_from=own_from,
            move_to=own_to,
        )
        self.proposed = DriveCommand(truck=ME, speed_mps=0.5, steer_rad=0.05, enable=True)
        self.firmware_armed, self.firmware_estop = True, False
        self.peer_msg = self.peer_state(NODE["Q"])
        self.layer.arm()
        self.heartbeat()

    def heartbeat(self) -> None:
        self.layer.on_firmware(FirmwareStatus(ME, self.firmware_armed, self.firmware_estop, 0.5, 0.0, 7.4), self.now)

    def peer_state(
        self,
        cell: int,
        action: int = 0,
        speed: float = 0.0,
        heading: float = 0.0,
        at: tuple[float, float] | None = None,
    ) -> TruckState:
        x, y = at if at is not None else xy(cell)
        self.peer_msg = TruckState(PEER, x, y, heading, speed, cell, False, False, 0, action)
        self.tracker.on_state(self.peer_msg, self.now)
        return self.peer_msg

    def advance(self, dt: float, firmware: bool = True, peer: bool = True) -> None:
        """Let time pass at the message rates, optionally silencing the firmware or the peer."""
        end = self.now + dt
        while self.now < end - 1e-9:
            self.now = min(self.now + 0.02, end)
            if firmware:
                self.heartbeat()
            if peer:
                self.tracker.on_state(self.peer_msg, self.now)

    def decide(self, proposed: DriveCommand | None = None) -> SafetyDecision:
        return self.layer.check(self.now, self.own, self.tracker.estimates(self.now), proposed or self.proposed)


BRAKE = DriveCommand(truck=ME, speed_mps=0.0, steer_rad=0.0, enable=False)


class VetoContract:
    """Every veto: triggers, names itself alone, brakes, holds while its cause lasts, clears."""

    REASON: ClassVar[Veto]

    def world(self) -> World:
        return World()

    def trigger(self, w: World) -> None:
        raise NotImplementedError

    def clear(self, w: World) -> None:
        raise NotImplementedError

    def test_all_clear_passes_the_command_through(self) -> None:
        w = self.world()
        d = w.decide()
        assert d.reasons == () and not d.vetoed
        assert d.command == w.proposed

    def test_triggers_and_names_itself(self) -> None:
        w = self.world()
        self.trigger(w)
        d = w.decide()
        assert d.vetoed
        assert d.reasons == (self.REASON,)
        assert str(d.reasons[0]) == self.REASON.value

    def test_brakes(self) -> None:
        w = self.world()
        self.trigger(w)
        assert w.decide().command == BRAKE

    def test_holds_while_the_cause_lasts(self) -> None:
        w = self.world()
        self.trigger(w)
        for _ in range(3):
            w.advance(0.05)
            assert self.REASON in w.decide().reasons

    def test_clears(self) -> None:
        w = self.world()
        self.trigger(w)
        assert w.decide().vetoed
        self.clear(w)
        d = w.decide()
        assert d.reasons == ()
        assert d.command == w.proposed


class TestNotArmed(VetoContract):
    REASON = Veto.NOT_ARMED

    def test_controls_are_off_until_armed(self) -> None:
        layer = SafetyLayer(SITE, ME)
        assert not layer.armed

    def trigger(self, w: World) -> None:
        w.layer.disarm()

    def clear(self, w: World) -> None:
        w.layer.arm()


class TestFirmwareDisarmed(VetoContract):
    REASON = Veto.NOT_ARMED

    def trigger(self, w: World) -> None:
        w.firmware_armed = False
        w.heartbeat()

    def clear(self, w: World) -> None:
        w.firmware_armed = True
        w.heartbeat()


class TestEStop(VetoContract):
    REASON = Veto.ESTOP

    def trigger(self, w: World) -> None:
        w.layer.on_estop(EStop(source=7, engaged=True))

    def clear(self, w: World) -> None:
        w.layer.on_estop(EStop(source=7, engaged=False))

    def test_stays_latched_without_a_release(self) -> None:
        w = self.world()
        self.trigger(w)
        w.advance(30.0)  # everything else fresh for half a minute
        assert w.decide().reasons == (Veto.ESTOP,)
        w.layer.disarm()
        w.layer.arm()  # re-arming is not a release
        assert w.decide().reasons == (Veto.ESTOP,)

    def test_a_release_from_another_source_does_not_clear(self) -> None:
        w = self.world()
        self.trigger(w)
        w.layer.on_estop(EStop(source=3, engaged=True))
        w.layer.on_estop(EStop(source=3, engaged=False))
        w.layer.on_estop(EStop(source=9, engaged=False))
        assert w.layer.estop_latched
        assert w.decide().reasons == (Veto.ESTOP,)


class TestFirmwareEStop(VetoContract):
    """The firmware's own e-stop: reported, and latched by the firmware, not by us."""

    REASON = Veto.ESTOP

    def trigger(self, w: World) -> None:
        w.firmware_estop = True
        w.heartbeat()

    def clear(self, w: World) -> None:
        w.firmware_estop = False
        w.heartbeat()


class TestFirmwareTimeout(VetoContract):
    REASON = Veto.FIRMWARE_TIMEOUT

    def trigger(self, w: World) -> None:
        w.advance(stale_after_s(FirmwareStatus) + 0.05, firmware=False)

    def clear(self, w: World) -> None:
        w.heartbeat()

    def test_holds_while_the_cause_lasts(self) -> None:
        w = self.world()
        self.trigger(w)
        for _ in range(3):
            w.advance(0.05, firmware=False)
            assert Veto.FIRMWARE_TIMEOUT in w.decide().reasons

    def test_never_heard_is_a_timeout(self) -> None:
        w = World()
        w.layer = SafetyLayer(SITE, ME)
        w.layer.arm()
        assert w.decide().reasons == (Veto.FIRMWARE_TIMEOUT,)

    def test_the_limit_is_the_schema_staleness(self) -> None:
        w = self.world()
        w.advance(stale_after_s(FirmwareStatus) - 0.01, firmware=False)
        assert not w.decide().vetoed


class TestOwnPositionUncertain(VetoContract):
    REASON = Veto.OWN_POSITION_STALE

    def trigger(self, w: World) -> None:
        w.own = replace(w.own, position_sigma_m=0.5)

    def clear(self, w: World) -> None:
        w.own = replace(w.own, position_sigma_m=0.05)


class TestOwnPositionNoFixes(VetoContract):
    REASON = Veto.OWN_POSITION_STALE

    def trigger(self, w: World) -> None:
        w.own = replace(w.own, fix_age_s=math.inf)  # confident-looking, but never fixed

    def clear(self, w: World) -> None:
        w.own = replace(w.own, fix_age_s=0.1)


class TestOwnPositionDeadReckoning(VetoContract):
    REASON = Veto.OWN_POSITION_STALE

    def trigger(self, w: World) -> None:
        w.own = replace(w.own, dead_reckoned_m=SafetyConfig().max_dead_reckoning_m + 0.05)  # fix recent, but far

    def clear(self, w: World) -> None:
        w.own = replace(w.own, dead_reckoned_m=0.1)

    def test_the_filter_counts_odometry_since_the_last_fix(self) -> None:
        pf = PoseFilter()
        pf.on_fix(PositionFix(ME, 0.0, 0.0, 0.02), 0.0)
        for k in range(1, 51):  # 1 s at 3 m/s on odometry, fixes lost
            pf.on_odometry(3.0, 0.0, 0.02 * k)
        assert pf.dead_reckoned_m == pytest.approx(2.94, abs=0.07)
        pf.on_fix(PositionFix(ME, *pf.pose[:2], 0.02), 1.0)
        assert pf.dead_reckoned_m == 0.0


class TestOffMap(VetoContract):
    REASON = Veto.OFF_MAP

    def trigger(self, w: World) -> None:
        w.own = replace(w.own, cell=OFF_MAP)

    def clear(self, w: World) -> None:
        w.own = replace(w.own, cell=NODE["D"])

    def test_given_the_road_only_a_move_back_towards_it_may_go_on(self) -> None:
        """Seen in lockstep: a truck that had made way to 0.6 m off the line began its next move in reverse,
        swung out past the off-map distance and stood there for good. With the road's distance the layer
        lets a move go on whose arc ends nearer the nearest flow line and never swings farther out."""
        from onboard.estimation.mapmatch import MapMatcher

        matcher = MapMatcher(SITE, off_map_m=0.8)
        w = self.world()
        layer = SafetyLayer(SITE, ME, SafetyConfig(), road=lambda x, y: matcher.locate(x, y).distance_m)
        layer.arm()
        layer.on_firmware(FirmwareStatus(ME, True, False, 0.5, 0.0, 7.4), w.now)
        w.peer_state(NODE["Q"])
        x, y = xy(NODE["D"])
        w.own = replace(w.own, x_m=x + 0.3, y_m=y + 0.85, heading_rad=0.0, cell=OFF_MAP)  # 0.85 m north of D-J1

        def reasons(speed: float, steer: float) -> tuple[Veto, ...]:
            cmd = DriveCommand(ME, speed, steer, True)
            return layer.check(w.now, w.own, w.tracker.estimates(w.now), cmd).reasons

        assert reasons(0.3, -0.6) == ()  # forward, turning right (south): back towards the line
        assert reasons(-0.3, -0.6) == ()  # in reverse, the same steering also bends the path south
        assert reasons(0.3, 0.0) == (Veto.OFF_MAP,)  # along the line: no nearer
        assert reasons(0.3, 0.6) == (Veto.OFF_MAP,)  # turning left: farther out
        assert reasons(0.0, -0.6) == (Veto.OFF_MAP,)  # standing is no way back either
        assert w.decide(DriveCommand(ME, 0.3, -0.6, True)).reasons == (Veto.OFF_MAP,)  # no road given: stand


class TestPeerStale(VetoContract):
    REASON = Veto.PEER_STALE

    def trigger(self, w: World) -> None:
        w.advance(stale_after_s(TruckState) + 0.1, peer=False)

    def clear(self, w: World) -> None:
        w.tracker.on_state(w.peer_msg, w.now)

    def test_holds_while_the_cause_lasts(self) -> None:
        w = self.world()
        self.trigger(w)
        for _ in range(3):
            w.advance(0.05, peer=False)
            assert Veto.PEER_STALE in w.decide().reasons

    def test_a_peer_never_heard_from_is_stale(self) -> None:
        w = World()
        w.tracker = PeerTracker(ME)
        assert w.decide().reasons == (Veto.PEER_STALE,)

    def test_only_expected_peers_are_waited_for(self) -> None:
        w = World()
        w.tracker = PeerTracker(ME)
        w.layer = SafetyLayer(SITE, ME, expected_peers=[])
        w.layer.arm()
        w.heartbeat()
        assert not w.decide().vetoed


def test_a_silent_peer_is_trusted_for_as_long_as_the_gap_lasts_at_the_closing_speed() -> None:
    # 2.5 m of slack closing at 5 m/s: 0.5 s; within [0.3, 1.0]
    assert silent_peer_limit_s(2.5, 5.0, 0.3, 1.0) == pytest.approx(0.5)
    assert silent_peer_limit_s(0.5, 5.0, 0.3, 1.0) == 0.3  # a few periods at least, whatever the gap
    assert silent_peer_limit_s(-1.0, 5.0, 0.3, 1.0) == 0.3
    assert silent_peer_limit_s(20.0, 5.0, 0.3, 1.0) == 1.0  # never longer than the cap
    assert silent_peer_limit_s(0.5, 0.0, 0.3, 1.0) == 1.0  # not closing: the cap
    assert silent_peer_limit_s(0.5, -2.0, 0.3, 1.0) == 1.0


class TestSilentPeerHeadOn:
    """Both trucks at 2.5 m/s at each other, 3.3 m apart, braking at 72 m/s² (the drive at speed-up 6)."""

    def world(self, ahead_m: float, peer_heading: float) -> World:
        w = World()
        w.layer = SafetyLayer(SITE, ME, SafetyConfig(brake_mps2=72.0, accel_mps2=36.0))
        w.layer.arm()
        w.heartbeat()
        w.own = replace(w.own, speed_mps=2.5)
        w.proposed = replace(w.proposed, speed_mps=2.5, steer_rad=0.0)
        w.peer_state(NODE["J1"], speed=2.5, heading=peer_heading, at=(w.own.x_m + ahead_m, w.own.y_m))
        return w

    def test_a_peer_silent_for_a_few_periods_head_on_is_stale(self) -> None:
        w = self.world(3.3, math.pi)
        w.advance(0.2, peer=False)  # two periods: a lost message or two is no stop
        assert not w.decide().vetoed
        w.advance(0.15, peer=False)  # past 3 periods, and the gap would not last the 10
        assert w.decide().reasons == (Veto.PEER_STALE,)
        w.tracker.on_state(w.peer_msg, w.now)  # heard again
        assert Veto.PEER_STALE not in w.decide().reasons

    def test_a_silence_judged_too_long_stays_so_until_the_peer_is_heard(self) -> None:
        """Braked for a peer that went silent as we closed on it, we stay braked when our policy turns away (the
        limit for not closing is the ten periods) and however its track coasts: nothing new was heard."""
        w = World()
        w.own = replace(w.own, speed_mps=0.5)
        w.proposed = replace(w.proposed, speed_mps=0.5, steer_rad=0.0)
        w.peer_state(NODE["J1"], at=(w.own.x_m + 1.0, w.own.y_m))
        w.advance(0.35, peer=False)
        assert Veto.PEER_STALE in w.decide().reasons
        w.own = replace(w.own, speed_mps=0.0)
        back = replace(w.proposed, speed_mps=-0.5)
        peer = w.tracker.estimate(PEER, w.now)
        assert peer is not None and w.layer._silence_limit_s(w.own, peer, back) > peer.age_s  # unlatched, it'd go
        for _ in range(5):
            assert Veto.PEER_STALE in w.decide(back).reasons
            w.advance(0.1, peer=False)
        w.tracker.on_state(w.peer_msg, w.now)  # heard again
        assert Veto.PEER_STALE not in w.decide(back).reasons

    def test_a_peer_going_away_or_far_off_waits_the_ten_periods(self) -> None:
        away = self.world(-3.3, math.pi)  # behind us, going the other way
        far = self.world(40.0, math.pi)  # head-on but 40 m off: 8 s at the closing speed
        for w in (away, far):
            w.advance(0.6, peer=False)
            assert not w.decide().vetoed
            w.advance(stale_after_s(TruckState) - 0.6 + 0.05, peer=False)
            assert w.decide().reasons == (Veto.PEER_STALE,)


class TestMinSeparation(VetoContract):
    REASON = Veto.MIN_SEPARATION

    def trigger(self, w: World) -> None:
        x, y = w.own.x_m, w.own.y_m
        w.peer_state(NODE["J1"], at=(x + 0.4, y))  # just ahead, and we drive towards it

    def clear(self, w: World) -> None:
        w.peer_state(NODE["J1"], at=(w.own.x_m + 1.2, w.own.y_m))

    def test_moving_away_is_allowed(self) -> None:
        w = self.world()
        self.trigger(w)
        back_off = replace(w.proposed, speed_mps=-0.3)
        d = w.decide(back_off)
        assert d.reasons == () and d.command == replace(back_off, speed_mps=-0.125)  # at the slow-zone cap

    def test_uncertainty_counts_against_the_gap(self) -> None:
        w = self.world()
        w.peer_state(NODE["J1"], at=(w.own.x_m + 0.75, w.own.y_m))
        assert not w.decide().vetoed
        w.own = replace(w.own, position_sigma_m=0.1)  # 0.75 - 2 * hypot(0.1, ~0.05) < 0.6
        assert w.decide().reasons == (Veto.MIN_SEPARATION,)

    def test_closing_speed_and_braking_distance_count_against_the_gap(self) -> None:
        w = self.world()
        w.peer_state(NODE["J1"], at=(w.own.x_m + 1.0, w.own.y_m))  # 1 m ahead, both standing: clear
        assert not w.decide().vetoed
        # we drive at it at 3 m/s: 0.18 m of reaction and 2.25 m of braking at the RC truck's 2 m/s²
        w.own = replace(w.own, speed_mps=3.0)
        assert w.decide().reasons == (Veto.MIN_SEPARATION,)
        # a truck that brakes at 100 m/s² stops in 0.045 m (0.225 m with the reaction): it may go on at 1 m
        hard = SafetyLayer(SITE, ME, SafetyConfig(brake_mps2=100.0))
        hard.arm()
        hard.on_firmware(FirmwareStatus(ME, True, False, 0.5, 0.0, 7.4), w.now)
        assert not hard.check(w.now, w.own, w.tracker.estimates(w.now), w.proposed).vetoed
        # standing still, 0.8 m from a peer: clear while it stands, not while it comes at us at 3 m/s
        w.own = replace(w.own, speed_mps=0.0)
        w.peer_state(NODE["J1"], speed=0.0, heading=math.pi, at=(w.own.x_m + 0.8, w.own.y_m))
        assert not w.decide().vetoed
        w.peer_state(NODE["J1"], speed=3.0, heading=math.pi, at=(w.own.x_m + 0.8, w.own.y_m))
        assert w.decide().reasons == (Veto.MIN_SEPARATION,)

    def test_a_command_that_accelerates_at_the_peer_counts_at_the_speed_it_reaches(self) -> None:
        """Seen in lockstep at speed-up 6: backing out of a standoff (moving away at 0.75 m/s, 0.78 m off), a
        truck resumed its move — full reverse, towards the peer — and its 36 m/s² drive closed 0.3 m before
        the layer saw the new speed. The proposed speed reached within the reaction time counts now."""
        w = self.world()
        # the drive at speed-up 6; no slow zone and no lease cap here (a cap would judge the command at the
        # capped speed)
        fast = SafetyLayer(SITE, ME, SafetyConfig(brake_mps2=72.0, accel_mps2=36.0, slow_zone_m=0.5,
                                                  command_lease_s=0.0))
        fast.arm()
        fast.on_firmware(FirmwareStatus(ME, True, False, 0.5, 0.0, 7.4), w.now)
        w.peer_state(NODE["J1"], at=(w.own.x_m - 0.78, w.own.y_m))  # behind us
        w.own = replace(w.own, speed_mps=0.75)  # moving away from it
        away = replace(w.proposed, speed_mps=0.75, steer_rad=0.0)
        back_at_it = replace(w.proposed, speed_mps=-3.0, steer_rad=0.0)
        peers = w.tracker.estimates(w.now)
        assert not fast.check(w.now, w.own, peers, away).vetoed
        assert fast.check(w.now, w.own, peers, back_at_it).reasons == (Veto.MIN_SEPARATION,)
        # the RC truck's 1 m/s²
        slow = SafetyLayer(SITE, ME, SafetyConfig(brake_mps2=72.0, accel_mps2=1.0, slow_zone_m=0.5))
        slow.arm()
        slow.on_firmware(FirmwareStatus(ME, True, False, 0.5, 0.0, 7.4), w.now)
        assert not slow.check(w.now, w.own, peers, back_at_it).vetoed  # 0.06 m/s of change: still moving away

    def test_inside_the_slow_zone_the_capped_command_is_the_one_judged(self) -> None:
        """The same full reverse towards a peer 0.78 m behind, with the slow zone (0.8 m): the layer would
        send it at the slow-zone cap, so the separation is judged at the speed the cap lets it reach — a
        slow reverse that keeps the gap goes on, capped, instead of a veto that stood two trucks for good."""
        w = self.world()
        fast = SafetyLayer(SITE, ME, SafetyConfig(brake_mps2=72.0, accel_mps2=36.0))
        fast.arm()
        fast.on_firmware(FirmwareStatus(ME, True, False, 0.5, 0.0, 7.4), w.now)
        w.peer_state(NODE["J1"], at=(w.own.x_m - 0.78, w.own.y_m))
        w.own = replace(w.own, speed_mps=0.75)
        back_at_it = replace(w.proposed, speed_mps=-3.0, steer_rad=0.0)
        d = fast.check(w.now, w.own, w.tracker.estimates(w.now), back_at_it)
        assert not d.vetoed and d.command == replace(back_at_it, speed_mps=-0.125)
        w.peer_state(NODE["J1"], at=(w.own.x_m - 0.62, w.own.y_m))  # nearer: even the slow reverse closes it
        peers = w.tracker.estimates(w.now)
        assert fast.check(w.now, w.own, peers, back_at_it).reasons == (Veto.MIN_SEPARATION,)
        assert not fast.check(w.now, w.own, peers, replace(back_at_it, speed_mps=0.75)).vetoed  # away: goes on

    def test_a_command_is_capped_so_that_were_it_the_last_the_watchdog_would_stop_us_outside_the_gap(self) -> None:
        """Seen in lockstep under stalls: a truck set off at full speed (2.9 m/s, speed-up 6) for J2 with its
        peer 0.88 m ahead, outside the slow zone; its process stalled for 150 ms, the firmware drove on, and
        the two came to 0.26 m. Now the speed towards a peer is capped so that the reaction time, then the
        firmware's whole command lease (its 0.2 s watchdog), then braking, keep the separation."""
        full = replace(World().proposed, speed_mps=2.9, steer_rad=0.0)

        def sent(ahead_m: float, command: DriveCommand = full, lease_s: float = 0.2) -> tuple[float, float]:
            w = self.world()  # a fresh peer track at each distance
            layer = SafetyLayer(SITE, ME, SafetyConfig(brake_mps2=72.0, accel_mps2=36.0, slow_speed_mps=0.73,
                                                       command_lease_s=lease_s))
            layer.arm()
            layer.on_firmware(FirmwareStatus(ME, True, False, 0.5, 0.0, 7.4), w.now)
            w.peer_state(NODE["J1"], at=(w.own.x_m + ahead_m, w.own.y_m))  # ahead of us, standing
            peers = w.tracker.estimates(w.now)
            d = layer.check(w.now, w.own, peers, command)
            assert not d.vetoed
            return d.command.speed_mps, 2.0 * math.hypot(w.own.position_sigma_m, peers[0].position_sigma_m)

        v, margin = sent(1.2)
        assert 0.73 < v < 2.0
        # driven for the reaction time and the lease, then braked: it stops just outside the separation
        assert 1.2 - margin - v * (0.06 + 0.2) - v * v / (2 * 72.0) == pytest.approx(0.6)
        assert sent(1.2, replace(full, speed_mps=-2.9))[0] == -2.9  # away from it: as proposed
        assert sent(0.88)[0] == 0.73  # never below the slow-zone speed: there the separation check governs
        assert sent(2.0)[0] == 2.9  # far enough: as proposed
        assert sent(1.2, lease_s=0.0)[0] == 2.9  # the cap is the lease's

    def test_moving_away_fast_is_still_allowed(self) -> None:
        w = self.world()
        self.trigger(w)
        w.own = replace(w.own, speed_mps=-2.0)  # already backing off, quickly
        back_off = replace(w.proposed, speed_mps=-2.0)
        assert w.decide(back_off).reasons == ()

    def test_a_truck_standing_at_an_angle_may_turn_its_way_out(self) -> None:
        """The in-the-loop standoff: both trucks inside the separation at J1, truck 0 facing a little
        towards its peer's side. Straight on closes the gap first; at full lock it opens it."""
        w = self.world()
        w.own = replace(w.own, x_m=2.366, y_m=-0.093, heading_rad=-1.693, cell=NODE["J1"])
        w.peer_state(NODE["J1"], at=(1.756, -0.183))  # 0.617 m west, a little south
        straight = replace(w.proposed, speed_mps=0.3, steer_rad=0.0)
        assert w.decide(straight).reasons == (Veto.MIN_SEPARATION,)
        turn_away = replace(straight, steer_rad=0.6)  # left: towards the east, away from the peer
        assert w.decide(turn_away).reasons == ()
        turn_in = replace(straight, steer_rad=-0.6)
        assert w.decide(turn_in).reasons == (Veto.MIN_SEPARATION,)

    def test_across_the_gap_is_allowed_but_not_standing_still(self) -> None:
        w = self.world()
        w.peer_state(NODE["J1"], at=(w.own.x_m, w.own.y_m + 0.4))  # beside us, and we drive across
        across = replace(w.proposed, steer_rad=0.0)
        assert w.decide(across).reasons == ()
        assert w.decide(replace(across, speed_mps=0.0)).reasons == (Veto.MIN_SEPARATION,)
        assert w.decide(replace(across, enable=False)).reasons == (Veto.MIN_SEPARATION,)

    def test_an_arc_that_swings_closer_before_it_opens_the_gap_is_vetoed(self) -> None:
        w = self.world()
        w.peer_state(NODE["J1"], at=(w.own.x_m + 0.1, w.own.y_m + 0.45))  # ahead on our left
        # full left lock: the arc comes round towards the peer (several cm closer) before it would leave
        assert w.decide(replace(w.proposed, steer_rad=0.6)).reasons == (Veto.MIN_SEPARATION,)
        assert w.decide(replace(w.proposed, steer_rad=-0.6)).reasons == ()  # right: away at once

    def test_near_a_peer_the_speed_is_capped_without_a_veto(self) -> None:
        w = self.world()
        w.peer_state(NODE["J1"], at=(w.own.x_m - 0.75, w.own.y_m))  # 0.75 m behind: in the slow zone
        fast = replace(w.proposed, speed_mps=0.5)
        d = w.decide(fast)
        assert d.reasons == () and d.command == replace(fast, speed_mps=0.125)
        assert w.decide(replace(fast, speed_mps=0.1)).command.speed_mps == 0.1  # under the cap: as proposed
        w.peer_state(NODE["J1"], at=(w.own.x_m - 0.85, w.own.y_m))  # out of the zone (0.8 m)
        assert w.decide(fast).command == fast
        w.peer_state(NODE["J1"], at=(w.own.x_m - 0.75, w.own.y_m))
        w.advance(stale_after_s(TruckState) + 0.1, peer=False)  # a stale peer: a veto, not a cap
        assert w.decide(fast).reasons == (Veto.PEER_STALE,)

    def test_a_stale_peer_is_not_trusted_for_separation(self) -> None:
        w = self.world()
        self.trigger(w)
        w.advance(stale_after_s(TruckState) + 0.1, peer=False)
        assert w.decide().reasons == (Veto.PEER_STALE,)


class TestSingleLaneEntering(VetoContract):
    """Truck 0 at J1 about to enter J1 ==5== J2; the peer comes the other way."""

    REASON = Veto.SINGLE_LANE

    def world(self) -> World:
        return World(own_from=NODE["J1"], own_to=LANE[1])

    def trigger(self, w: World) -> None:
        w.peer_state(LANE[3], action=action_to(LANE[3], LANE[2]), speed=-0.5, heading=0.0)

    def clear(self, w: World) -> None:
        w.peer_state(NODE["L"], action=0)  # it came out at J2 and went on to load

    def test_a_peer_going_our_way_does_not_block(self) -> None:
        w = self.world()
        w.peer_state(LANE[3], action=action_to(LANE[3], LANE[4]), speed=0.5)
        assert not w.decide().vetoed

    def test_a_peer_stopped_on_the_lane_blocks(self) -> None:
        w = self.world()
        w.peer_state(LANE[4], action=0, speed=0.0)
        assert w.decide().reasons == (Veto.SINGLE_LANE,)

    def test_a_peer_on_the_loop_does_not_block(self) -> None:
        w = self.world()
        loop = G.edge_cells[5][2]
        w.peer_state(loop, action=action_to(loop, G.edge_cells[5][1]), speed=0.5)
        assert not w.decide().vetoed

    @pytest.mark.parametrize(("me", "peer", "i_may_go"), [(0, 1, True), (1, 0, False)])
    def test_simultaneous_entry_lower_id_goes_first(self, me: int, peer: int, i_may_go: bool) -> None:
        w = self.world()
        w.layer = SafetyLayer(SITE, me)
        w.layer.arm()
        w.layer.on_firmware(FirmwareStatus(me, True, False, 0.0, 0.0, 7.4), w.now)
        w.tracker = PeerTracker(me)
        j2 = NODE["J2"]
        w.tracker.on_state(TruckState(peer, *xy(j2), math.pi, 0.1, j2, False, False, 0, action_to(j2, LANE[4])), w.now)
        w.proposed = replace(w.proposed, truck=me)
        d = w.decide()
        assert (d.reasons == ()) == i_may_go
        if not i_may_go:
            assert d.reasons == (Veto.SINGLE_LANE,)


class TestSingleLaneMeeting(VetoContract):
    """Both already on the lane, face to face: we may not move into the peer's cell (or its target)."""

    REASON = Veto.SINGLE_LANE

    def world(self) -> World:
        w = World(own_from=LANE[2], own_to=LANE[3])
        w.peer_state(LANE[4], action=0)  # standing two cells ahead: a move to LANE[3] is fine
        return w

    def trigger(self, w: World) -> None:
        w.peer_state(LANE[4], action=action_to(LANE[4], LANE[3]), speed=-0.5)

    def clear(self, w: World) -> None:
        w.peer_state(LANE[4], action=action_to(LANE[4], LANE[5]), speed=0.5)  # it backs off towards J2

    def test_backing_off_is_allowed(self) -> None:
        w = self.world()
        self.trigger(w)
        w.own = replace(w.own, move_to=LANE[1])
        assert not w.decide().vetoed


def test_every_veto_is_covered_by_a_contract() -> None:
    covered = {cls.REASON for cls in VetoContract.__subclasses__()}
    assert covered == set(Veto)


def test_own_state_from_a_pose_filter_tracks_fix_staleness() -> None:
    pf = PoseFilter()
    pf.on_fix(PositionFix(ME, 1.0, 0.0, 0.03), 100.0)
    w = World()
    d, j1 = NODE["D"], NODE["J1"]
    w.own = OwnState.from_filter(pf, 100.0, d, d, j1)
    assert (w.own.x_m, w.own.y_m, w.own.fix_age_s) == (1.0, 0.0, 0.0)
    assert not w.decide().vetoed
    w.advance(stale_after_s(PositionFix) + 0.1)
    pf.predict(w.now)
    w.own = OwnState.from_filter(pf, w.now, d, d, j1)
    assert w.decide().reasons == (Veto.OWN_POSITION_STALE,)


def test_all_reasons_are_reported_together_in_a_fixed_order() -> None:
    w = World()
    w.layer.disarm()
    w.layer.on_estop(EStop(source=1, engaged=True))
    w.own = replace(w.own, position_sigma_m=1.0, cell=OFF_MAP)
    w.advance(2.0, firmware=False, peer=False)
    d = w.decide()
    assert d.reasons == (
        Veto.NOT_ARMED,
        Veto.ESTOP,
        Veto.FIRMWARE_TIMEOUT,
        Veto.OWN_POSITION_STALE,
        Veto.OFF_MAP,
        Veto.PEER_STALE,
    )
    assert d.command == BRAKE
