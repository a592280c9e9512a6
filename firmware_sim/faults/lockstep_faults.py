"""The campaign's faults on the lockstep's simulated clock (:class:`FaultWire`), deterministic by seed.

The wire loses and delays messages at each runtime's boundary, cuts a peer's broadcasts, kills a runtime (it
ticks no more; its firmware's watchdog brakes its truck) or a firmware (its drive brakes and it is cut off until
it comes back, disarmed), and times what the trucks concerned did: their first veto after the fault, their first
veto naming it, how far they drove meanwhile, and, after a fault that ends, how long until no truck was vetoed
for it. Fix dropout and stalls are the lockstep's own (:func:`firmware_sim.lockstep.run_lockstep`).
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
from collections.abc import Sequence

from firmware_sim.faults.outcome import FaultRun
from firmware_sim.faults.rows import KILLS, PEER_FAULTS, WINDOWED, FaultRow
from firmware_sim.firmware import FirmwareConfig, TruckFirmware
from firmware_sim.lockstep import FIRMWARE, T0_S, Wire, run_lockstep
from firmware_sim.world import World, floor_mm
from onboard.contract.messages import Message
from onboard.contract.site import Site
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import BicycleState
from onboard.control.safety import Veto
from onboard.runtime.truck import Actor, TickResult, TruckRuntime

ONSET_S = (2.0, 8.0)  # a fault starts this long (uniform) after every runtime is operating
AFTER_KILL_S = 8.0  # a kill row's run ends this long after the kill: the fleet stands by then
HEAD_ON_GAP_M = (1.2, 3.5)  # a head-on kill comes with the two this far apart ...
HEAD_ON_SPEED = 0.25  # ... each closing on the other at this fraction of nominal speed or more
HEAD_ON_WAIT_S = 40.0  # without a head-on approach by then, the first approach by one truck will do
STALL_EVERY_S = 0.6
SETTLE_S = 3.0  # after the world has seen the task done, the trucks have this long to count their last loads


def approach_speeds(sa: BicycleState, sb: BicycleState) -> tuple[float, float, float]:
    """Truck ``a``'s and ``b``'s speed towards each other (m/s, each) and their gap (m)."""
    dx, dy = sb.x_m - sa.x_m, sb.y_m - sa.y_m
    gap = math.hypot(dx, dy) or 1e-9
    ux, uy = dx / gap, dy / gap
    va = sa.speed_mps * (math.cos(sa.heading_rad) * ux + math.sin(sa.heading_rad) * uy)
    vb = -sb.speed_mps * (math.cos(sb.heading_rad) * ux + math.sin(sb.heading_rad) * uy)
    return va, vb, gap


class FaultWire(Wire):
    """A :class:`~firmware_sim.lockstep.Wire` that applies one :class:`FaultRow` and times the trucks' answer."""

    def __init__(self, row: FaultRow, n: int, seed: int, nominal_mps: float) -> None:
        super().__init__(n)
        self.row, self.n = row, n
        self.rng = random.Random(f"coophaul-faults-{row.name}-{seed}")
        self.nominal = nominal_mps
        self.victim = self.rng.randrange(n)
        self._queue: list[tuple[float, int, int, Message]] = []  # (arrival, seq, to: truck or ~truck for firmware)
        self._last: dict[tuple[int, int], float] = {}  # per stream, the last arrival (order is kept)
        self._seq = itertools.count()
        self.t_operating: float | None = None
        self.onset: float | None = None
        self.end: float | None = None
        self.world: World | None = None
        self.firmware: Sequence[TruckFirmware] = ()
        self.cores: Sequence[TruckRuntime] = ()
        self.now = -math.inf
        self.head_on: bool | None = None
        self.approach: tuple[float, float] | None = None  # closing speed and gap at a kill
        self.concerned: list[int] = []
        self._odo0: dict[int, float] = {}
        self.brake: dict[int, float] = {}
        self.named: dict[int, float] = {}
        self.drive_on: dict[int, float] = {}
        self.recovered: float | None = None
        self.finished_at: float | None = None
        self.carried = self.lost = 0  # messages given to the wire, and lost on it
        self.own_error_m = self.peer_error_m = 0.0  # the worst estimate errors against ground truth, once operating
        self.own_error_sigma_m = self.peer_error_sigma_m = 0.0  # ... and the 1-sigma those estimates claimed
        self._closest = math.inf
        self.at_closest: dict[str, float] = {}  # ... and the errors at the tick of the closest approach
        if row.kind in PEER_FAULTS:
            self.reasons = frozenset({Veto.PEER_STALE})
        elif row.kind == "kill_firmware":
            self.reasons = frozenset({Veto.FIRMWARE_TIMEOUT, Veto.NOT_ARMED})
        else:
            self.reasons = frozenset()

    # ------------------------------------------------------------------ the fault

    def active(self, now: float) -> bool:
        return self.onset is not None and now >= self.onset and (self.end is None or now < self.end)

    def _boundary(self) -> float | None:
        """One crossing of a runtime's boundary: the delay it adds (s), or None when the message is lost."""
        row = self.row
        if row.kind == "loss":
            return None if self.rng.random() < row.value else 0.0
        if row.kind == "latency":
            return row.value / 1e3 * self.rng.uniform(0.5, 1.5)
        return 0.0

    def _carry(self, to: int, stream: tuple[int, int], msg: Message, now: float, crossings: int) -> None:
        delay = 0.0
        self.carried += 1
        for _ in range(crossings):
            d = self._boundary()
            if d is None:
                self.lost += 1
                return
            delay += d
        if delay == 0.0 and not self._queue:
            self._deliver(to, msg, now)
            return
        arrival = max(now + delay, self._last.get(stream, -math.inf))
        self._last[stream] = arrival
        heapq.heappush(self._queue, (arrival, next(self._seq), to, msg))

    def _deliver(self, to: int, msg: Message, now: float) -> None:
        if to >= 0:
            self.inbox[to].append(msg)
        elif not self._firmware_dead(~to, now):
            self.firmware[~to].on_message(msg, now)

    def _firmware_dead(self, truck: int, now: float) -> bool:
        return self.row.kind == "kill_firmware" and truck == self.victim and self.active(now)

    def post(self, truck: int, sender: int, msg: Message, now: float) -> None:
        if sender == FIRMWARE and self._firmware_dead(truck, now):
            return
        if self.row.kind == "silence" and sender == self.victim and self.active(now):
            return
        self._carry(truck, (sender, truck), msg, now, 1 if sender == FIRMWARE else 2)

    def command(self, truck: int, msg: Message, now: float) -> bool:
        if self._firmware_dead(truck, now):
            return False
        self._carry(~truck, (truck, FIRMWARE), msg, now, 1)
        return False  # delivered by the wire, now or when it arrives

    def alive(self, truck: int, now: float) -> bool:
        return not (self.row.kind in KILLS and truck == self.victim and self.onset is not None and now >= self.onset)

    def begin_tick(self, now: float, world: World, firmware: Sequence[TruckFirmware],
                   cores: Sequence[TruckRuntime]) -> None:
        self.world, self.firmware, self.cores, self.now = world, firmware, cores, now
        while self._queue and self._queue[0][0] <= now:
            _, _, to, msg = heapq.heappop(self._queue)
            self._deliver(to, msg, now)
        if self.t_operating is None and all(c.controller.operating for c in cores):
            self.t_operating = now
            if self.row.kind in KILLS | WINDOWED and self.row.kind != "kill_runtime_headon":
                self._begin(now + self.rng.uniform(*ONSET_S))
        if self.row.kind == "kill_runtime_headon" and self.onset is None and self.t_operating is not None:
            self._look_for_head_on(now, world)
        if self.row.kind == "kill_firmware" and self.onset is not None and now >= self.onset:
            fw = firmware[self.victim]
            if self.active(now):
                fw.armed = False  # dead: its drive brakes
                fw.last_command = None
        if self.onset is not None and now >= self.onset and not self._odo0:
            for i in self.concerned:
                self._odo0[i] = world.trucks[i].odometer_m
            if self.row.kind in KILLS:
                survivor = self.concerned[0] if self.concerned else self.victim
                va, vb, gap = approach_speeds(world.trucks[survivor].state, world.trucks[self.victim].state)
                self.approach = (va + vb, gap)

    def _begin(self, onset: float) -> None:
        self.onset = onset
        self.end = onset + self.row.window_s if self.row.kind in WINDOWED else None
        self.concerned = [self.victim] if self.row.kind == "kill_firmware" else \
            [i for i in range(self.n) if i != self.victim] if self.row.kind in PEER_FAULTS else []

    def _look_for_head_on(self, now: float, world: World) -> None:
        assert self.t_operating is not None
        late = now - self.t_operating > HEAD_ON_WAIT_S
        least = HEAD_ON_SPEED * self.nominal
        for a, b in itertools.combinations(range(self.n), 2):
            va, vb, gap = approach_speeds(world.trucks[a].state, world.trucks[b].state)
            if not HEAD_ON_GAP_M[0] <= gap <= HEAD_ON_GAP_M[1]:
                continue
            if va >= least and vb >= least:
                self.head_on = True
            elif late and max(va, vb) >= least:
                self.head_on = False
            else:
                continue
            # the victim dies; the survivor is the one driving at it (either, when both do)
            victim = (self.rng.choice((a, b)) if self.head_on else (b if va >= vb else a))
            self.victim = victim
            self._begin(now)
            return

    # ------------------------------------------------------------------ what the trucks did

    def _estimate_errors(self, now: float, running: Sequence[int]) -> tuple[float, float, float, float]:
        """The worst error, against ground truth, of a running truck's own pose and of its estimate of a peer, and
        the 1-sigma each of those estimates claimed."""
        assert self.world is not None
        truth = [tr.state for tr in self.world.trucks]
        own = peer = own_sigma = peer_sigma = 0.0
        for i in running:
            core = self.cores[i]
            x, y, _, _ = core.controller.pose.pose
            err = math.hypot(x - truth[i].x_m, y - truth[i].y_m)
            if err >= own:
                own, own_sigma = err, core.controller.pose.position_sigma()
            for e in core.controller.peers.estimates(now):
                err = math.hypot(e.x_m - truth[e.truck].x_m, e.y_m - truth[e.truck].y_m)
                if err >= peer:
                    peer, peer_sigma = err, e.position_sigma_m
        return own, peer, own_sigma, peer_sigma

    def end_tick(self, now: float, results: Sequence[tuple[int, TickResult]]) -> None:
        if self.world is None:
            return
        if self.t_operating is not None:
            own, peer, own_sigma, peer_sigma = self._estimate_errors(now, [i for i, _ in results])
            if peer > self.peer_error_m:
                self.peer_error_m, self.peer_error_sigma_m = peer, peer_sigma
            if own > self.own_error_m:
                self.own_error_m, self.own_error_sigma_m = own, own_sigma
            if self.world.min_distance_m < self._closest:
                self._closest = self.world.min_distance_m
                self.at_closest = {"t_s": round(now - T0_S, 2), "own_error_m": round(own, 3),
                                   "own_sigma_m": round(own_sigma, 3), "peer_error_m": round(peer, 3),
                                   "peer_sigma_m": round(peer_sigma, 3), "distance_m": floor_mm(self._closest)}
        if self.onset is None or now < self.onset:
            return
        for i, res in results:
            if i not in self.concerned:
                continue
            if i not in self.brake and res.decision.vetoed:
                self.brake[i] = now - self.onset
                self.drive_on[i] = self.world.trucks[i].odometer_m - self._odo0.get(i, 0.0)
            if i not in self.named and self.reasons.intersection(res.decision.reasons):
                self.named[i] = now - self.onset
        if (self.end is not None and now >= self.end and self.recovered is None
                and not any(self.reasons.intersection(res.decision.reasons) for _, res in results)):
            self.recovered = now - self.end

    def more(self, world: World, cores: Sequence[TruckRuntime]) -> bool:
        """Until the kill's aftermath has been seen, or the task is done in the world and then in every truck
        that still runs (which counts its last load half a step after the world, :mod:`firmware_sim.world`)."""
        if self.row.kind in KILLS and self.onset is not None and self.now >= self.onset + AFTER_KILL_S:
            return False
        if not world.finished:
            return True
        if self.finished_at is None:
            self.finished_at = self.now
        alive = [c for i, c in enumerate(cores) if self.alive(i, self.now)]
        return not all(c.controller.task_done for c in alive) and self.now < self.finished_at + SETTLE_S

    def timing(self) -> dict[str, float | None]:
        def last(d: dict[int, float]) -> float | None:
            if not self.concerned or any(i not in d for i in self.concerned):
                return None
            return round(max(d[i] for i in self.concerned), 3)

        return {"brake_s": last(self.brake), "stale_s": last(self.named),
                "drive_on_m": None if last(self.drive_on) is None else floor_mm(last(self.drive_on) or 0.0),
                "recovery_s": None if self.recovered is None else round(self.recovered, 3)}


def run_row_lockstep(site: Site, actors: Sequence[Actor], row: FaultRow, seed: int, *, link: str = "can",
                     speedup: float = 6.0, timeout_s: float = 120.0, wire_class: type[FaultWire] | None = None
                     ) -> FaultRun:
    """One lockstep run of ``row`` from ``seed`` (on a :class:`FaultWire`, or a ``wire_class`` of its kind)."""
    nominal = DriveProfile(site, speedup=speedup).follower.nominal_speed_mps
    wire = (wire_class or FaultWire)(row, len(actors), seed, nominal)
    firmware = FirmwareConfig(fix_dropout=row.value if row.kind == "fix_dropout" else 0.0)
    res = run_lockstep(site, actors, seed=seed, speedup=speedup, timeout_s=timeout_s, firmware=firmware,
                       stall_ms=row.value if row.kind == "stall" else 0.0, stall_every_s=STALL_EVERY_S, wire=wire)
    t = wire.timing()
    approach = wire.approach
    return FaultRun(
        row=row.name, mode="lockstep", link=link, seed=seed, finished=res.finished, delivered=res.delivered,
        target_loads=res.target_loads, counted=[c.task.delivered for c in wire.cores], collisions=res.collisions,
        min_distance_m=floor_mm(res.min_distance_m), run_s=round(res.sim_s, 2),
        fault_at_s=None if wire.onset is None else round(wire.onset - T0_S, 2),
        brake_s=t["brake_s"], stale_s=t["stale_s"], drive_on_m=t["drive_on_m"], recovery_s=t["recovery_s"],
        in_flight=sum(c.task.loaded and c.task.in_service and not tr.loaded
                      for c, tr in zip(wire.cores, wire.world.trucks if wire.world else (), strict=False)),
        head_on=wire.head_on, closing_mps=None if approach is None else round(approach[0], 2),
        gap_m=None if approach is None else floor_mm(approach[1]),
        notes={"victim": wire.victim if row.kind in KILLS | WINDOWED else None, "stalls": res.stalls,
               "vetoes": res.vetoes, "own_error_m_max": round(wire.own_error_m, 3),
               "peer_error_m_max": round(wire.peer_error_m, 3), "own_error_sigma_m": round(wire.own_error_sigma_m, 3),
               "peer_error_sigma_m": round(wire.peer_error_sigma_m, 3), "at_closest": wire.at_closest,
               "messages": wire.carried, "messages_lost": wire.lost})
