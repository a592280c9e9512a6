"""One truck's control logic, clock-free and link-free: :class:`TruckRuntime`.

Messages go in through :meth:`~TruckRuntime.on_message`; :meth:`~TruckRuntime.tick` (50 Hz) predicts the
pose filter, map-matches, takes a decision when one is due, turns the current move into a pure-pursuit
command, runs it through the safety layer and says what to send. :mod:`onboard.runtime` is the process
around it (bundle, links, clock).

When a decision is due (DESIGN.md: one per decision step, the time to cover one map unit at
nominal speed): on arriving at the target cell; every step while waiting (and while in service
at the excavator or the fill area, which is a wait); and when a move has been vetoed for a whole
step — the environment's "a blocked move is a wait", after which the truck decides again. The
observation is :class:`onboard.observation.TruckObservation` of its own decision cell and load
belief (:mod:`onboard.task_belief`), its peers' broadcast cells and loads, and the loads
remaining from everyone's broadcast ``delivered`` counts. Once no load remains the truck holds.
A chosen move into a one-truck cell that a peer occupies waits (:mod:`onboard.capacity_hold`; checked again
every tick until the truck is in), a waiting truck stands on its own lane's waiting spot and makes way for a
peer that is trying to move past it, and
where a cell holds several trucks each keeps right of the flow line (:mod:`onboard.drive_profile`):
the environment's cells made physical.

This is the decision path :mod:`setup` compiles with mypyc for a truck's install (``COOPHAUL_COMPILE``),
with the modules it calls; the same source runs interpreted everywhere else.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from onboard.actions import WAIT, next_cell
from onboard.capacity_hold import approach, held, hold_spot, make_way, occupied
from onboard.control import cell_centre_m
from onboard.drive_profile import DriveProfile
from onboard.errors import CoophaulError
from onboard.estimation import PeerEstimate, PeerTracker, PoseFilter
from onboard.mapmatch import OFF_MAP, MapMatcher
from onboard.messages import (
    ArmCommand,
    DriveCommand,
    EStop,
    FirmwareStatus,
    Message,
    PositionFix,
    TruckState,
    period_s,
)
from onboard.observation import TruckObservation, site_obs_dim
from onboard.runtime_stats import DecisionSplit, Samples
from onboard.safety import OwnState, SafetyConfig, SafetyDecision, SafetyLayer, Veto
from onboard.site import Site
from onboard.standoff import (
    ESCAPE_AFTER_STEPS,
    ESCAPE_EXTRA_M,
    clear_path_command,
    close_peers,
    distance_to_path,
    escape_command,
    road_return_command,
)
from onboard.standstill import StandstillBreaker
from onboard.task_belief import TaskBelief

# Distances in map units (scaled by the site's scale_m).
OFF_MAP_UNITS = 0.8  # a truck keeping right at a junction stands 0.4 units off the line, plus estimate noise
AT_NODE_UNITS = 0.3  # "standing at the node": close enough for the excavator to load it
STILL_AT_NODE_UNITS = 0.4  # ... and, once in service, still there (a margin for estimate noise at the edge)
STUCK_STEPS = 6.0  # a move that has not arrived after this many steps is re-decided from where the truck is
FORESIGHT_SPEED_FACTOR = 2.0  # decision_ahead: a truck may cover twice what its estimated speed says by the tick
HOLD_MAX_OFF_LINE_UNITS = 0.7  # a truck drives to its waiting spot only while this close to a flow line
MAKE_WAY_EXTRA_M = 0.2  # a waiting truck makes way for a moving peer closer than min separation + this
MAKE_WAY_LOOK_M = 0.15  # ... as long as the point this far along its way out is still on the road
RETURN_UNTIL_UNITS = 0.5  # a truck that left the map drives back until this close to a flow line
ARM_PERIOD_S = period_s(ArmCommand)
# A state broadcast goes out at its 10 Hz, and at once (at most one a tick) when what the peers extrapolate
# from the last one has gone wrong: the speed has changed by this fraction of nominal, or the move has.
STATE_SPEED_CHANGE_FRACTION = 0.2
STATE_PERIOD_SLACK_S = 0.005  # due this much early, so a tick a little early (or float rounding) keeps it at 10 Hz


class Actor(Protocol):
    """What the runtime needs of a policy: the greedy action for one observation."""

    def act(self, obs: np.ndarray) -> int: ...


@dataclass(slots=True, init=False)  # not frozen, its __init__ written out: built every tick (onboard.messages)
class TickResult:
    """What one control tick wants sent, and what it decided."""

    drive: DriveCommand  # to the firmware, every tick
    decision: SafetyDecision
    arm: ArmCommand | None  # to the firmware, when due
    state: TruckState | None  # to the peers, when due
    decided: bool  # a decision step was taken this tick
    event: str | None  # "loaded" / "dumped" / "done" when the task belief changed

    def __init__(self, drive: DriveCommand, decision: SafetyDecision, arm: ArmCommand | None, state: TruckState | None,
                 decided: bool, event: str | None) -> None:
        self.drive = drive
        self.decision = decision
        self.arm = arm
        self.state = state
        self.decided = decided
        self.event = event


class TruckRuntime:
    """One truck's control logic, clock-free and link-free."""

    def __init__(
        self,
        site: Site,
        truck: int,
        actor: Actor,
        profile: DriveProfile | None = None,
        *,
        expected_peers: Sequence[int] | None = None,
        safety_config: SafetyConfig | None = None,
    ) -> None:
        if not 0 <= truck < site.n_trucks:
            raise CoophaulError(f"--truck: {truck} is not a truck of site {site.name!r} (0..{site.n_trucks - 1})")
        self.site = site
        self.truck = truck
        self.actor = actor
        self.profile = profile or DriveProfile(site)
        s = site.scale_m
        self.pose = PoseFilter()
        self.peers = PeerTracker(truck)
        self.matcher = MapMatcher(site, off_map_m=OFF_MAP_UNITS * s)
        self.follower = self.profile.make_follower(truck)
        safety_config = safety_config or SafetyConfig()
        if safety_config.brake_mps2 is None:  # brake as this truck brakes (its drive profile)
            safety_config = replace(safety_config, brake_mps2=self.profile.geometry.max_brake_mps2)
        if safety_config.accel_mps2 is None:  # and accelerates as it does
            safety_config = replace(safety_config, accel_mps2=self.profile.geometry.max_accel_mps2)
        if safety_config.slow_speed_mps is None:  # a quarter of this truck's nominal speed
            safety_config = replace(safety_config, slow_speed_mps=0.25 * self.profile.follower.nominal_speed_mps)
        self.safety = SafetyLayer(site, truck, safety_config, expected_peers,
                                  road=lambda x, y: self.matcher.locate(x, y).distance_m)
        self.task = TaskBelief()
        self.step_s = self.profile.step_s
        self._at_node_m = AT_NODE_UNITS * s
        self._still_at_node_m = STILL_AT_NODE_UNITS * s
        start = site.node_index[site.starts[truck]]
        self._start_cells = [site.node_index[site.starts[p]] for p in range(site.n_trucks)]
        self._centres = [cell_centre_m(site, c) for c in range(site.graph.n_cells)]
        self.cell = start  # map-matched cell (OFF_MAP when off every flow line)
        self.move_from = self.move_to = start
        self.action = WAIT
        self.decisions = 0
        self.holds = 0  # decisions whose move waited for a one-truck cell to clear
        self.aborted_moves = 0  # of those, moves stopped on the way because a peer got into the cell first
        self._hold_limit_m = HOLD_MAX_OFF_LINE_UNITS * site.scale_m
        self._wide = (site.graph.capacity > 1).tolist()  # cells that hold several trucks
        self._make_way_m = self.safety.config.min_separation_m + MAKE_WAY_EXTRA_M
        self.made_way_ticks = 0  # ticks a waiting truck spent moving out of a peer's way
        self.off_path_ticks = 0  # ... of them, swinging off its path on an arc
        self._n_cells = site.graph.n_cells
        self._escape_clear_m = self.safety.config.min_separation_m + ESCAPE_EXTRA_M
        self._escaping = False  # backing out of a standoff (onboard.standoff)
        self._separation_since: float | None = None  # our move vetoed for minimum separation alone since
        self.escapes = 0  # standoffs backed out of
        self.escape_ticks = 0  # ticks spent doing it
        self.road_return_ticks = 0  # ticks spent driving back onto the road from off the map
        self._road_back: DriveCommand | None = None  # the arc driven back towards the road, while off the map
        self._off_map = False  # off the map at the last tick (while operating)
        self._return_until_m = RETURN_UNTIL_UNITS * s
        self._hold_spot: tuple[float, float] | None = None
        g = site.graph
        self._load_cells, self._dump_cells = g.load_cells.tolist(), g.dump_cells.tolist()
        self._settle_until_m = self.follower.config.arrive_tol_m
        self._settling = False  # driving onto the centre of a service node where our service is due
        self.settle_ticks = 0  # ticks spent doing it
        self.decisions_at_done: int | None = None
        self.task_done = False
        self.operating = False  # the safety layer has passed a command once: decisions may start
        self.fw_status: FirmwareStatus | None = None
        self.fw_armed_seen = False
        self.decision_us = Samples()
        self.decision_split: DecisionSplit | None = DecisionSplit()  # where each decision's time went
        self._started = False
        self._force = False
        self._t_decision = -math.inf
        self._t_move = -math.inf
        self._blocked_since: float | None = None
        self._t_state = -math.inf
        self._sent_speed = 0.0  # what the last state broadcast said: speed and move
        self._sent_move = (-1, -1)
        self._state_speed_change = STATE_SPEED_CHANGE_FRACTION * self.profile.follower.nominal_speed_mps
        self.state_updates = 0  # broadcasts sent early, because speed or move had changed
        self._t_arm = -math.inf
        self._state_period = period_s(TruckState)
        self._cells = [0] * site.n_trucks
        self._loaded = [False] * site.n_trucks
        self._service = [False] * site.n_trucks
        # Built in place, straight into the actor's bound input where it has one (OnnxActor does).
        bound = getattr(actor, "input", None)
        fits = isinstance(bound, np.ndarray) and bound.shape == (site_obs_dim(site),) and bound.dtype == np.float32
        self._obs = TruckObservation(truck, site.n_trucks, site.graph.n_cells, site.task.target_loads,
                                     out=bound if fits else None)
        self._stop = DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=True)
        self.standstill = StandstillBreaker(truck)  # onboard.standstill: out of a wait the policy would keep
        self._probs = getattr(actor, "probs", None)

    @property
    def may_decide(self) -> bool:
        """Whether a decision can come at a tick: operating (the safety layer has passed a command) and the task
        not over. The loop rehearses a decision before each tick only then (:mod:`onboard.rehearsal`)."""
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

    # ------------------------------------------------------------------ the tick

    def tick(self, now: float) -> TickResult:
        if not self._started:
            self.start(now)
        pose = self.pose
        pose.predict(now)
        x, y, h, _ = pose.pose
        match = self.matcher.match(x, y)
        self.cell = match.cell
        peers = self.peers.estimates(now)
        arm = self._arm_command(now)

        decided, event = False, None
        if self.operating and not self.task_done:
            c = self._decision_cell(now, x, y)
            if c is not None:
                split = self.decision_split
                before = DecisionSplit.mark() if split is not None else None
                t0 = time.perf_counter()
                event = self._decide(now, c, x, y, h, peers)
                wall_us = (time.perf_counter() - t0) * 1e6
                self.decision_us.add(wall_us)
                if split is not None and before is not None:
                    split.add(before, DecisionSplit.mark(), wall_us)
                decided = True

        if self.operating and not self.task_done and not self.follower.waiting:
            self._recheck_hold(h, peers)
        moving = self.operating and not self.task_done and not self.follower.waiting
        own = OwnState.from_filter(pose, now, self.cell, self.move_from, self.move_to)
        back = self._road_return(own, match.distance_m) if self.operating and not self.task_done else None
        if back is not None:  # off the map: back onto the road first, slowly, whatever the move or the wait
            proposed = back
        elif moving:
            proposed = self.follower.command(x, y, h)
        else:
            proposed = self._waiting_command(own, match.distance_m, peers)
        decision = self.safety.check(now, own, peers, proposed)
        if moving and back is None:
            escape = self._standoff_command(now, own, peers, decision)
        else:
            escape = None
            self._end_escape()
        if escape is not None:
            decision = self.safety.check(now, own, peers, escape)
        if not decision.vetoed:
            self.operating = True
        if moving and decision.vetoed:
            if self._blocked_since is None:
                self._blocked_since = now
        else:
            self._blocked_since = None
        return TickResult(decision.command, decision, arm, self._state_due(now, x, y, h), decided, event)

    def _waiting_command(self, own: OwnState, off_line_m: float, peers: list[PeerEstimate]) -> DriveCommand:
        """What a truck that is not on a move does: onto the centre of a service node it is waiting to be served
        at (:meth:`_settle_command`); else make way for a moving peer, else go to its waiting spot, else stand.
        Those two it may do only where it stays on the road, and never in service or in a one-truck cell."""
        x, y, h = own.x_m, own.y_m, own.heading_rad
        settle = self._settle_command(x, y, h)
        if settle is not None:
            return settle
        may_shift = (self.operating and not self.task_done and not self.task.in_service and self.cell >= 0
                     and self._wide[self.cell] and off_line_m <= self._hold_limit_m)
        if not may_shift:
            return self._stop
        room = make_way(self.truck, x, y, h, peers, self.follower.config, self._make_way_m)
        if room is not None:
            self.made_way_ticks += 1
            off_path = self._off_path_command(own, peers)
            if off_path is not None:
                return off_path
            if room.speed_mps != 0.0:  # only while the way out stays on the road
                ahead = math.copysign(MAKE_WAY_LOOK_M, room.speed_mps)
                out = self.matcher.locate(x + ahead * math.cos(h), y + ahead * math.sin(h))
                if out.distance_m > self._hold_limit_m:
                    return self._stop
            return room
        if self._hold_spot is not None:
            return approach(self.truck, x, y, h, self._hold_spot, self.follower.config, self.follower.geometry)
        return self._stop

    def _off_path_command(self, own: OwnState, peers: list[PeerEstimate]) -> DriveCommand | None:
        """Making way while standing in a moving peer's way (within the make-way distance of its path: its
        position, then the segment of its broadcast move): the slow arc that takes us farthest off that path
        (:func:`onboard.standoff.clear_path_command`), or None to make way straight, as before."""
        x, y = own.x_m, own.y_m
        near = [(math.hypot(x - p.x_m, y - p.y_m), i) for i, p in enumerate(peers)
                if not p.stale and p.truck != self.truck and p.state.action != WAIT
                and 0 <= p.state.cell < self._n_cells]
        d, i = min(near, default=(math.inf, -1))
        if d >= self._make_way_m:
            return None
        p = peers[i]
        target = next_cell(self.site.graph.exits, p.state.cell, p.state.action)
        path = [(p.x_m, p.y_m), *self.follower.segment_endpoints(p.state.cell, target)]
        if distance_to_path(x, y, path) >= self._make_way_m:
            return None
        cmd = clear_path_command(self.truck, own, path, self.safety, self.matcher, self.follower.config,
                                 self.follower.geometry, self._hold_limit_m)
        if cmd is not None:
            self.off_path_ticks += 1
        return cmd

    def _settle_command(self, x: float, y: float, h: float) -> DriveCommand | None:
        """Waiting in a service node's cell where our service is due (empty at the excavator, loaded at the
        fill) but farther than ``AT_NODE_UNITS`` from its centre, where no service starts: slowly onto the
        centre, until within the follower's arrival tolerance (:func:`onboard.capacity_hold.approach`; a centre
        inside the truck's turning circle, straight out along its heading first).

        A move may end up to ``lateral_tol_m`` (0.4 units) off the line, and a move re-decided on the way
        out of the node leaves the truck wherever it stopped: waiting there, a truck whose policy waits to be
        served stood for good (and the world, whose service radius is wider, may serve it meanwhile while
        the truck's own belief never does)."""
        cell = self.cell
        due = (cell >= 0 and self.operating and not self.task_done and not self.task.in_service
               and (self._dump_cells[cell] if self.task.loaded else self._load_cells[cell]))
        if not due:
            self._settling = False
            return None
        cx, cy = self._centres[cell]
        d = math.hypot(x - cx, y - cy)
        if d > self._at_node_m:
            self._settling = True
        elif d <= self._settle_until_m:
            self._settling = False
        if not self._settling:
            return None
        self.settle_ticks += 1
        return approach(self.truck, x, y, h, (cx, cy), self.follower.config, self.follower.geometry, clear_lock=True)

    def _road_return(self, own: OwnState, off_line_m: float) -> DriveCommand | None:
        """Off the map, the slow arc back towards the road (:func:`onboard.standoff.road_return_command`),
        keeping the one it drove last while that still comes nearer; None on the map or with no way back."""
        # off the map, and until well back on the road (not just over the map's edge, where the move's own
        # pursuit, reversing on full lock, took a truck straight back off it)
        if self.cell != OFF_MAP and not (self._off_map and off_line_m > self._return_until_m):
            if self._off_map:  # back on the road: the move was chosen where the truck no longer is, decide anew
                self._off_map, self._force = False, True
                self.follower.reconsider_gear()  # and its gear: the same move may now need the other one
            self._road_back = None
            return None
        self._off_map = True
        back = road_return_command(self.truck, own, self.safety, self.follower.config, self.follower.geometry,
                                   prefer=self._road_back)
        self._road_back = back
        if back is not None:
            self.road_return_ticks += 1
        return back

    def _standoff_command(self, now: float, own: OwnState, peers: list[PeerEstimate],
                          decision: SafetyDecision) -> DriveCommand | None:
        """A move vetoed for minimum separation alone for a step backs out of the standoff
        (:mod:`onboard.standoff`): the escape arc for this tick, or None to follow the move."""
        if not self._escaping:
            if decision.reasons != (Veto.MIN_SEPARATION,):
                self._separation_since = None
                return None
            if self._separation_since is None:
                self._separation_since = now
            if now - self._separation_since < ESCAPE_AFTER_STEPS * self.step_s:
                return None
        close = close_peers(own, peers, self.truck, self._escape_clear_m)
        cmd = escape_command(self.truck, own, close, self.safety, self.matcher, self.follower.config,
                             self.follower.geometry, self._hold_limit_m) if close else None
        if cmd is None:
            self._end_escape()
            return None
        if not self._escaping:
            self._escaping = True
            self.escapes += 1
        self.escape_ticks += 1
        return cmd

    def _end_escape(self) -> None:
        self._escaping = False
        self._separation_since = None

    def _recheck_hold(self, h: float, peers: list[PeerEstimate]) -> None:
        """Mid-move into a one-truck cell, before entering it: if a peer is now in it (and not leaving away
        from us), the move becomes the wait it would have been (:mod:`onboard.capacity_hold`)."""
        frm, to = self.move_from, self.move_to
        if self.cell == to or not occupied(self.site, frm, to, peers):
            return
        self.holds += 1
        self.aborted_moves += 1
        self._hold_spot = hold_spot(self.site, self.follower, frm, to)
        self.follower.set_action(frm, WAIT, h)
        self.action, self.move_to = WAIT, frm

    def _arm_command(self, now: float) -> ArmCommand | None:
        """Ask the firmware to arm (1 Hz) until it first reports armed; enable our own gate once it has.

        After that an operator's disarm stands: the runtime does not re-arm a firmware that was disarmed.
        """
        if not self.safety.armed and self.fw_armed_seen and self.pose.initialized:
            self.safety.arm()
        if self.fw_armed_seen or now - self._t_arm < ARM_PERIOD_S:
            return None
        self._t_arm = now
        return ArmCommand(truck=self.truck, arm=True)

    def force_decision(self) -> None:
        """Take a decision at the next tick whatever the schedule says (the bench times decisions with it)."""
        self._force = True

    def decision_ahead(self, t: float) -> bool:
        """Whether a tick at ``t`` (the next one) may take a decision, foreseen from the last tick: a wait or a
        hold whose step is over by then, or the move's target within reach of the estimated speed
        (:data:`FORESIGHT_SPEED_FACTOR`). The loop wakes earlier before such a tick (``--decision-spin-ms``), so
        that a wake-up the host makes late still leaves time to rehearse the decision. A guess, changing nothing:
        a foreseen tick may not decide, and a decision not foreseen has the ordinary margin."""
        if not (self._started and self.may_decide):
            return False
        if self._force and self.cell != OFF_MAP:
            return True
        x, y, _, v = self.pose.pose
        reach_m = abs(v) * max(t - self.pose.time, 0.0) * FORESIGHT_SPEED_FACTOR
        return self._decision_due(t, x, y, reach_m) is not None

    def _decision_cell(self, now: float, x: float, y: float) -> int | None:
        """The cell to decide in if a decision is due now, else None."""
        if self._force and self.cell != OFF_MAP:
            self._force = False
            return self.cell
        return self._decision_due(now, x, y, 0.0)

    def _decision_due(self, t: float, x: float, y: float, reach_m: float) -> int | None:
        """The schedule's part of :meth:`_decision_cell` at time ``t``, the truck at ``(x, y)`` and arriving within
        ``reach_m`` more travel; reads the runtime, changes nothing."""
        f = self.follower
        since = t - self._t_decision
        if f.waiting:
            return self.cell if since >= self.step_s and self.cell != OFF_MAP else None
        if f.arrived(x, y, reach_m):
            return f.target_cell
        blocked = self._blocked_since is not None and t - self._blocked_since >= self.step_s
        stuck = t - self._t_move >= STUCK_STEPS * self.step_s
        if (blocked or stuck) and since >= self.step_s and self.cell != OFF_MAP:
            return self.cell
        return None

    def _decide(self, now: float, cell: int, x: float, y: float, h: float, peers: list[PeerEstimate]) -> str | None:
        cx, cy = self._centres[cell]
        at_node_m = self._still_at_node_m if self.task.in_service else self._at_node_m
        event = self.task.on_decision(self.site, cell, math.hypot(x - cx, y - cy) <= at_node_m)
        remaining = self.site.task.target_loads - self.task.delivered
        cells, loaded, service = self._cells, self._loaded, self._service
        n_trucks = len(cells)
        for i in range(n_trucks):
            cells[i], loaded[i], service[i] = self._start_cells[i], False, False  # not heard yet: at its start
        n_cells = self.site.graph.n_cells
        for p in peers:
            s = p.state
            if 0 <= s.truck < n_trucks and 0 <= s.cell < n_cells:
                cells[s.truck], loaded[s.truck], service[s.truck] = s.cell, s.loaded, s.in_service
                remaining -= s.delivered
        if remaining <= 0:
            # The task is over: the environment would have ended the episode before this step.
            self.task_done = True
            self.decisions_at_done = self.decisions
            self.action = WAIT
            self.follower.set_action(cell, WAIT, h)
            self.move_from = self.move_to = cell
            return "done"
        cells[self.truck], loaded[self.truck], service[self.truck] = cell, self.task.loaded, self.task.in_service
        obs = self._obs.build(cells, loaded, service, remaining)
        action = WAIT if self.task.in_service else int(self.actor.act(obs))
        wanted = self.follower.target_of(cell, action)
        hold = wanted != cell and held(self.site, self.truck, cell, wanted, peers)
        if not self.task.in_service:  # a wait, or a move that must wait, on an unchanging observation: a draw
            drawn = self.standstill.choose(obs, action, wanted == cell or hold, self._probs)
            if drawn != action:
                action, wanted = drawn, self.follower.target_of(cell, drawn)
                hold = wanted != cell and held(self.site, self.truck, cell, wanted, peers)
        self._hold_spot = None
        if hold:
            action = WAIT
            self.holds += 1
            self._hold_spot = hold_spot(self.site, self.follower, cell, wanted)
        previous = (self.move_from, self.move_to)
        target = self.follower.set_action(cell, action, h, x, y)
        self.action, self.move_from, self.move_to = action, cell, target
        if (cell, target) != previous:
            self._t_move = now
        self.decisions += 1
        self._t_decision = now
        self._blocked_since = None
        return event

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
        return TruckState(
            truck=self.truck,
            x_m=x,
            y_m=y,
            heading_rad=h,
            speed_mps=v,
            cell=max(self.move_from, 0),
            loaded=self.task.loaded,
            in_service=self.task.in_service,
            delivered=self.task.delivered,
            action=self.action,
        )
