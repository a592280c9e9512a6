"""One truck's control logic, clock-free and link-free: :class:`TruckRuntime`, a Controller and a Decider.

* :class:`~onboard.control.controller.Controller`, every tick: estimation, the behaviour table, path
  following, safety. Its tick ends with the command to send, and a decision request when one is due.
* :class:`~onboard.decider.decider.Decider`, once per decision step: task belief, observation, actor,
  standstill breaker, capacity hold.

The decision is off the tick's critical path: :meth:`TruckRuntime.control` computes the tick's command, the
caller sends it, then :meth:`TruckRuntime.decide` answers the tick's request in the slack before the next
tick; the answer drives from the next tick on. :meth:`TruckRuntime.tick` is both, for callers with nothing to
send in between. :mod:`onboard.runtime.loop` is the process around it (bundle, links, clock).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from onboard.contract.messages import Message
from onboard.contract.site import Site
from onboard.control.behaviours import MakeWay, StandoffEscape
from onboard.control.controller import Controller, TickResult
from onboard.control.drive_profile import DriveProfile
from onboard.control.safety import SafetyConfig
from onboard.decider.decider import Actor, Decider
from onboard.decider.decision import Decision, DecisionRequest
from onboard.decider.task_belief import TaskBelief
from onboard.runtime.stats import Samples

__all__ = ["Actor", "TickResult", "TruckRuntime"]


class TruckRuntime:
    """One truck's Controller and Decider, and the timing of its decisions."""

    def __init__(self, site: Site, truck: int, actor: Actor, profile: DriveProfile | None = None, *,
                 expected_peers: Sequence[int] | None = None, safety_config: SafetyConfig | None = None) -> None:
        self.site, self.truck = site, truck
        self.profile = profile or DriveProfile(site)
        self.step_s = self.profile.step_s
        self.decider = Decider(site, truck, actor, self.profile)
        self.controller = Controller(site, truck, self.profile, self.decider.task, expected_peers=expected_peers,
                                     safety_config=safety_config)
        self.decision_us = Samples()
        self._request: DecisionRequest | None = None

    def on_message(self, msg: Message, now: float) -> bool:
        """Feed one received message; returns True for an e-stop (which the caller may relay)."""
        return self.controller.on_message(msg, now)

    def control(self, now: float) -> TickResult:
        """The tick: apply the last decision, compute and return the command (and any decision request)."""
        result = self.controller.tick(now)
        self._request = result.request
        return result

    def decide(self) -> Decision | None:
        """Answer the last tick's decision request, if it made one; the answer drives from the next tick."""
        request, self._request = self._request, None
        if request is None:
            return None
        t0 = time.perf_counter()
        decision = self.decider.decide(request)
        self.decision_us.add((time.perf_counter() - t0) * 1e6)
        self.controller.answer(decision)
        return decision

    def tick(self, now: float) -> TickResult:
        """:meth:`control` then :meth:`decide`; the result carries the decision as ``answer``."""
        result = self.control(now)
        result.answer = self.decide()
        return result

    @property
    def task(self) -> TaskBelief:
        """The truck's task belief: the Decider's, which the Controller reads."""
        return self.decider.task

    @task.setter
    def task(self, belief: TaskBelief) -> None:
        self.decider.task = self.controller.task = belief

    def counts(self) -> dict[str, object]:
        """What the truck did, for the summaries: decisions, holds, the ticks each behaviour drove."""
        c, d = self.controller, self.decider
        return {
            "decisions": d.decisions,
            "decisions_at_done": d.decisions_at_done,
            "holds": d.holds + c.aborted_moves,  # decisions held for a one-truck cell, and moves stopped on the way
            "aborted_moves": c.aborted_moves,
            "standstill_draws": d.standstill.draws,
            "standoff_escapes": c.behaviour(StandoffEscape).escapes,
            "made_way_off_path_ticks": c.behaviour(MakeWay).off_path_ticks,
            "behaviour_ticks": {b.name: b.ticks for b in c.behaviours},
            "aborted_services": d.task.aborted,
            "state_updates": c.state_updates,
        }

    def force_decision(self) -> None:
        """Take a decision at the next tick whatever the schedule says (the bench times decisions with it)."""
        self.controller.force_decision()
