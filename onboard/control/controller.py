"""One truck's control, run every tick (50 Hz): :class:`Controller`.

Messages go in through :meth:`Controller.on_message`. :meth:`Controller.tick` applies the decision the Decider
answered since the last tick, predicts the pose filter, map-matches, asks the behaviour table
(:mod:`onboard.control.behaviours`) for this tick's command, runs it through the safety layer and says what
to send. Where its own loop is slow (:mod:`onboard.control.delay`), the behaviours and the safety layer see the
pose the commands in flight will have reached, not the filter's. When a decision is due it also hands out a
:class:`~onboard.decider.decision.DecisionRequest`, which the Decider answers after the command has gone out.

A decision is due (DESIGN.md: one per decision step, the time to cover one map unit at nominal speed) on
arriving at the target cell; every step while waiting (and while in service at the excavator or the fill
area, which is a wait); when a move has been vetoed for a whole step (the environment's "a blocked move is a
wait", after which the truck decides again); and when a move has not arrived after :data:`STUCK_STEPS`
steps. A move into a one-truck cell that a peer has got into first becomes the wait it would have been
(:mod:`onboard.decider.capacity_hold`; checked every tick until the truck is in).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TypeVar

from onboard.contract.actions import WAIT
from onboard.contract.messages import (
    ArmCommand,
    DriveCommand,
    EStop,
    FirmwareStatus,
    Message,
    PositionFix,
    TruckState,
    period_s,
)
from onboard.contract.site import Site
from onboard.control.behaviours import BEHAVIOURS, Behaviour, HoldSpot, TickContext
from onboard.control.delay import CommandHistory, LoopDelayEstimator
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import cell_centre_m
from onboard.control.safety import OwnState, SafetyConfig, SafetyDecision, SafetyLayer
from onboard.decider.capacity_hold import held, hold_spot, occupied
from onboard.decider.decider import AT_NODE_UNITS
from onboard.decider.decision import Decision, DecisionRequest
from onboard.decider.task_belief import TaskBelief
from onboard.errors import CoophaulError
from onboard.estimation.filters import PeerEstimate, PeerTracker, PoseFilter, PoseFilterConfig
from onboard.estimation.mapmatch import OFF_MAP, MapMatcher

# Distances in map units (scaled by the site's scale_m).
OFF_MAP_UNITS = 0.8  # a truck keeping right at a junction stands 0.4 units off the line, plus estimate noise
HOLD_MAX_OFF_LINE_UNITS = 0.7  # a waiting truck leaves its spot only while this close to a flow line
STUCK_STEPS = 6.0  # a move that has not arrived after this many steps is re-decided from where the truck is
AHEAD_EXTRA_UNITS = 0.1  # the next move is decided this far before the braking into the target would start
CARRY_MAX_TURN_RAD = math.radians(50.0)  # a next move turning less than this is driven into without braking
HELD_RECHECK_STEPS = 0.25  # a held move is decided again once its cell clears, this many steps after the last
ARM_PERIOD_S = period_s(ArmCommand)
# A command the safety layer made slower than the last one goes out this many times in its tick, so that one lost
# frame does not leave the drive on the last, faster command for another tick (a loss of p loses all with p^3).
SLOWED_COPIES = 3
# A state broadcast goes out at its 10 Hz, and at once (at most one a tick) when what the peers extrapolate
# from the last one has gone wrong: the speed has changed by this fraction of nominal, or the move has.
STATE_SPEED_CHANGE_FRACTION = 0.2
STATE_PERIOD_SLACK_S = 0.005  # due this much early, so a tick a little early (or float rounding) keeps it at 10 Hz

B = TypeVar("B", bound=Behaviour)


@dataclass(slots=True)
class TickResult:
    """What one control tick wants sent, and the decision it asks for."""

    drive: DriveCommand  # to the firmware, every tick
    decision: SafetyDecision
    arm: ArmCommand | None  # to the firmware, when due
    state: TruckState | None  # to the peers, when due
    request: DecisionRequest | None  # a decision is due: for the Decider, after the send
    behaviour: str  # the behaviour that drove this tick (onboard.control.behaviours)
    proposed: DriveCommand  # what it proposed, before the safety layer
    drive_copies: int = 1  # how many times to send ``drive`` (SLOWED_COPIES when the safety layer slowed it)
    answer: Decision | None = None  # the Decider's answer to the request, once taken (TruckRuntime.tick)

    @property
    def decided(self) -> bool:
        """A decision step was taken in this tick's slack (not the one that found the task over)."""
        return self.answer is not None and not self.answer.done

    @property
    def event(self) -> str | None:
        """"loaded" / "dumped" / "done" when that decision changed the task belief."""
        return self.answer.event if self.answer is not None else None


class Controller:
    """One truck's estimation, path following, behaviours and safety, clock-free and link-free."""

    def __init__(self, site: Site, truck: int, profile: DriveProfile, task: TaskBelief, *,
                 expected_peers: Sequence[int] | None = None, safety_config: SafetyConfig | None = None) -> None:
        if not 0 <= truck < site.n_trucks:
            raise CoophaulError(f"--truck: {truck} is not a truck of site {site.name!r} (0..{site.n_trucks - 1})")
        self.site, self.truck, self.profile = site, truck, profile
        self._last_drive: DriveCommand | None = None
        self.task = task  # the Decider's task belief, read here (in service, loaded, delivered)
        s = site.scale_m
        # a silent firmware's drive brakes, and a held odometry speed may change, as this truck's profile does
        self.pose = PoseFilter(PoseFilterConfig(coast_brake_mps2=profile.geometry.max_brake_mps2,
                                                odo_hold_accel_mps2=profile.geometry.max_accel_mps2))
        self.peers = PeerTracker(truck)
        self.matcher = MapMatcher(site, off_map_m=OFF_MAP_UNITS * s)
        self.follower = profile.make_follower(truck)
        cfg = safety_config or SafetyConfig()
        if cfg.brake_mps2 is None:  # brake as this truck brakes (its drive profile)
            cfg = replace(cfg, brake_mps2=profile.geometry.max_brake_mps2)
        if cfg.accel_mps2 is None:  # and accelerates as it does
            cfg = replace(cfg, accel_mps2=profile.geometry.max_accel_mps2)
        if cfg.slow_speed_mps is None:  # a quarter of this truck's nominal speed
            cfg = replace(cfg, slow_speed_mps=0.25 * profile.follower.nominal_speed_mps)
        self.safety = SafetyLayer(site, truck, cfg, expected_peers,
                                  road=lambda x, y: self.matcher.locate(x, y).distance_m)
        self.step_s = profile.step_s
        self.at_node_m = AT_NODE_UNITS * s
        self.hold_limit_m = HOLD_MAX_OFF_LINE_UNITS * s
        self.centres = [cell_centre_m(site, c) for c in range(site.graph.n_cells)]
        self.wide = (site.graph.capacity > 1).tolist()  # cells that hold several trucks
        self.stop = DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=True)
        start = site.node_index[site.starts[truck]]
        self.cell = start  # map-matched cell (OFF_MAP when off every flow line)
        self.move_from = self.move_to = start
        self.action = WAIT
        self.operating = False  # the safety layer has passed a command once: decisions may start
        self.task_done = False
        self.aborted_moves = 0  # moves stopped on the way because a peer got into their one-truck cell first
        self.holding = False  # the wait is a move held for a one-truck cell (decided so, or stopped on the way)
        self._held_for = -1  # ... that cell
        self.state_updates = 0  # broadcasts sent early, because speed or move had changed
        self.fw_status: FirmwareStatus | None = None
        self.fw_armed_seen = False
        self.behaviours: list[Behaviour] = [b(self) for b in BEHAVIOURS]
        self._by_type = {type(b): b for b in self.behaviours}
        self.hold = self.behaviour(HoldSpot)
        self._started = False
        self._force = False
        self._waiting_answer = False  # a request handed out, its decision not applied yet
        self._answer: Decision | None = None
        self._next: Decision | None = None  # decided on the approach to the move's target, to drive from there
        f = profile.follower
        self._ahead_m = f.nominal_speed_mps ** 2 / (2.0 * f.approach_decel_mps2) + f.stop_tol_m + AHEAD_EXTRA_UNITS * s
        g = site.graph
        self._service_cells = (g.load_cells | g.dump_cells).tolist()
        self._t_decision = -math.inf
        self._t_move = -math.inf
        self._blocked_since: float | None = None
        self._t_state = -math.inf
        self._t_arm = -math.inf
        self._sent_speed = 0.0  # what the last state broadcast said: speed and move
        self._sent_move = (-1, -1)
        self._state_speed_change = STATE_SPEED_CHANGE_FRACTION * profile.follower.nominal_speed_mps
        self._state_period = period_s(TruckState)
        self.sent = CommandHistory(profile.geometry)  # the drive commands sent, for the loop-delay compensation
        # the own loop's round trip beyond the usual (0 on a truck whose firmware answers within its period), as
        # the wheel speeds show it; the follower and the safety layer work from the pose predicted over it
        self.loop = LoopDelayEstimator(profile.geometry, period_s(DriveCommand))
        self.loop_delay_s = 0.0

    def behaviour(self, kind: type[B]) -> B:
        """This controller's instance of a behaviour of the table."""
        b = self._by_type[kind]
        assert isinstance(b, kind)
        return b

    @property
    def may_decide(self) -> bool:
        """Operating (the safety layer has passed a command) and the task not over."""
        return self.operating and not self.task_done

    # ------------------------------------------------------------------ inputs

    def start(self, now: float) -> None:
        """Place the pose filter at the truck's start pose (heading from the site, not a sensor)."""
        x, y, h = self.profile.start_pose(self.truck)
        self.pose.reset(now, x, y, h, sigma_xy_m=0.3 * self.site.scale_m, sigma_heading_rad=0.2)
        self.matcher.reset(self.cell)
        self._started = True

    def on_message(self, msg: Message, now: float) -> bool:
        """Feed one received message; returns True for an e-stop (which the caller may relay)."""
        if isinstance(msg, FirmwareStatus):
            if msg.truck == self.truck:
                self.fw_status = msg
                self.fw_armed_seen |= msg.armed
                self.pose.on_firmware(msg, now)
                self.loop.on_wheel_speed(now, msg.wheel_speed_mps)
                self.safety.on_firmware(msg, now)
        elif isinstance(msg, PositionFix):
            if msg.truck == self.truck:
                self.pose.on_fix(msg, now)
        elif isinstance(msg, TruckState):
            self.peers.on_state(msg, now)
        elif isinstance(msg, EStop):
            self.safety.on_estop(msg)
            return True
        return False

    def answer(self, decision: Decision) -> None:
        """The Decider's answer to the last request; applied at the next tick."""
        self._answer = decision

    def force_decision(self) -> None:
        """Ask for a decision at the next tick whatever the schedule says."""
        self._force = True

    # ------------------------------------------------------------------ the tick

    def tick(self, now: float) -> TickResult:
        if not self._started:
            self.start(now)
        if self._answer is not None:
            self._apply(self._answer)
        pose = self.pose
        pose.predict(now)
        x, y, h, _ = pose.pose
        match = self.matcher.match(x, y)
        self.cell = match.cell
        peers = self.peers.estimates(now)
        arm = self._arm_command(now)
        if self._next is not None and self.follower.arrived(x, y):
            self._start(self._next, x, y, h)
        request = None
        if self.may_decide and not self._waiting_answer:
            due = self._decision_cell(now, x, y, peers)
            if due is not None:
                request = DecisionRequest(now, due[0], x, y, h, tuple(peers), due[1])
                self._waiting_answer = True
        active = self.may_decide
        if active and not self.follower.waiting:
            self._recheck_hold(h, peers)
        own = OwnState.from_filter(pose, now, self.cell, self.move_from, self.move_to)
        if self.loop_delay_s > 0.0:  # steer and judge from where the commands in flight will have taken us
            px, py, ph, pv = self.sent.predict(own.x_m, own.y_m, own.heading_rad, own.speed_mps, now,
                                               self.loop_delay_s)
            own = replace(own, x_m=px, y_m=py, heading_rad=ph, speed_mps=pv)
            lead = 0.5 * self.loop_delay_s  # our command's way down: half the round trip
            peers = [replace(p, x_m=p.x_m + p.vx_mps * lead, y_m=p.y_m + p.vy_mps * lead) for p in peers]
        ctx = TickContext(now, own, match.distance_m, peers, active, active and not self.follower.waiting,
                          request is not None)
        winner: Behaviour | None = None
        proposed = self.stop
        for b in self.behaviours:
            if winner is not None:
                b.preempted()
                continue
            cmd = b.command(ctx)
            if cmd is not None:
                winner, proposed = b, cmd
        assert winner is not None  # the table ends with Stand
        decision = self.safety.check(now, own, peers, proposed)
        winner.ticks += 1
        winner.checked(ctx, decision)
        if not decision.vetoed:
            self.operating = True
        if ctx.moving and decision.vetoed:
            if self._blocked_since is None:
                self._blocked_since = now
        else:
            self._blocked_since = None
        drive, last = decision.command, self._last_drive
        self._last_drive = drive
        self.sent.add(now, drive)
        self.loop.on_command(now, drive)
        self.loop_delay_s = self.loop.delay_s
        slowed = (drive != proposed and last is not None and last.enable
                  and (not drive.enable or abs(drive.speed_mps) < abs(last.speed_mps) - 0.01))
        return TickResult(drive, decision, arm, self._state_due(now, x, y, h), request, winner.name,
                          proposed, SLOWED_COPIES if slowed else 1)

    def _apply(self, d: Decision) -> None:
        """Drive the decision from now on, from the pose it was taken at; one taken ahead, from the arrival."""
        self._answer, self._waiting_answer = None, False
        r = d.request
        if r.ahead and not d.done:
            self._next, self._t_decision = d, r.now
            go_on = 0.0 if d.held else self.follower.continues(d.action, CARRY_MAX_TURN_RAD)
            self.follower.carry_on(go_on)
            return
        if d.done:
            self.task_done = True
            self.hold.spot, self.holding = None, False
            self.follower.set_action(r.cell, d.action, r.heading_rad)
            self.action, self.move_from, self.move_to = d.action, r.cell, r.cell
            return
        self._start(d, r.x_m, r.y_m, r.heading_rad)
        self._t_decision = r.now

    def _start(self, d: Decision, x: float, y: float, h: float) -> None:
        """Start driving decision ``d`` from the pose ``(x, y, h)``."""
        self._next = None
        cell = d.request.cell
        self.hold.spot, self.holding, self._held_for = d.hold_spot, d.held, d.wanted
        previous = (self.move_from, self.move_to)
        target = self.follower.set_action(cell, d.action, h, x, y)
        self.action, self.move_from, self.move_to = d.action, cell, target
        if (cell, target) != previous:
            self._t_move = d.request.now
        self._blocked_since = None

    def _decision_cell(self, now: float, x: float, y: float, peers: list[PeerEstimate]) -> tuple[int, bool] | None:
        """The cell to decide in if a decision is due now, and whether it is taken ahead (for the move's target,
        on the approach to it, unless a service may start there, which needs the truck standing at the node);
        else None. A decision for the cell the truck is in drops one taken ahead."""
        if self._force and self.cell != OFF_MAP:
            self._force, self._next = False, None
            return self.cell, False
        f = self.follower
        since = now - self._t_decision
        if f.waiting:
            # a move held for a one-truck cell goes as soon as the cell clears: the environment would have let it
            cleared = (self.holding and since >= HELD_RECHECK_STEPS * self.step_s
                       and not held(self.site, self.truck, self.move_from, self._held_for, peers))
            return (self.cell, False) if (since >= self.step_s or cleared) and self.cell != OFF_MAP else None
        blocked = self._blocked_since is not None and now - self._blocked_since >= self.step_s
        stuck = now - self._t_move >= STUCK_STEPS * self.step_s
        if (blocked or stuck) and since >= self.step_s and self.cell != OFF_MAP:
            self._next = None
            return self.cell, False
        if self._next is not None:
            return None
        if f.arrived(x, y):
            return f.target_cell, False
        if not self._service_cells[f.target_cell] and f.setpoint(x, y).remaining_m <= self._ahead_m:
            return f.target_cell, True
        return None

    def _recheck_hold(self, h: float, peers: list[PeerEstimate]) -> None:
        """Mid-move into a one-truck cell, before entering it: if a peer is now in it (and not leaving away
        from us), the move becomes the wait it would have been (:mod:`onboard.decider.capacity_hold`)."""
        frm, to = self.move_from, self.move_to
        if self.cell == to or not occupied(self.site, frm, to, peers):
            return
        self.aborted_moves += 1
        self.holding, self._held_for, self._next = True, to, None
        self.hold.spot = hold_spot(self.site, self.follower, frm, to)
        self.follower.set_action(frm, WAIT, h)
        self.action, self.move_to = WAIT, frm

    def _arm_command(self, now: float) -> ArmCommand | None:
        """Ask the firmware to arm (1 Hz) until it first reports armed; enable our own gate once it has.
        After that an operator's disarm stands: the runtime does not re-arm a firmware that was disarmed."""
        if not self.safety.armed and self.fw_armed_seen and self.pose.initialized:
            self.safety.arm()
        if self.fw_armed_seen or now - self._t_arm < ARM_PERIOD_S:
            return None
        self._t_arm = now
        return ArmCommand(truck=self.truck, arm=True)

    def _state_due(self, now: float, x: float, y: float, h: float) -> TruckState | None:
        """The state broadcast, when due: every period, or early when the speed or the move has changed
        (the peers' filters extrapolate the last one; a truck that starts a full-speed reverse would
        otherwise close 0.3 m at speed-up 6 before its next periodic broadcast showed it moving)."""
        if not self.pose.initialized:
            return None
        v, move = self.pose.pose[3], (self.move_from, self.move_to)
        if now - self._t_state < self._state_period - STATE_PERIOD_SLACK_S:
            if abs(v - self._sent_speed) < self._state_speed_change and move == self._sent_move:
                return None
            self.state_updates += 1
        self._t_state, self._sent_speed, self._sent_move = now, v, move
        task = self.task
        return TruckState(truck=self.truck, x_m=x, y_m=y, heading_rad=h, speed_mps=v, cell=max(self.move_from, 0),
                          loaded=task.loaded, in_service=task.in_service, delivered=task.delivered, action=self.action)

