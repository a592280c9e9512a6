"""The Controller's behaviours, in one table ordered by priority: :data:`BEHAVIOURS`.

Every tick the Controller asks the behaviours in order, and the first that proposes a command drives this
tick (as ArduPilot Rover orders its failsafes above its modes); the safety layer then checks that command.
Each behaviour owns its state. Those below the one that drove are told so (:meth:`Behaviour.preempted`),
which ends whatever they were doing.

1. **road-return** — off the map: the slow arc back onto the road, whatever the move or the wait.
2. **standoff-escape** — on a move the safety layer has vetoed for minimum separation alone for a decision step:
   back out of the standoff (:mod:`onboard.control.standoff`) until the nearest peer is clear.
3. **move** — on a move: pure pursuit along the move's flow line (:mod:`onboard.control.pursuit`); arrived,
   and the decision of what next not taken yet, stand.
4. **settle** — waiting in a service node's cell where the truck's service is due but off its centre: onto
   the centre, where the service starts.
5. **make-way** — waiting in a wide cell, a moving peer close: out of its way, off its path where an arc does
   that, else straight, while the way out stays on the road.
6. **hold-spot** — waiting for a one-truck cell to clear (:mod:`onboard.decider.capacity_hold`): onto the waiting spot
   of its own lane.
7. **stand** — otherwise: stand still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from onboard.contract.actions import WAIT, next_cell
from onboard.contract.messages import DriveCommand
from onboard.control.safety import OwnState, SafetyDecision, Veto
from onboard.control.standoff import (
    ESCAPE_AFTER_STEPS,
    ESCAPE_EXTRA_M,
    clear_path_command,
    close_peers,
    distance_to_path,
    escape_command,
    road_return_command,
)
from onboard.decider.capacity_hold import approach, make_way
from onboard.estimation.filters import PeerEstimate
from onboard.estimation.mapmatch import OFF_MAP

if TYPE_CHECKING:
    from onboard.control.controller import Controller

MAKE_WAY_EXTRA_M = 0.2  # a waiting truck makes way for a moving peer closer than min separation + this
MAKE_WAY_LOOK_M = 0.15  # ... as long as the point this far along its way out is still on the road
RETURN_UNTIL_UNITS = 0.5  # a truck that left the map drives back until this close to a flow line
STANDOFF_VETOES = frozenset({Veto.MIN_SEPARATION, Veto.PEER_STALE})  # a standoff goes on under these (StandoffEscape)


@dataclass(slots=True)
class TickContext:
    """What every behaviour reads at one tick."""

    now: float
    own: OwnState
    off_line_m: float  # distance to the nearest flow line
    peers: list[PeerEstimate]
    active: bool  # operating and the task not over
    moving: bool  # ... and on a move
    deciding: bool  # this tick asked for a decision (it drives from the next tick)


class Behaviour:
    """One entry of the table: a command for this tick, or None to leave it to the next entry."""

    name = ""

    def __init__(self, ctl: Controller) -> None:
        self.ctl = ctl
        self.ticks = 0  # ticks this behaviour drove

    def command(self, ctx: TickContext) -> DriveCommand | None:
        raise NotImplementedError

    def preempted(self) -> None:
        """A behaviour above this one drove this tick."""

    def checked(self, ctx: TickContext, decision: SafetyDecision) -> None:
        """What the safety layer made of the command this behaviour proposed this tick."""


class RoadReturn(Behaviour):
    """Off the map, and until well back on the road (not just over the map's edge, where the move's own pursuit,
    reversing on full lock, took a truck straight back off it): the slow arc back towards the road, keeping the
    one it drove last while that still comes nearer (:func:`onboard.control.standoff.road_return_command`)."""

    name = "road-return"

    def __init__(self, ctl: Controller) -> None:
        super().__init__(ctl)
        self.off_map = False
        self.arc: DriveCommand | None = None
        self._until_m = RETURN_UNTIL_UNITS * ctl.site.scale_m

    def command(self, ctx: TickContext) -> DriveCommand | None:
        if not ctx.active:
            return None
        ctl = self.ctl
        if ctl.cell != OFF_MAP and not (self.off_map and ctx.off_line_m > self._until_m):
            if self.off_map:  # back on the road: the move was chosen where the truck no longer is, decide anew
                self.off_map = False
                ctl.force_decision()
                ctl.follower.reconsider_gear()  # and its gear: the same move may now need the other one
            self.arc = None
            return None
        self.off_map = True
        self.arc = road_return_command(ctl.truck, ctx.own, ctl.safety, ctl.follower.config, ctl.follower.geometry,
                                       prefer=self.arc)
        return self.arc


class StandoffEscape(Behaviour):
    """A move the safety layer vetoed for minimum separation alone for
    :data:`~onboard.control.standoff.ESCAPE_AFTER_STEPS`
    decision steps backs out of the standoff, until the nearest peer is ``ESCAPE_EXTRA_M`` past the separation.
    A close peer that goes stale meanwhile (lost messages) holds the standoff where it is, neither over nor begun
    again: under loss a peer is stale for a few periods every second or so, more often than a step at the RC
    truck's own speed, and a standoff that began anew each time would never be backed out of."""

    name = "standoff-escape"

    def __init__(self, ctl: Controller) -> None:
        super().__init__(ctl)
        self.escaping = False
        self.vetoed_since: float | None = None  # the move vetoed for minimum separation alone since
        self.escapes = 0  # standoffs backed out of
        self._after_s = ESCAPE_AFTER_STEPS * ctl.step_s
        self._clear_m = ctl.safety.config.min_separation_m + ESCAPE_EXTRA_M

    def command(self, ctx: TickContext) -> DriveCommand | None:
        if not ctx.moving:
            self.preempted()
            return None
        since = self.vetoed_since
        if not self.escaping and (since is None or ctx.now - since < self._after_s):
            return None
        ctl = self.ctl
        close = close_peers(ctx.own, ctx.peers, ctl.truck, self._clear_m)
        if not close and self.escaping and close_peers(ctx.own, ctx.peers, ctl.truck, self._clear_m, stale=True):
            return None  # the peer it backs away from is stale for now: braked for it meanwhile, and on after
        cmd = escape_command(ctl.truck, ctx.own, close, ctl.safety, ctl.matcher, ctl.follower.config,
                             ctl.follower.geometry, ctl.hold_limit_m) if close else None
        if cmd is None:
            self.preempted()
            return None
        if not self.escaping:
            self.escaping = True
            self.escapes += 1
        return cmd

    def preempted(self) -> None:
        self.escaping = False
        self.vetoed_since = None

    def watch(self, now: float, decision: SafetyDecision) -> None:
        """The move's own command and what the safety layer made of it (:class:`Move` reports it). The standoff
        lasts from a veto for minimum separation alone until the move goes, or is vetoed for something else; a
        peer that is stale for a moment (a message or two lost) ends nothing, as its gap is still to be opened."""
        reasons = decision.reasons
        if not reasons or not STANDOFF_VETOES.issuperset(reasons):
            self.vetoed_since = None
        elif self.vetoed_since is None and reasons == (Veto.MIN_SEPARATION,):
            self.vetoed_since = now


class Move(Behaviour):
    """On a move: the pure-pursuit command along its flow line."""

    name = "move"

    def command(self, ctx: TickContext) -> DriveCommand | None:
        if not ctx.moving:
            return None
        own, follower = ctx.own, self.ctl.follower
        if ctx.deciding and follower.arrived(own.x_m, own.y_m):  # the move is over: stand for the next one
            return self.ctl.stop
        return follower.command(own.x_m, own.y_m, own.heading_rad)

    def checked(self, ctx: TickContext, decision: SafetyDecision) -> None:
        self.ctl.behaviour(StandoffEscape).watch(ctx.now, decision)


class Settle(Behaviour):
    """Waiting in a service node's cell where its service is due (empty at the excavator, loaded at the fill) but
    farther than the at-node distance from its centre, where no service starts: slowly onto the centre, until
    within the follower's arrival tolerance (:func:`onboard.decider.capacity_hold.approach`; a centre inside the truck's
    turning circle, straight out along its heading first). A move may end up to ``lateral_tol_m`` off the line,
    and a move re-decided on the way out of the node leaves the truck wherever it stopped: waiting there, a truck
    whose policy waits to be served would stand for good. A truck close enough to be served stands at a tick
    that asks for a decision: that decision starts the service."""

    name = "settle"

    def __init__(self, ctl: Controller) -> None:
        super().__init__(ctl)
        self.settling = False
        g = ctl.site.graph
        self._load_cells, self._dump_cells = g.load_cells.tolist(), g.dump_cells.tolist()
        self._until_m = ctl.follower.config.arrive_tol_m

    def command(self, ctx: TickContext) -> DriveCommand | None:
        if ctx.moving:
            return None
        ctl, cell, task = self.ctl, self.ctl.cell, self.ctl.task
        due = (cell >= 0 and ctx.active and not task.in_service
               and (self._dump_cells[cell] if task.loaded else self._load_cells[cell]))
        if not due:
            self.settling = False
            return None
        own = ctx.own
        cx, cy = ctl.centres[cell]
        d = math.hypot(own.x_m - cx, own.y_m - cy)
        if d > ctl.at_node_m:
            self.settling = True
        elif d <= self._until_m or ctx.deciding:  # close enough for the service the decision now starts
            self.settling = False
        if not self.settling:
            return None
        return approach(ctl.truck, own.x_m, own.y_m, own.heading_rad, (cx, cy), ctl.follower.config,
                        ctl.follower.geometry, clear_lock=True)

    def preempted(self) -> None:
        self.settling = False


def may_shift(ctl: Controller, ctx: TickContext) -> bool:
    """Whether a waiting truck may leave the spot it stands on: not in service, on the road, in a wide cell."""
    return (ctx.active and not ctx.moving and not ctl.task.in_service and ctl.cell >= 0 and ctl.wide[ctl.cell]
            and ctx.off_line_m <= ctl.hold_limit_m)


class MakeWay(Behaviour):
    """Waiting in a wide cell, a moving peer within the minimum separation plus :data:`MAKE_WAY_EXTRA_M`: out of its
    way. Standing in its way (within that distance of its path: its position, then the segment of its broadcast
    move), on the slow arc that takes the truck farthest off that path
    (:func:`onboard.control.standoff.clear_path_command`);
    else straight away from it (:func:`onboard.decider.capacity_hold.make_way`), while the way out stays on the road."""

    name = "make-way"

    def __init__(self, ctl: Controller) -> None:
        super().__init__(ctl)
        self.off_path_ticks = 0  # ticks of them spent on an arc off a peer's path
        self._near_m = ctl.safety.config.min_separation_m + MAKE_WAY_EXTRA_M

    def command(self, ctx: TickContext) -> DriveCommand | None:
        ctl = self.ctl
        if not may_shift(ctl, ctx):
            return None
        own = ctx.own
        x, y, h = own.x_m, own.y_m, own.heading_rad
        room = make_way(ctl.truck, x, y, h, ctx.peers, ctl.follower.config, self._near_m)
        if room is None:
            return None
        off_path = self._off_path(ctx)
        if off_path is not None:
            self.off_path_ticks += 1
            return off_path
        if room.speed_mps != 0.0:
            ahead = math.copysign(MAKE_WAY_LOOK_M, room.speed_mps)
            out = ctl.matcher.locate(x + ahead * math.cos(h), y + ahead * math.sin(h))
            if out.distance_m > ctl.hold_limit_m:
                return ctl.stop
        return room

    def _off_path(self, ctx: TickContext) -> DriveCommand | None:
        ctl, own, peers = self.ctl, ctx.own, ctx.peers
        x, y = own.x_m, own.y_m
        n_cells = ctl.site.graph.n_cells
        near = [(math.hypot(x - p.x_m, y - p.y_m), i) for i, p in enumerate(peers)
                if not p.stale and p.truck != ctl.truck and p.state.action != WAIT and 0 <= p.state.cell < n_cells]
        d, i = min(near, default=(math.inf, -1))
        if d >= self._near_m:
            return None
        p = peers[i]
        target = next_cell(ctl.site.graph.exits, p.state.cell, p.state.action)
        path = [(p.x_m, p.y_m), *ctl.follower.segment_endpoints(p.state.cell, target)]
        if distance_to_path(x, y, path) >= self._near_m:
            return None
        return clear_path_command(ctl.truck, own, path, ctl.safety, ctl.matcher, ctl.follower.config,
                                  ctl.follower.geometry, ctl.hold_limit_m)


class HoldSpot(Behaviour):
    """Waiting for a one-truck cell to clear: onto the waiting spot of the truck's own lane
    (:func:`onboard.decider.capacity_hold.hold_spot`, chosen with the decision)."""

    name = "hold-spot"

    def __init__(self, ctl: Controller) -> None:
        super().__init__(ctl)
        self.spot: tuple[float, float] | None = None

    def command(self, ctx: TickContext) -> DriveCommand | None:
        ctl = self.ctl
        if self.spot is None or not may_shift(ctl, ctx):
            return None
        own = ctx.own
        return approach(ctl.truck, own.x_m, own.y_m, own.heading_rad, self.spot, ctl.follower.config,
                        ctl.follower.geometry)


class Stand(Behaviour):
    """Stand still: what is left when no behaviour above drives."""

    name = "stand"

    def command(self, ctx: TickContext) -> DriveCommand | None:
        return self.ctl.stop


# The table, highest priority first: the Controller builds one instance of each, in this order.
BEHAVIOURS: tuple[type[Behaviour], ...] = (RoadReturn, StandoffEscape, Move, Settle, MakeWay, HoldSpot, Stand)
