"""The whole fleet in one process on one simulated clock: deterministic, and faster than real time.

The SIL (:mod:`firmware_sim.sil`) runs every truck as its own process, talking over real links in
real time; what it finds cannot be replayed. Here the same pieces — the world (:class:`World`),
each truck's firmware (:class:`TruckFirmware`: arming, watchdog, noisy odometry and fixes,
outliers) and each truck's :class:`~onboard.runtime.truck.TruckRuntime` with its own actor — step together
at the control rate, without links: what a truck or its firmware sends reaches its addressees at
the next tick (one control period of latency, a quiet bus). Each runtime's tick sends its command, then
takes the decision due, which drives from its next tick, as the runtime's loop does. The same seed
gives the same run, bit for bit, so a failure found here is replayed here; a run of seeds measures how
often the runtime's rules bring a swarm home.

Stalls (``stall_ms``) model what ``coophaul sim --stall-ms`` does to a runtime process with SIGSTOP:
every ``stall_every_s`` (0.5-1.5x, drawn from the seed) one truck's runtime, drawn at random, stops for
``stall_ms`` — it reads nothing, ticks not and sends nothing, while its firmware drives on the last
command until the watchdog and the world goes on. When it resumes it reads the backlog in one go and
stamps it as the real runtime does (:func:`onboard.contract.arrival.in_send_order`, one batch: the CAN case).
"""

from __future__ import annotations

import os
import random
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from firmware_sim.firmware import FirmwareConfig, TruckFirmware
from firmware_sim.pace import PARTS, PaceLog
from firmware_sim.world import World, floor_mm
from onboard.bundle import PublicKeyLike
from onboard.contract.arrival import in_send_order
from onboard.contract.messages import FirmwareStatus, Message, PositionFix, period_s
from onboard.contract.site import Site
from onboard.control.drive_profile import DriveProfile
from onboard.decider.decision import Decision
from onboard.runtime.loop import verified_actor
from onboard.runtime.truck import Actor, TickResult, TruckRuntime

CONTROL_DT_S = 0.02  # the runtime's and the firmware's 50 Hz
T0_S = 100.0  # the simulated clock's start (any monotonic base)

FIRMWARE = -1  # a message's sender when its firmware sent it (else the sending truck)


class Wire:
    """What carries the messages between ticks: a quiet bus, on which each message reaches its addressee at the
    next tick. A fault model (:mod:`firmware_sim.faults`) replaces it to lose, delay or cut messages and to kill
    runtimes and firmware, on the simulated clock."""

    def __init__(self, n: int) -> None:
        self.inbox: list[list[Message]] = [[] for _ in range(n)]

    def begin_tick(self, now: float, world: World, firmware: Sequence[TruckFirmware],
                   cores: Sequence[TruckRuntime]) -> None:
        """Called before each tick, with everything the run holds."""

    def alive(self, truck: int, now: float) -> bool:
        """Whether ``truck``'s runtime runs (reads, ticks, sends) at this tick."""
        return True

    def post(self, truck: int, sender: int, msg: Message, now: float) -> None:
        """``msg`` from ``sender`` (a truck, or :data:`FIRMWARE`) to ``truck``'s runtime."""
        self.inbox[truck].append(msg)

    def take(self, truck: int, now: float) -> list[Message]:
        """What has reached ``truck``'s runtime by ``now``."""
        got, self.inbox[truck] = self.inbox[truck], []
        return got

    def command(self, truck: int, msg: Message, now: float) -> bool:
        """Whether a command from ``truck``'s runtime reaches its firmware."""
        return True

    def end_tick(self, now: float, results: Sequence[tuple[int, TickResult]]) -> None:
        """Called after each tick with what each running runtime's tick returned."""

    def more(self, world: World, cores: Sequence[TruckRuntime]) -> bool:
        """Whether the run goes on (until its timeout at most): until the world has seen the task done."""
        return not world.finished


@dataclass
class LockstepResult:
    """One run: what the world saw (ground truth) and what the trucks did."""

    seed: int
    finished: bool
    delivered: int
    target_loads: int
    decision_steps: int  # the most decisions any truck took until the task was done (or the run ended)
    sim_s: float  # simulated seconds
    collisions: int  # approaches closer than the minimum separation, on ground truth
    min_distance_m: float
    vetoes: dict[str, int] = field(default_factory=dict)  # control ticks vetoed, by reason, all trucks
    stalls: int = 0  # runtime stalls (``stall_ms``), all trucks
    decisions: int = 0  # decisions taken, all trucks
    time_s: list[dict[str, float]] = field(default_factory=list)  # each truck's time by part (firmware_sim.pace)

    def as_dict(self) -> dict[str, object]:
        return {"seed": self.seed, "finished": self.finished, "delivered": self.delivered,
                "target_loads": self.target_loads, "decision_steps": self.decision_steps,
                "sim_s": round(self.sim_s, 2), "collisions": self.collisions,
                "min_distance_m": floor_mm(self.min_distance_m), "vetoes": self.vetoes, "stalls": self.stalls,
                "decisions": self.decisions, "time_s": self.time_s}


def run_lockstep(site: Site, actors: Sequence[Actor], *, seed: int = 0, speedup: float = 6.0,
                 timeout_s: float = 120.0, firmware: FirmwareConfig | None = None,
                 stall_ms: float = 0.0, stall_every_s: float = 0.6,
                 on_decision: Callable[[int, Decision], None] | None = None,
                 wire: Wire | None = None) -> LockstepResult:
    """Run ``actors`` (truck ``i`` runs ``actors[i]``) on ``site`` until the task is done or ``timeout_s``
    simulated seconds have passed; with ``stall_ms``, stalling the runtimes (module doc). ``on_decision(i, d)``
    sees every decision truck ``i`` takes, as it is taken; with ``wire``, carrying the messages so
    (:class:`Wire`)."""
    n = len(actors)
    if not 1 <= n <= site.n_trucks:
        raise ValueError(f"actors: site {site.name!r} has {site.n_trucks} trucks, got {n} actors")
    if not (stall_ms >= 0.0 and (stall_ms == 0.0 or stall_every_s > 0.0)):
        raise ValueError(f"stall_ms, stall_every_s: need stall_ms >= 0 and a positive period, got {stall_ms}, "
                         f"{stall_every_s}")
    profile = DriveProfile(site, speedup=speedup)
    world = World(site, profile, n)
    fws = [TruckFirmware(i, scale_m=site.scale_m, speedup=speedup, config=firmware, seed=seed) for i in range(n)]
    cores = [TruckRuntime(site, i, actors[i], profile, expected_peers=range(n)) for i in range(n)]
    fix_every = round(period_s(PositionFix) / CONTROL_DT_S)
    status_every = round(period_s(FirmwareStatus) / CONTROL_DT_S)
    wire = Wire(n) if wire is None else wire
    drained = [-float("inf")] * n  # when each runtime last read its inbox
    vetoes: Counter[str] = Counter()
    stall_s, stall_rng = stall_ms / 1e3, random.Random(f"coophaul-lockstep-stalls-{seed}")
    stalled_until = [-float("inf")] * n
    next_stall: float | None = None
    stalls = 0
    decisions = 0
    pace = PaceLog(n, CONTROL_DT_S, profile.follower.nominal_speed_mps)
    tick = 0
    while wire.more(world, cores) and world.t < timeout_s:
        now = T0_S + tick * CONTROL_DT_S
        if stall_s > 0.0:
            if next_stall is None and all(c.controller.operating for c in cores):  # start-up is not what is tested
                next_stall = now + stall_every_s * stall_rng.uniform(0.5, 1.5)
            if next_stall is not None and now >= next_stall:
                who = stall_rng.randrange(n)
                stalled_until[who] = now + stall_s
                next_stall = stalled_until[who] + stall_every_s * stall_rng.uniform(0.5, 1.5)
                stalls += 1
        wire.begin_tick(now, world, fws, cores)
        running = [i for i in range(n) if now >= stalled_until[i] and wire.alive(i, now)]
        ticked = []
        for i in running:
            for t, _, msg in in_send_order((wire.take(i, now),), now, drained[i]):
                cores[i].on_message(msg, t)
            drained[i] = now
        for i in running:
            res = cores[i].control(now)
            for _ in range(res.drive_copies):
                if wire.command(i, res.drive, now):
                    fws[i].on_message(res.drive, now)
            if res.arm is not None and wire.command(i, res.arm, now):
                fws[i].on_message(res.arm, now)
            if res.state is not None:
                for j in range(n):
                    if j != i:
                        wire.post(j, i, res.state, now)
            vetoes.update(v.value for v in res.decision.reasons)
            ticked.append((i, res))
            decision = cores[i].decide()  # after the send: it drives from the next tick
            if decision is not None and not decision.done:
                decisions += 1
                if on_decision is not None:
                    on_decision(i, decision)
        wire.end_tick(now, ticked)
        world.step([fw.applied(now) for fw in fws], CONTROL_DT_S)
        for i, res in ticked:
            pace.add(i, cores[i], res, world.trucks[i].state.speed_mps)
        for i in range(n):
            if now < stalled_until[i]:
                pace.stalled(i)
        for i, fw in enumerate(fws):
            truth = world.trucks[i].state
            if tick % status_every == 0:
                wire.post(i, FIRMWARE, fw.status(truth), now)
            if tick % fix_every == i % fix_every:  # staggered, as the SIL's firmware server sends them
                fix = fw.fix(truth)
                if fix is not None:
                    wire.post(i, FIRMWARE, fix, now)
        tick += 1
    steps = max((d.decisions_at_done if d.decisions_at_done is not None else d.decisions)
                for d in (c.decider for c in cores))
    return LockstepResult(seed, world.finished, world.delivered, world.target_loads, steps, world.t,
                          world.collisions, world.min_distance_m, dict(sorted(vetoes.items())), stalls, decisions,
                          pace.per_truck())


def bundle_actors(bundle: str | os.PathLike, site: Site, public_key: PublicKeyLike, trucks: int | None = None
                  ) -> list[Actor]:
    """Each truck's actor from ``bundle``, verified as a truck verifies it
    (:func:`onboard.runtime.loop.verified_actor`)."""
    n = site.n_trucks if trucks is None else trucks
    return [verified_actor(bundle, public_key, i, site)[0] for i in range(n)]


def run_seeds(site: Site, actors: Sequence[Actor], seeds: Sequence[int], *, speedup: float = 6.0,
              timeout_s: float = 120.0, firmware: FirmwareConfig | None = None,
              progress: Callable[[LockstepResult], None] | None = None,
              stall_ms: float = 0.0, stall_every_s: float = 0.6) -> dict[str, object]:
    """:func:`run_lockstep` for each seed; the runs and their summary (finish rate, steps, separation)."""
    runs = []
    for seed in seeds:
        r = run_lockstep(site, actors, seed=seed, speedup=speedup, timeout_s=timeout_s, firmware=firmware,
                         stall_ms=stall_ms, stall_every_s=stall_every_s)
        runs.append(r)
        if progress is not None:
            progress(r)
    done = sorted(r.decision_steps for r in runs if r.finished)
    return {
        "site": site.name, "trucks": len(actors), "speedup": speedup, "seeds": len(runs),
        "stalls": {"ms": stall_ms, "every_s": stall_every_s} if stall_ms > 0.0 else None,
        "finished": sum(r.finished for r in runs),
        "decision_steps_median": done[len(done) // 2] if done else None,
        "decision_steps_range": [done[0], done[-1]] if done else None,
        "runs_with_violations": sum(r.collisions > 0 for r in runs),
        "sim_s_median": _median([r.sim_s for r in runs if r.finished]),
        # where the trucks' time went (firmware_sim.pace): each part's median over the finished runs of its mean
        # over the trucks; the parts add up to the run's sim_s
        "time_s_median": {k: _median([sum(t.get(k, 0.0) for t in r.time_s) / len(r.time_s) for r in runs
                                      if r.finished]) for k in PARTS},
        "min_distance_m": floor_mm(min(r.min_distance_m for r in runs)) if runs else None,
        "runs": [r.as_dict() for r in runs],
    }


def _median(values: Sequence[float]) -> float | None:
    v = sorted(values)
    if not v:
        return None
    m = len(v) // 2
    return round(v[m] if len(v) % 2 else 0.5 * (v[m - 1] + v[m]), 3)
