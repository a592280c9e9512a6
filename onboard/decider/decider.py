"""One truck's decision, taken once per decision step: :class:`Decider`.

It answers a :class:`~onboard.decider.decision.DecisionRequest` (the Controller's snapshot of the tick that
found a decision due) with a :class:`~onboard.decider.decision.Decision`:

1. the task belief (:mod:`onboard.decider.task_belief`) steps at the request's cell: a service starts, goes on or ends;
2. the loads remaining, from the truck's own and its peers' broadcast ``delivered`` counts; none left ends the
   task, and the truck holds;
3. the observation (:class:`onboard.contract.observation.TruckObservation`): its own cell and load belief, each peer's
   broadcast cell, load and service (a peer not heard yet: at its start), the loads remaining;
4. the actor's greedy action for it (a wait while in service);
5. the standstill breaker (:mod:`onboard.decider.standstill`): a wait the policy would keep on an unchanging
   observation is drawn out of;
6. the capacity hold (:mod:`onboard.decider.capacity_hold`): a move into a one-truck cell a peer occupies waits, on
   the waiting spot of its own lane.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from onboard.contract.actions import WAIT
from onboard.contract.observation import TruckObservation, site_obs_dim
from onboard.contract.site import Site
from onboard.control.drive_profile import DriveProfile
from onboard.control.pursuit import cell_centre_m
from onboard.decider.capacity_hold import held, hold_spot
from onboard.decider.decision import Decision, DecisionRequest
from onboard.decider.standstill import StandstillBreaker
from onboard.decider.task_belief import TaskBelief

AT_NODE_UNITS = 0.3  # "standing at the node": close enough for the excavator to load it
STILL_AT_NODE_UNITS = 0.4  # ... and, once in service, still there (a margin for estimate noise at the edge)


class Actor(Protocol):
    """What the Decider needs of a policy: the greedy action for one observation."""

    def act(self, obs: np.ndarray) -> int: ...


class Decider:
    """Task belief, observation, actor, standstill breaker and capacity hold of truck ``truck``."""

    def __init__(self, site: Site, truck: int, actor: Actor, profile: DriveProfile) -> None:
        self.site, self.truck, self.actor = site, truck, actor
        self.paths = profile.make_follower(truck)  # read only: where an action leads, and a move's lane
        self.task = TaskBelief()
        self.standstill = StandstillBreaker(truck)
        self.decisions = 0
        self.decisions_at_done: int | None = None
        self.holds = 0  # decisions whose move waited for a one-truck cell to clear
        s = site.scale_m
        self._at_node_m, self._still_at_node_m = AT_NODE_UNITS * s, STILL_AT_NODE_UNITS * s
        self._centres = [cell_centre_m(site, c) for c in range(site.graph.n_cells)]
        self._start_cells = [site.node_index[site.starts[p]] for p in range(site.n_trucks)]
        n = site.n_trucks
        self._cells, self._loaded, self._service = [0] * n, [False] * n, [False] * n
        # Built in place, straight into the actor's bound input where it has one (OnnxActor does).
        bound = getattr(actor, "input", None)
        fits = isinstance(bound, np.ndarray) and bound.shape == (site_obs_dim(site),) and bound.dtype == np.float32
        self.obs = TruckObservation(truck, n, site.graph.n_cells, site.task.target_loads, out=bound if fits else None)
        self._probs = getattr(actor, "probs", None)

    def decide(self, r: DecisionRequest) -> Decision:
        site, task, cell = self.site, self.task, r.cell
        cx, cy = self._centres[cell]
        at_node_m = self._still_at_node_m if task.in_service else self._at_node_m
        event = task.on_decision(site, cell, math.hypot(r.x_m - cx, r.y_m - cy) <= at_node_m)
        remaining = site.task.target_loads - task.delivered
        cells, loaded, service = self._cells, self._loaded, self._service
        n_trucks, n_cells = len(cells), site.graph.n_cells
        for i in range(n_trucks):
            cells[i], loaded[i], service[i] = self._start_cells[i], False, False  # not heard yet: at its start
        for p in r.peers:
            s = p.state
            if 0 <= s.truck < n_trucks and 0 <= s.cell < n_cells:
                cells[s.truck], loaded[s.truck], service[s.truck] = s.cell, s.loaded, s.in_service
                remaining -= s.delivered
        if remaining <= 0:  # the task is over: the environment would have ended the episode before this step
            self.decisions_at_done = self.decisions
            return Decision(r, WAIT, cell, False, None, "done", True, None)
        cells[self.truck], loaded[self.truck], service[self.truck] = cell, task.loaded, task.in_service
        obs = self.obs.build(cells, loaded, service, remaining)
        action = WAIT if task.in_service else int(self.actor.act(obs))
        wanted = self.paths.target_of(cell, action)
        hold = wanted != cell and held(site, self.truck, cell, wanted, r.peers)
        if not task.in_service:  # a wait, or a move that must wait, on an unchanging observation: a draw
            drawn = self.standstill.choose(obs, action, wanted == cell or hold, self._probs)
            if drawn != action:
                action, wanted = drawn, self.paths.target_of(cell, drawn)
                hold = wanted != cell and held(site, self.truck, cell, wanted, r.peers)
        spot = None
        if hold:
            action = WAIT
            self.holds += 1
            spot = hold_spot(site, self.paths, cell, wanted)
        self.decisions += 1
        return Decision(r, action, wanted, hold, spot, event, False, obs.copy())
