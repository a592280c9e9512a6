"""The whole fleet in one process on one simulated clock: deterministic, and faster than real time.

The SIL (:mod:`firmware_sim.sil`) runs every truck as its own process, talking over real links in
real time; what it finds cannot be replayed. Here the same pieces — the world (:class:`World`),
each truck's firmware (:class:`TruckFirmware`: arming, watchdog, noisy odometry and fixes,
outliers) and each truck's :class:`~onboard.truck_runtime.TruckRuntime` with its own actor — step together
at the control rate, without links: what a truck or its firmware sends reaches its addressees at
the next tick (one control period of latency, a quiet bus). The same seed gives the same run, bit
for bit, so a failure found here is replayed here; a run of seeds measures how often the runtime's
rules bring a swarm home.

Stalls (``stall_ms``) model what ``coophaul sim --stall-ms`` does to a runtime process with SIGSTOP:
every ``stall_every_s`` (0.5-1.5x, drawn from the seed) one truck's runtime, drawn at random, stops for
``stall_ms`` — it reads nothing, ticks not and sends nothing, while its firmware drives on the last
command until the watchdog and the world goes on. When it resumes it reads the backlog in one go and
stamps it as the real runtime does (:func:`onboard.arrival.in_send_order`, one batch: the CAN case).
"""

from __future__ import annotations

import os
import random
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from firmware_sim.firmware import FirmwareConfig, TruckFirmware
from firmware_sim.world import World, floor_mm
from onboard.arrival import in_send_order
from onboard.bundle import PublicKeyLike
from onboard.drive_profile import DriveProfile
from onboard.messages import FirmwareStatus, Message, PositionFix, period_s
from onboard.rehearsal import Rehearsal
from onboard.runtime import verified_actor
from onboard.site import Site
from onboard.truck_runtime import Actor, TruckRuntime

CONTROL_DT_S = 0.02  # the runtime's and the firmware's 50 Hz
T0_S = 100.0  # the simulated clock's start (any monotonic base)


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
    rehearsals: int = 0  # decisions rehearsed (``rehearse``), all trucks
    decisions: int = 0  # decisions taken, all trucks
    decisions_foreseen: int = 0  # ... at a tick that ``TruckRuntime.decision_ahead`` foresaw after the one before
    foreseen_ticks: int = 0  # ticks foreseen so, all trucks (those the runtime's loop wakes earlier for)

    def as_dict(self) -> dict[str, object]:
        return {"seed": self.seed, "finished": self.finished, "delivered": self.delivered,
                "target_loads": self.target_loads, "decision_steps": self.decision_steps,
                "sim_s": round(self.sim_s, 2), "collisions": self.collisions,
                "min_distance_m": floor_mm(self.min_distance_m), "vetoes": self.vetoes, "stalls": self.stalls,
                "rehearsals": self.rehearsals, "decisions": self.decisions,
                "decisions_foreseen": self.decisions_foreseen, "foreseen_ticks": self.foreseen_ticks}


def run_lockstep(site: Site, actors: Sequence[Actor], *, seed: int = 0, speedup: float = 6.0,
                 timeout_s: float = 120.0, firmware: FirmwareConfig | None = None,
                 stall_ms: float = 0.0, stall_every_s: float = 0.6, rehearse: bool = False,
                 foresee: bool = True) -> LockstepResult:
    """Run ``actors`` (truck ``i`` runs ``actors[i]``) on ``site`` until the task is done or ``timeout_s``
    simulated seconds have passed; with ``stall_ms``, stalling the runtimes (module doc); with ``rehearse``,
    rehearsing decisions before each tick as the runtime's loop does (:mod:`onboard.rehearsal`), which must
    change nothing of the run but its ``rehearsals``; with ``foresee`` (the default), counting the decisions
    each runtime foresaw after the tick before (``TruckRuntime.decision_ahead``, where its loop chooses how early
    to wake), which must change nothing of the run but those counts."""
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
    rehearsals = [Rehearsal(site, i, actors[i], profile) for i in range(n)] if rehearse else []
    fix_every = round(period_s(PositionFix) / CONTROL_DT_S)
    status_every = round(period_s(FirmwareStatus) / CONTROL_DT_S)
    inbox: list[list[Message]] = [[] for _ in range(n)]  # to each runtime, read at its next tick
    drained = [-float("inf")] * n  # when each runtime last read its inbox
    vetoes: Counter[str] = Counter()
    stall_s, stall_rng = stall_ms / 1e3, random.Random(f"coophaul-lockstep-stalls-{seed}")
    stalled_until = [-float("inf")] * n
    next_stall: float | None = None
    stalls = 0
    foreseen = [False] * n  # what each runtime's last tick foresaw of its next (the loop's margin)
    decisions = decisions_foreseen = foreseen_ticks = 0
    tick = 0
    while not world.finished and world.t < timeout_s:
        now = T0_S + tick * CONTROL_DT_S
        if stall_s > 0.0:
            if next_stall is None and all(c.operating for c in cores):  # start-up is not what is tested
                next_stall = now + stall_every_s * stall_rng.uniform(0.5, 1.5)
            if next_stall is not None and now >= next_stall:
                who = stall_rng.randrange(n)
                stalled_until[who] = now + stall_s
                next_stall = stalled_until[who] + stall_every_s * stall_rng.uniform(0.5, 1.5)
                stalls += 1
        running = [i for i in range(n) if now >= stalled_until[i]]
        for i in running:
            for t, _, msg in in_send_order((inbox[i],), now, drained[i]):
                cores[i].on_message(msg, t)
            inbox[i], drained[i] = [], now
            if rehearse and cores[i].may_decide:
                rehearsals[i].run()  # twice, as the loop's polled margin (onboard.pacing) before its tick
                rehearsals[i].run()
        before = [c.decisions for c in cores]
        results = [(i, cores[i].tick(now)) for i in running]
        for i, res in results:
            decided = cores[i].decisions > before[i]  # a decision taken (not the one that finds the task done)
            decisions += decided
            decisions_foreseen += decided and foreseen[i]
            foreseen[i] = foresee and cores[i].decision_ahead(now + CONTROL_DT_S)
            foreseen_ticks += foreseen[i]
            fws[i].on_message(res.drive, now)
            if res.arm is not None:
                fws[i].on_message(res.arm, now)
            if res.state is not None:
                for j in range(n):
                    if j != i:
                        inbox[j].append(res.state)
            vetoes.update(v.value for v in res.decision.reasons)
        world.step([fw.applied(now) for fw in fws], CONTROL_DT_S)
        for i, fw in enumerate(fws):
            truth = world.trucks[i].state
            if tick % status_every == 0:
                inbox[i].append(fw.status(truth))
            if tick % fix_every == i % fix_every:  # staggered, as the SIL's firmware server sends them
                fix = fw.fix(truth)
                if fix is not None:
                    inbox[i].append(fix)
        tick += 1
    steps = max((c.decisions_at_done if c.decisions_at_done is not None else c.decisions) for c in cores)
    return LockstepResult(seed, world.finished, world.delivered, world.target_loads, steps, world.t,
                          world.collisions, world.min_distance_m, dict(sorted(vetoes.items())), stalls,
                          sum(r.rehearsals for r in rehearsals), decisions, decisions_foreseen, foreseen_ticks)


def bundle_actors(bundle: str | os.PathLike, site: Site, public_key: PublicKeyLike, trucks: int | None = None
                  ) -> list[Actor]:
    """Each truck's actor from ``bundle``, verified as a truck verifies it
    (:func:`onboard.runtime.verified_actor`)."""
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
        "min_distance_m": floor_mm(min(r.min_distance_m for r in runs)) if runs else None,
        "runs": [r.as_dict() for r in runs],
    }
