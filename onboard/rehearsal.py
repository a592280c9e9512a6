"""Rehearsing a decision just before the tick that may take it: :class:`Rehearsal`.

On this shared machine what a decision runs through (the compiled decision path, numpy, onnxruntime, their
data) is largely out of the caches 20 ms after the last tick: a decision taken then costs 2–3 times one taken
right after another (BENCHMARKS.md, "Rehearsing the decision"). Running only the actor to no effect before
the tick (this loop's warm-up until 2026-12-21) brought back onnxruntime's part; rehearsing the whole decision
brings back the rest.

A rehearsal is a decision taken by an understudy: a second :class:`~onboard.truck_runtime.TruckRuntime` of the
same truck, site and drive profile, holding the live runtime's actor (its ONNX session, weights and bound
buffers) and nothing else of it. The understudy stands at the truck's start cell, armed, with each peer heard
at its own start cell. Each rehearsal feeds it what a tick's drain feeds (a firmware status, a position fix,
the peers' states) and runs a tick with a decision forced, on its own clock: the same code and the same model
as a real decision, on data of its own. What it decides is dropped. The one thing of the live runtime it
writes is the actor's bound input, which every real decision fills before it runs the actor.
"""

from __future__ import annotations

from collections.abc import Sequence

from onboard.drive_profile import DriveProfile
from onboard.messages import FirmwareStatus, Message, PositionFix, TruckState
from onboard.runtime_stats import Samples
from onboard.site import Site
from onboard.task_belief import TaskBelief
from onboard.truck_runtime import Actor, TruckRuntime

BRING_UP_TICKS = 20  # ticks of the understudy's bring-up: armed, fixed and operating (the safety layer passed it)
STEP_S = 0.02  # the understudy's clock advances this much per rehearsal: one control period at 50 Hz
TIMES_KEPT = 256  # the understudy's ring of decision times (the live runtime keeps 131,072: 1 MB once filled)


def bring_up(core: TruckRuntime, messages: Sequence[Message], t: float, ticks: int = BRING_UP_TICKS) -> float:
    """Bring ``core`` up as its loop would: ``ticks`` times, :data:`STEP_S` apart after ``t``, feed it ``messages``
    (its firmware's status, a fix, its peers' states) and tick, so that it is armed, fixed and operating.
    Returns its clock's last time. The bench's decision harness brings its runtime up so too."""
    for _ in range(ticks):
        t += STEP_S
        for msg in messages:
            core.on_message(msg, t)
        core.tick(t)
    return t


class Rehearsal:
    """An understudy of truck ``truck`` that takes one decision per :meth:`run`, to no effect on anything else."""

    def __init__(self, site: Site, truck: int, actor: Actor, profile: DriveProfile | None = None) -> None:
        self.understudy = core = TruckRuntime(site, truck, actor, profile)
        core.decision_us = Samples(TIMES_KEPT)  # nobody reads a rehearsal's times: not a megabyte of them
        core.decision_split = None  # nor where they went
        s = site.scale_m
        start = site.node_index[site.starts[truck]]
        x, y = (float(v) * s for v in site.graph.cell_xy[start])
        self._messages = [FirmwareStatus(truck, True, False, 0.0, 0.0, 7.4), PositionFix(truck, x, y, 0.02)]
        for p in range(site.n_trucks):
            if p != truck:
                c = site.node_index[site.starts[p]]
                px, py = (float(v) * s for v in site.graph.cell_xy[c])
                self._messages.append(TruckState(p, px, py, 0.0, 0.0, c, False, False, 0, 0))
        self.t = bring_up(core, self._messages, 0.0)
        self.rehearsals = 0

    def run(self) -> None:
        """One rehearsed decision: what a deciding tick runs, on the understudy."""
        core = self.understudy
        core.task = TaskBelief()  # a load it "delivers" standing still would end its task, and its decisions
        self.t += STEP_S
        t = self.t
        for msg in self._messages:
            core.on_message(msg, t)
        core.force_decision()
        core.tick(t)
        self.rehearsals += 1
