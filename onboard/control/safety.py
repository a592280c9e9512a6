"""The safety layer between the policy and the firmware: it can veto, and says why.

DESIGN.md, "Safety rules": controls are off until explicitly enabled; the
layer vetoes the policy on minimum separation, single-lane occupancy, stale own
position, stale peer, lost firmware heartbeat and e-stop. A veto replaces the
command with a brake (``DriveCommand(enable=False, speed 0)``) and lists every
active :class:`Veto` — all of them, not the first, so a monitor shows the whole
picture. The layer resumes by itself as soon as nothing vetoes, except for an
e-stop, which stays latched until each source that engaged it releases it.

Minimum separation is judged ahead of time: on the distance less the position
uncertainty (k sigma), less what the gap will shrink by before our brakes have
stopped us — both trucks' closing speeds over the reaction time, plus our own
braking distance at our closing speed. Ours is the faster of the speed we have
and the one the proposed command reaches within the reaction time, so a truck
that starts a fast move towards its peer is judged at the speed it will have.
Inside it, only a move that opens the gap may go on: judged on the arc the proposed
speed and steering drive over the next ``escape_arc_m`` (a kinematic bicycle at that
steering angle), which must end farther from the peer and never come more than
``escape_dip_m`` closer on the way. The instantaneous closing rate alone would lock up
a car-like truck that stands inside the separation at an angle: it cannot turn without
first driving a little across the gap.

Within ``slow_zone_m`` of a peer, the speed is capped (no veto): close manoeuvres are
slow ones, so that what the peers broadcast at 10 Hz stays close to where they are. The cap comes
first, and the separation is judged on the capped command, the one that would be sent, so that a truck
standing near a peer can still start a slow move towards it.

Towards a peer, the speed is also capped by the firmware's command lease: a command is one the truck
may drive on for the firmware's whole watchdog (0.2 s) if this runtime stalls right after sending it,
so the cap keeps the separation over the reaction time, then the lease, then braking. It never caps
below the slow-zone speed, where the separation check governs.

Off the map, likewise, only a move back towards the road may go on (when the runtime gives the layer the
road's distance; :meth:`SafetyLayer.road_gain`): its arc over ``escape_arc_m`` must end nearer the nearest
flow line and never swing more than ``escape_dip_m`` farther out (the runtime drives the slow arc back,
:mod:`onboard.control.standoff`).

A peer goes stale after ``stale_after_s(TruckState)`` of silence (10 periods) at most, but sooner where
that is too long to wait: a silent peer's track is trusted only for as long as the gap it leaves, less the
minimum separation, the uncertainties, our braking distance and the reaction, takes to close at the closing
speed of the two trucks — and never less than ``peer_silence_floor_s`` (a few message periods, so that a
lost message or two does not stop a truck). A peer that dies as the two drive at each other is so braked
for in a few periods instead of ten (:func:`silent_peer_limit_s`). A silence judged too long stays so until
the peer is heard again: the limit moves with our own command and the peer's predicted track, and a dead
peer's track drives on, so without the latch a truck braked for a silent peer would drive off again when its
policy turned away or the track coasted off, with nothing new heard.

Own position is stale when the filter is unsure, when no fix has been accepted
lately, or when the truck has driven too far on odometry alone.

Everything is a function of its inputs and ``now``: no clock is read here, so
the runtime, the simulator and the tests see the same decisions.

Single-lane rule, precisely. A move along a single-lane link ``c -> t`` is
vetoed while a fresh peer state shows a peer on that edge going the other way.
A peer is *on* the edge if its cell is an interior cell of it or its current
move crosses one of its links (so a peer just entering counts). Only a peer
moving the same way as us is not opposing — a stopped one is, since we could
not pass it. Entering from an end node, any opposing peer vetoes, except one
that is itself only entering at the other end and has a higher truck id: two
trucks entering at once would each see the other, and the lower id goes first.
Moving within the edge, an opposing peer vetoes only a move into its cell or
its target (the environment's "meet or cross").
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from onboard.contract.actions import next_cell
from onboard.contract.messages import (
    DriveCommand,
    EStop,
    FirmwareStatus,
    PositionFix,
    TruckState,
    period_s,
    stale_after_s,
)
from onboard.contract.site import Site
from onboard.control.pursuit import TruckGeometry, arc_offset
from onboard.estimation.filters import PeerEstimate, PoseFilter


class Veto(StrEnum):
    """Why the safety layer overrode the policy; values are stable names for logs and monitors."""

    NOT_ARMED = "not_armed"  # controls not enabled, or the firmware reports itself disarmed
    ESTOP = "estop"  # a latched e-stop, or the firmware reports its own
    FIRMWARE_TIMEOUT = "firmware_timeout"  # no fresh FirmwareStatus heartbeat
    OWN_POSITION_STALE = "own_position_stale"  # filter not confident, no recent fix, or driven too far without
    OFF_MAP = "off_map"  # map-matching puts the truck off every flow line
    PEER_STALE = "peer_stale"  # an expected peer never heard from or not heard from lately
    MIN_SEPARATION = "min_separation"  # a peer too close and we are not moving away
    SINGLE_LANE = "single_lane"  # an opposing peer on the single-lane edge we would enter


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of :class:`SafetyLayer`."""

    min_separation_m: float = 0.6
    """Closest a peer may be (rear axle to rear axle) before we stop moving towards it."""
    separation_sigma_k: float = 2.0
    """The separation is judged on ``distance - k * sqrt(own_sigma² + peer_sigma²)``."""
    max_position_sigma_m: float = 0.25
    """Own position 1-sigma (worst axis) above which we do not drive."""
    max_fix_age_s: float = stale_after_s(PositionFix)
    """Without an accepted fix for this long, own position is stale however small its sigma."""
    max_dead_reckoning_m: float = 0.6
    """Nor may the truck drive farther than this on odometry alone since its last accepted fix: the
    time limit alone lets a fast truck (or a sped-up simulation) cover metres on an estimate that the
    fixes no longer confirm. Two fix periods at 3 m/s; at the RC truck's 0.5 m/s the time limit binds."""
    firmware_timeout_s: float = stale_after_s(FirmwareStatus)
    """A FirmwareStatus older than this is a lost heartbeat."""
    peer_silence_floor_s: float = 3.0 * period_s(TruckState)
    """The shortest silence after which a peer we close on counts as stale (:func:`silent_peer_limit_s`)."""
    peer_silence_cap_s: float = stale_after_s(TruckState)
    """The longest: a peer silent for longer is stale however far away it is, or however it moves."""
    lane_speed_eps_mps: float = 0.05
    """Below this speed a peer with no move in progress counts as stopped."""
    reaction_s: float = 0.06
    """From a veto to the brakes acting: the tick that sees it, the command's way to the firmware and
    the firmware's own 50 Hz tick — three control periods. The separation is judged on where the
    trucks will be when our brakes bite, not where they are now."""
    command_lease_s: float = stale_after_s(DriveCommand)
    """How long the firmware drives on the last command before its watchdog brakes (10 periods of the
    50 Hz stream). A command is capped so that, were it the last one this runtime sent (its process
    stalled), the truck would still stop outside the separation from a peer it closes on — but never
    below ``slow_speed_mps``, which the slow zone and the separation check govern as before. 0 turns the
    cap off."""
    escape_arc_m: float = 0.2
    """Inside the separation, a move is judged on the arc it drives over this distance (about a third
    of a quarter turn at full lock for the RC truck)."""
    escape_dip_m: float = 0.01
    """How much closer than now the escape arc may pass on its way to a wider gap."""
    slow_zone_m: float = 0.8
    """Within this distance of a fresh peer (rear axle to rear axle) the layer caps our speed at
    ``slow_speed_mps``: the slow-down field of a protective-field scanner, before the stop field of
    the minimum separation. Close to a peer, what we know of it is a tenth of a second old and its
    manoeuvres (a reverse, a turn at full lock) are not in its velocity."""
    slow_speed_mps: float | None = None
    """The cap in the slow zone; None: the runtime fills in a quarter of its nominal speed, else
    0.125 m/s (a quarter of the RC truck's)."""
    brake_mps2: float | None = None
    """Our braking deceleration, for the stopping distance; None: the truck's own limit (the runtime
    fills in its drive profile's ``max_brake_mps2``), else the RC truck's default."""
    accel_mps2: float | None = None
    """Our drive acceleration, for how fast a proposed command can close the gap within the reaction
    time; None: the runtime fills in its drive profile's ``max_accel_mps2``, else the RC truck's default."""


SAME_SILENCE_S = 1e-6  # two checks whose peer was last heard this close together judge one silence


def silent_peer_limit_s(slack_m: float, closing_mps: float, floor_s: float, cap_s: float) -> float:
    """How long a peer may be silent before it counts as stale: the time ``slack_m`` (the gap less everything the
    separation check takes off it) lasts at ``closing_mps``, within ``[floor_s, cap_s]``; ``cap_s`` when the two
    do not close."""
    if closing_mps <= 0.0:
        return cap_s
    return min(cap_s, max(floor_s, slack_m / closing_mps))


@dataclass(slots=True)
class OwnState:
    """What the layer needs to know about its own truck at ``now``."""

    x_m: float
    y_m: float
    heading_rad: float
    position_sigma_m: float
    fix_age_s: float  # since the last accepted fix, inf if none
    cell: int  # map-matched cell, -1 (OFF_MAP) when off the map
    move_from: int  # the cell the current action was taken in
    move_to: int  # the cell it leads to (== move_from for a wait)
    speed_mps: float = 0.0  # signed, forward positive (the filter's estimate)
    dead_reckoned_m: float = 0.0  # driven on odometry alone since the last accepted fix


    @classmethod
    def from_filter(cls, pose: PoseFilter, now: float, cell: int, move_from: int, move_to: int) -> OwnState:
        """The runtime's usual source: the pose filter (predicted to ``now``) and the current move."""
        x, y, h, v = pose.pose
        return cls(x, y, h, pose.position_sigma(), pose.fix_age(now), cell, move_from, move_to, v,
                   pose.dead_reckoned_m)


@dataclass(slots=True)
class SafetyDecision:
    command: DriveCommand  # what goes to the firmware
    reasons: tuple[Veto, ...] = field(default=())  # every active veto, in Veto order


    @property
    def vetoed(self) -> bool:
        return bool(self.reasons)


class SafetyLayer:
    """One truck's gate between policy commands and its firmware.

    Feed it the firmware heartbeat (:meth:`on_firmware`) and e-stops
    (:meth:`on_estop`); enable it with :meth:`arm`; run every proposed command
    through :meth:`check`.
    """

    def __init__(
        self,
        site: Site,
        truck: int,
        config: SafetyConfig | None = None,
        expected_peers: Iterable[int] | None = None,
        road: Callable[[float, float], float] | None = None,
    ) -> None:
        self.site = site
        self._road = road  # distance (m) from a point to the nearest flow line: lets an off-map truck back
        self.truck = truck
        self.config = config or SafetyConfig()
        others = range(site.n_trucks) if expected_peers is None else expected_peers
        self.expected_peers = tuple(sorted(p for p in others if p != truck))
        g = site.graph
        # the graph's tables as plain lists: read every tick, where numpy scalar indexing costs more than the rule
        self._graph = g
        self._n_cells = g.n_cells
        self._single: list[list[bool]] = g.single_link.tolist()
        self._cell_edge: list[int] = g.cell_edge.tolist()
        self._progress: list[int] = [int(u) for u in g.cell_progress.tolist()]
        # link_edge[c1][c2]: the edge the link c1-c2 lies on (-1 if not adjacent)
        link_edge = np.full((g.n_cells, g.n_cells), -1, dtype=np.int32)
        self._edge_ends: list[tuple[int, int, int]] = []  # (from cell, to cell, length)
        for e_i, chain in enumerate(g.edge_cells):
            for c1, c2 in itertools.pairwise(chain):
                link_edge[c1, c2] = link_edge[c2, c1] = e_i
            self._edge_ends.append((int(chain[0]), int(chain[-1]), len(chain) - 1))
        self._link_edge: list[list[int]] = link_edge.tolist()
        self._edge_dir = []  # unit vector from ``from`` to ``to``, map frame
        for e in site.edges:
            (ax, ay), (bx, by) = site.nodes[site.node_index[e.a]].xy, site.nodes[site.node_index[e.b]].xy
            n = math.hypot(bx - ax, by - ay)
            self._edge_dir.append(((bx - ax) / n, (by - ay) / n))
        self._brake = DriveCommand(truck=truck, speed_mps=0.0, steer_rad=0.0, enable=False)
        brake = self.config.brake_mps2
        self._brake_mps2 = TruckGeometry().max_brake_mps2 if brake is None else brake
        accel = self.config.accel_mps2
        self._accel_step_mps = (TruckGeometry().max_accel_mps2 if accel is None else accel) * self.config.reaction_s
        slow = self.config.slow_speed_mps
        self._slow_mps = 0.125 if slow is None else slow
        self._wheelbase_m = TruckGeometry().wheelbase_m  # lengths are the truck's at any speed-up
        self.armed = False
        self._estop_sources: set[int] = set()
        self._fw: FirmwareStatus | None = None
        self._fw_time = -math.inf
        self._silenced: dict[int, float] = {}  # peer -> when it was last heard, for a silence judged too long

    # ---------------------------------------------------------------- inputs

    def arm(self) -> None:
        """Enable controls (they are off until this is called)."""
        self.armed = True

    def disarm(self) -> None:
        self.armed = False

    def on_firmware(self, status: FirmwareStatus, now: float) -> None:
        if status.truck == self.truck:
            self._fw, self._fw_time = status, now

    def on_estop(self, msg: EStop) -> None:
        """Latch an engaged e-stop per source; a release clears only its own source's latch."""
        if msg.engaged:
            self._estop_sources.add(msg.source)
        else:
            self._estop_sources.discard(msg.source)

    @property
    def estop_latched(self) -> bool:
        return bool(self._estop_sources)

    # ---------------------------------------------------------------- checks

    def check(self, now: float, own: OwnState, peers: Sequence[PeerEstimate], proposed: DriveCommand) -> SafetyDecision:
        """Pass ``proposed`` through, or brake and say why."""
        c = self.config
        reasons: list[Veto] = []
        fw = self._fw
        if not self.armed or (fw is not None and not fw.armed):
            reasons.append(Veto.NOT_ARMED)
        if self._estop_sources or (fw is not None and fw.estop):
            reasons.append(Veto.ESTOP)
        if fw is None or now - self._fw_time > c.firmware_timeout_s:
            reasons.append(Veto.FIRMWARE_TIMEOUT)
        if (not own.position_sigma_m <= c.max_position_sigma_m or not own.fix_age_s <= c.max_fix_age_s
                or not own.dead_reckoned_m <= c.max_dead_reckoning_m):
            reasons.append(Veto.OWN_POSITION_STALE)
        if own.cell < 0 and not self.road_gain(own, proposed) > 0.0:
            reasons.append(Veto.OFF_MAP)
        fresh = [p for p in peers if not p.stale and p.truck != self.truck]
        if (not {p.truck for p in fresh}.issuperset(self.expected_peers)  # one never heard from, or stale
                or any([self._silent_too_long(now, own, p, proposed) for p in fresh])):  # each peer's latch set
            reasons.append(Veto.PEER_STALE)
        if abs(proposed.speed_mps) > self._slow_mps and self._in_slow_zone(own, fresh):
            # capped first, so that the separation is judged on the command that would be sent
            proposed = DriveCommand(proposed.truck, math.copysign(self._slow_mps, proposed.speed_mps),
                                    proposed.steer_rad, proposed.enable)
        if c.command_lease_s > 0.0 and abs(proposed.speed_mps) > self._slow_mps and fresh:
            cap = max(self._lease_cap(own, fresh, proposed), self._slow_mps)
            if cap < abs(proposed.speed_mps):
                proposed = DriveCommand(proposed.truck, math.copysign(cap, proposed.speed_mps), proposed.steer_rad,
                                        proposed.enable)
        for p in fresh:
            if self._too_close(own, p, proposed):
                reasons.append(Veto.MIN_SEPARATION)
                break
        if self._single_lane_blocked(own, fresh):
            reasons.append(Veto.SINGLE_LANE)
        if reasons:
            return SafetyDecision(self._brake, tuple(reasons))
        return SafetyDecision(proposed)

    def _lease_cap(self, own: OwnState, fresh: Sequence[PeerEstimate], proposed: DriveCommand) -> float:
        """The fastest |speed| at which ``proposed``, driven for the reaction time and then the whole command
        lease, and then braked, keeps the separation from every fresh peer it closes on (inf if none)."""
        c = self.config
        t = c.reaction_s + c.command_lease_s
        b = self._brake_mps2
        sign = 1.0 if proposed.speed_mps > 0.0 else -1.0
        ch, sh = math.cos(own.heading_rad), math.sin(own.heading_rad)
        cap = math.inf
        for p in fresh:
            rx, ry = p.x_m - own.x_m, p.y_m - own.y_m
            d = math.hypot(rx, ry)
            if d <= 0.0:
                continue
            toward = sign * (ch * rx + sh * ry) / d  # the share of our speed that closes on the peer
            if toward <= 0.0:
                continue
            theirs = max(0.0, -(p.vx_mps * rx + p.vy_mps * ry) / d)
            gap = d - self._margin_m(own, p) - c.min_separation_m - theirs * c.reaction_s
            if gap <= 0.0:
                return 0.0
            closing = b * (math.sqrt(t * t + 2.0 * gap / b) - t)  # v t + v^2 / 2b = gap
            cap = min(cap, closing / toward)
        return cap

    def _margin_m(self, own: OwnState, peer: PeerEstimate) -> float:
        """What the separation is judged short by for our two position uncertainties (k sigma)."""
        return self.config.separation_sigma_k * math.hypot(own.position_sigma_m, peer.position_sigma_m)

    def _in_slow_zone(self, own: OwnState, fresh: Sequence[PeerEstimate]) -> bool:
        zone = self.config.slow_zone_m
        return any(math.hypot(own.x_m - p.x_m, own.y_m - p.y_m) < zone for p in fresh)

    def _closing_mps(self, own: OwnState, peer: PeerEstimate, proposed: DriveCommand, rx: float, ry: float,
                     d: float) -> tuple[float, float]:
        """How fast we and the peer close the gap (``rx, ry``: from the peer to us, ``d`` its length), each >= 0:
        ours now, or at the speed the proposed command reaches within the reaction time."""
        if d <= 0.0:
            return 0.0, 0.0
        ux, uy = rx / d, ry / d  # from the peer towards us
        v_cmd = proposed.speed_mps if proposed.enable else 0.0
        v_reach = own.speed_mps + min(max(v_cmd - own.speed_mps, -self._accel_step_mps), self._accel_step_mps)
        away = math.cos(own.heading_rad) * ux + math.sin(own.heading_rad) * uy  # our heading along peer -> us
        ours = max(0.0, -own.speed_mps * away, -v_reach * away)
        theirs = max(0.0, peer.vx_mps * ux + peer.vy_mps * uy)
        return ours, theirs

    def _silent_too_long(self, now: float, own: OwnState, peer: PeerEstimate, proposed: DriveCommand) -> bool:
        """Whether ``peer``'s silence is past its limit now, or was in an earlier check of the same silence."""
        heard = now - peer.age_s
        latched = self._silenced.get(peer.truck)
        if latched is not None and abs(latched - heard) <= SAME_SILENCE_S:
            return True
        if peer.age_s > self._silence_limit_s(own, peer, proposed):
            self._silenced[peer.truck] = heard
            return True
        return False

    def _silence_limit_s(self, own: OwnState, peer: PeerEstimate, proposed: DriveCommand) -> float:
        """How long ``peer`` may be silent before it counts as stale, as the two of us close on each other."""
        c = self.config
        rx, ry = own.x_m - peer.x_m, own.y_m - peer.y_m
        d = math.hypot(rx, ry)
        ours, theirs = self._closing_mps(own, peer, proposed, rx, ry, d)
        closing = ours + theirs
        slack = (d - self._margin_m(own, peer) - c.min_separation_m - closing * c.reaction_s
                 - ours * ours / (2.0 * self._brake_mps2))
        return silent_peer_limit_s(slack, closing, c.peer_silence_floor_s, c.peer_silence_cap_s)

    def _too_close(self, own: OwnState, peer: PeerEstimate, proposed: DriveCommand) -> bool:
        """Whether ``peer`` is, or will be by the time our brakes have stopped us, inside the minimum
        separation — and ``proposed`` does not open the gap."""
        c = self.config
        rx, ry = own.x_m - peer.x_m, own.y_m - peer.y_m
        d = math.hypot(rx, ry)
        margin = self._margin_m(own, peer)
        ours, theirs = self._closing_mps(own, peer, proposed, rx, ry, d)
        # our reaction and braking distance, and the peer's travel meanwhile (its own layer brakes it)
        closing = (ours + theirs) * c.reaction_s + ours * ours / (2.0 * self._brake_mps2)
        if d - margin - closing >= c.min_separation_m:
            return False
        # Too close: only a move that opens the gap may go on, else two close trucks lock up.
        return not self._escapes(own, peer, rx, ry, d, proposed)

    def opens_gap(self, own: OwnState, peer: PeerEstimate, command: DriveCommand) -> bool:
        """Whether ``command`` is a move this layer lets go on inside the separation from ``peer``."""
        rx, ry = own.x_m - peer.x_m, own.y_m - peer.y_m
        return self._escapes(own, peer, rx, ry, math.hypot(rx, ry), command)

    def arc_end(self, own: OwnState, command: DriveCommand) -> tuple[float, float]:
        """Where ``command``'s arc (the one :meth:`opens_gap` judges) takes us after ``escape_arc_m``."""
        end = math.copysign(self.config.escape_arc_m, command.speed_mps)
        dx, dy = arc_offset(own.heading_rad, math.tan(command.steer_rad) / self._wheelbase_m, end)
        return own.x_m + dx, own.y_m + dy

    def road_gain(self, own: OwnState, command: DriveCommand) -> float:
        """How much nearer the nearest flow line ``command``'s arc over the next ``escape_arc_m`` ends (m);
        ``-inf`` when it stands, swings more than ``escape_dip_m`` farther out on the way, or the layer was
        given no ``road`` distance."""
        v = command.speed_mps if command.enable else 0.0
        if self._road is None or v == 0.0:
            return -math.inf
        c = self.config
        d0 = self._road(own.x_m, own.y_m)
        end = math.copysign(c.escape_arc_m, v)
        curvature = math.tan(command.steer_rad) / self._wheelbase_m
        d = d0
        for k in (1, 2, 3, 4):
            dx, dy = arc_offset(own.heading_rad, curvature, end * k / 4)
            d = self._road(own.x_m + dx, own.y_m + dy)
            if d > d0 + c.escape_dip_m:
                return -math.inf
        return d0 - d

    def _escapes(self, own: OwnState, peer: PeerEstimate, rx: float, ry: float, d: float,
                 proposed: DriveCommand) -> bool:
        """Whether the arc ``proposed`` drives over the next ``escape_arc_m`` ends farther from the peer
        (``rx, ry``: from the peer to us, ``d`` its length) without passing closer than ``d - escape_dip_m``
        on the way — the peer going on at its estimated velocity meanwhile."""
        v = proposed.speed_mps if proposed.enable else 0.0
        if v == 0.0:
            return False
        c = self.config
        end = math.copysign(c.escape_arc_m, v)  # signed arc length: backwards for a reverse
        curvature = math.tan(proposed.steer_rad) / self._wheelbase_m
        duration = c.escape_arc_m / abs(v)
        floor = d - c.escape_dip_m
        dist = d
        for k in (1, 2, 3, 4):
            dx, dy = arc_offset(own.heading_rad, curvature, end * k / 4)
            t = duration * k / 4
            dist = math.hypot(rx + dx - peer.vx_mps * t, ry + dy - peer.vy_mps * t)
            if dist < floor:
                return False
        return dist > d

    def _pos_on(self, edge: int, cell: int) -> int | None:
        """Progress of ``cell`` along ``edge`` in units, ``None`` if it is not on the edge."""
        if self._cell_edge[cell] == edge:
            return self._progress[cell]
        a, b, length = self._edge_ends[edge]
        if cell == a:
            return 0
        if cell == b:
            return length
        return None

    def _single_lane_blocked(self, own: OwnState, fresh: Sequence[PeerEstimate]) -> bool:
        c, t = own.move_from, own.move_to
        if c < 0 or t < 0 or c == t or not self._single[c][t]:
            return False
        edge = self._link_edge[c][t]
        pc, pt = self._pos_on(edge, c), self._pos_on(edge, t)
        assert pc is not None and pt is not None
        ours = 1 if pt > pc else -1
        entering = self._cell_edge[c] != edge  # we start from an end node
        ex, ey = self._edge_dir[edge]
        for p in fresh:
            p_cell = p.state.cell
            if not 0 <= p_cell < self._n_cells:
                continue
            p_to = next_cell(self._graph.exits, p_cell, p.state.action)
            interior = self._cell_edge[p_cell] == edge
            if not interior and self._link_edge[p_cell][p_to] != edge:
                continue  # not on this edge
            q_from, q_to = self._pos_on(edge, p_cell), self._pos_on(edge, p_to)
            if q_to is not None and q_from is not None and q_to != q_from:
                theirs = 1 if q_to > q_from else -1
            else:
                along = p.vx_mps * ex + p.vy_mps * ey
                theirs = 0 if abs(along) < self.config.lane_speed_eps_mps else (1 if along > 0 else -1)
            if theirs == ours:
                continue
            if entering:
                if not interior and p.truck > self.truck:
                    continue  # both only entering: the lower id has the right of way
                return True
            if t in (p_cell, p_to):
                return True
        return False
