"""Where a truck's time goes in the loop: every control tick of a lockstep run, put in one part.

The parts of one truck add up to the run's simulated time, tick by tick:

* ``driving`` — the time its distance covered would take at nominal speed;
* ``slowing`` — the rest of its ticks on a move: below nominal speed by its own profile (into a cell
  boundary, through a turn, speeding up);
* ``capped`` — ... below it because the safety layer cut the move's speed or vetoed it (peers close, a lease);
* ``deciding`` — arrived, standing for the decision of what next;
* ``service`` — standing for the excavator or the fill area;
* ``held`` — waiting for a one-truck cell to clear;
* ``wait`` — waiting by its policy's choice;
* the behaviours that are neither a move nor a wait: ``settle``, ``make-way``, ``standoff-escape``, ``road-return``;
* ``start`` — before the safety layer first passed a command; ``done`` — after its task was over;
  ``stalled`` — its runtime stopped (``stall_ms``).
"""

from __future__ import annotations

from collections import Counter

from onboard.control.controller import TickResult
from onboard.runtime.truck import TruckRuntime

SPEED_EPS_MPS = 1e-6

PARTS = ("driving", "slowing", "capped", "deciding", "service", "held", "wait", "settle", "make-way",
         "standoff-escape", "road-return", "start", "done", "stalled")


class PaceLog:
    """The parts of each truck's time over a run, tick by tick (:meth:`add`)."""

    def __init__(self, trucks: int, dt_s: float, nominal_speed_mps: float) -> None:
        self.dt_s, self.nominal = dt_s, nominal_speed_mps
        self.parts: list[Counter[str]] = [Counter() for _ in range(trucks)]

    def stalled(self, truck: int) -> None:
        self.parts[truck]["stalled"] += self.dt_s

    def add(self, truck: int, core: TruckRuntime, result: TickResult, true_speed_mps: float) -> None:
        """One tick of ``truck``: what its runtime did (before the decision of the tick, which drives from the next)
        and how fast the truck really went over the tick."""
        parts, dt, ctl = self.parts[truck], self.dt_s, core.controller
        if not ctl.operating:
            parts["start"] += dt
        elif ctl.task_done:
            parts["done"] += dt
        elif result.behaviour == "move":
            if result.request is not None and result.drive.speed_mps == 0.0 and result.proposed.speed_mps == 0.0:
                parts["deciding"] += dt
                return
            at_pace = min(abs(true_speed_mps) / self.nominal, 1.0) * dt
            parts["driving"] += at_pace
            cut = result.decision.vetoed or abs(result.drive.speed_mps) < abs(result.proposed.speed_mps) - SPEED_EPS_MPS
            parts["capped" if cut else "slowing"] += dt - at_pace
        elif result.behaviour in ("stand", "hold-spot"):
            if core.task.in_service:
                parts["service"] += dt
            elif ctl.holding:
                parts["held"] += dt
            else:
                parts["wait"] += dt
        else:
            parts[result.behaviour] += dt

    def per_truck(self) -> list[dict[str, float]]:
        return [{k: round(c[k], 3) for k in PARTS if c[k] > 0.0} for c in self.parts]
