"""The centralised planner beyond breadth-first search: a time-expanded CP-SAT model of the test task.

One central planner chooses every truck's move at every step; the fewest steps it can find is an upper
bound on the optimum, and the solver's proven objective bound is a lower bound. Where the two meet the
optimum is exact. This is not a decision rule for trucks (they decide alone); it is the yardstick.

The model is of exactly the rules of :mod:`trainer.env.vector`:

* Each truck walks its own *truck-state graph*: a state is (cell, loaded, service steps left). From an
  idle state a truck waits or moves to a neighbouring cell; arriving empty at the excavator (or staying
  there empty) starts ``load_steps`` of loading, arriving loaded at the fill area starts ``dump_steps`` of
  dumping; a truck in service stays put and counts down. Unrolled over steps ``0..H``: one literal per
  truck, step and state it can reach by then, exactly one true per truck and step, and each implying
  one of its successors at the next step (clauses, which CP-SAT's SAT core propagates well; an arc-flow
  form of the same graph gave a tighter relaxation but found no better plan).
* Capacity: at every step the trucks in a cell are at most its capacity (the excavator, the fill area
  and every cell inside a single-lane road hold one truck).
* Head-on single lanes: two trucks may not swap cells over a single-lane link in one step (they would
  pass each other): a clause per link, step and pair of trucks.
* The makespan is the first step at which ``target_loads`` loads have been dumped; it is minimised.

That is the environment's outcome set: a joint move the environment lets through is one whose end cells
respect capacity and in which no pair swaps over a single-lane link, and choosing exactly those moves
(and waits for the rest) makes the environment let them all through. A plan is replayed through
:class:`VectorEnv` as a check.

Good practice that keeps it fast: the horizon is the steps of the best rule's plan, that plan is the
solver's hint (a feasible upper bound as soon as presolve ends), each truck's states are only those it
can reach by each step, and trucks that start in the same state are ordered (they are interchangeable).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from ortools.sat.python import cp_model

from onboard.contract.site import UNLIMITED
from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv

TruckState = tuple[int, bool, int]  # cell, loaded, service steps left
Progress = Callable[[dict], None]


@dataclass
class PlanResult:
    """Bounds on the test task's fewest steps, and the best plan found."""

    site: str
    status: str  # OPTIMAL, FEASIBLE, INFEASIBLE or UNKNOWN (CP-SAT's)
    lower_bound: int
    upper_bound: int | None
    plan: list[list[int]]  # [step][truck] actions of the upper bound's plan
    replayed: bool | None  # the plan, stepped through VectorEnv, finished in upper_bound steps (None: no plan)
    horizon: int
    seconds: float
    workers: int
    variables: int = 0
    history: list[dict] = field(default_factory=list)  # the incumbents and bounds as they came

    @property
    def exact(self) -> bool:
        return self.upper_bound is not None and self.lower_bound >= self.upper_bound

    @property
    def gap(self) -> float | None:
        """(upper - lower) / upper, as MIP solvers report it; 0 when proven optimal."""
        if self.upper_bound is None:
            return None
        return max(0.0, (self.upper_bound - self.lower_bound) / self.upper_bound)

    def as_json(self) -> dict:
        return {
            "site": self.site,
            "method": "cp-sat",
            "status": self.status,
            "exact": self.exact,
            "optimal_steps": self.upper_bound if self.exact else None,
            "lower_bound": self.lower_bound,
            "upper_bound": self.upper_bound,
            "gap": None if self.gap is None else round(self.gap, 4),
            "replayed": self.replayed,
            "horizon": self.horizon,
            "workers": self.workers,
            "variables": self.variables,
            "seconds": round(self.seconds, 3),
            "plan": self.plan,
        }


class TruckStates:
    """One truck's state graph on a site: the successors of every state, as the environment steps it."""

    def __init__(self, env: VectorEnv) -> None:
        g = env.site.graph
        self.env = env
        self.load, self.dump = g.load_cells, g.dump_cells
        self.exits = g.exits
        self.load_steps, self.dump_steps = env.task.load_steps, env.task.dump_steps

    def successors(self, s: TruckState) -> list[TruckState]:
        """The states a truck in ``s`` can be in one step later (waiting first, then each exit)."""
        cell, loaded, timer = s
        if timer > 0:  # in service: stays and counts down; loaded at the excavator, empty after dumping
            if timer > 1:
                return [(cell, loaded, timer - 1)]
            return [(cell, bool(self.load[cell]) or (loaded and not self.dump[cell]), 0)]
        out = []
        for nxt in [cell, *(c for c in self.exits[cell] if c >= 0)]:
            if self.load[nxt] and not loaded:
                out.append((nxt, False, self.load_steps))
            elif self.dump[nxt] and loaded:
                out.append((nxt, True, self.dump_steps))
            else:
                out.append((nxt, loaded, 0))
        return out

    def delivers(self, s: TruckState) -> bool:
        """A step from ``s`` finishes dumping a load."""
        return s[2] == 1 and bool(self.dump[s[0]])

    def action(self, src: TruckState, dst: TruckState) -> int:
        """The action that takes a truck from ``src`` to ``dst`` (0, a wait, in service or staying)."""
        if src[0] == dst[0]:
            return 0
        return 1 + self.exits[src[0]].index(dst[0])


def plan_states(env: VectorEnv, plan: list[list[int]]) -> list[list[TruckState]]:
    """Each truck's state at steps ``0..len(plan)`` as ``plan`` is stepped through ``env`` (batch 1)."""
    env.reset()
    states = [_truck_states(env)]
    for actions in plan:
        env.step(np.asarray(actions, dtype=np.int64)[:, None])
        states.append(_truck_states(env))
    return [list(per_truck) for per_truck in zip(*states, strict=True)]


def _truck_states(env: VectorEnv) -> list[TruckState]:
    s = env.state
    return [(int(s.cell[i, 0]), bool(s.loaded[i, 0]), int(s.timer[i, 0])) for i in range(env.n_trucks)]


def replay(config: TaskConfig, plan: list[list[int]]) -> int | None:
    """Steps ``plan`` takes to finish the test task in :class:`VectorEnv`, or None if it does not finish."""
    env = VectorEnv(config.with_overrides(mode="test"), batch=1)
    env.reset()
    for t, actions in enumerate(plan, start=1):
        _, _, term, _, _ = env.step(np.asarray(actions, dtype=np.int64)[:, None])
        if term[0]:
            return t
    return None


class _StateModel:
    """The time-expanded model of one site and horizon: a literal per truck, step and state."""

    def __init__(self, env: VectorEnv, horizon: int, symmetry: bool) -> None:
        self.env = env
        self.horizon = horizon
        self.graph = TruckStates(env)
        m = cp_model.CpModel()
        self.model = m
        g = env.site.graph
        n, h = env.n_trucks, horizon
        starts = [(int(env.state.cell[i, 0]), bool(env.state.loaded[i, 0]), int(env.state.timer[i, 0]))
                  for i in range(n)]
        # states[i][t]: {state: literal} of truck i at step t
        self.states: list[list[dict[TruckState, cp_model.IntVar]]] = []
        position: list[list[dict[int, cp_model.IntVar]]] = []  # [i][t][cell]: truck i is in cell at step t
        deliveries: list[list[cp_model.IntVar]] = [[] for _ in range(h)]
        cells_of: dict[tuple[int, int], list[cp_model.IntVar]] = {}
        for i in range(n):
            layers: list[dict[TruckState, cp_model.IntVar]] = []
            layer = {starts[i]}
            for _ in range(h + 1):
                lits = {st: m.NewBoolVar("") for st in sorted(layer)}
                m.AddExactlyOne(lits.values())
                layers.append(lits)
                layer = {nxt for st in lits for nxt in self.graph.successors(st)}
            m.Add(layers[0][starts[i]] == 1)
            pos_i = []
            for t, lits in enumerate(layers):
                by_cell: dict[int, list[cp_model.IntVar]] = {}
                for st, lit in lits.items():
                    by_cell.setdefault(st[0], []).append(lit)
                    if t < h:
                        m.AddBoolOr([lit.Not(), *(layers[t + 1][nxt] for nxt in self.graph.successors(st))])
                        if self.graph.delivers(st):
                            deliveries[t].append(lit)
                pos: dict[int, cp_model.IntVar] = {}
                for c, group in by_cell.items():
                    if len(group) == 1:
                        pos[c] = group[0]
                    else:
                        pos[c] = m.NewBoolVar("")
                        m.Add(pos[c] == sum(group))
                    cells_of.setdefault((t, c), []).append(pos[c])
                pos_i.append(pos)
            position.append(pos_i)
            self.states.append(layers)
        cap = g.capacity
        for (_, c), lits in cells_of.items():
            if cap[c] < UNLIMITED and len(lits) > cap[c]:
                if cap[c] == 1:
                    m.AddAtMostOne(lits)
                else:
                    m.Add(sum(lits) <= int(cap[c]))
        links = [(int(a), int(b)) for a, b in zip(*np.nonzero(np.triu(g.single_link)), strict=True)]
        for t in range(h):
            for c1, c2 in links:
                for i in range(n):
                    fwd = (position[i][t].get(c1), position[i][t + 1].get(c2))
                    if fwd[0] is None or fwd[1] is None:
                        continue
                    for j in range(n):
                        back = (position[j][t].get(c2), position[j][t + 1].get(c1))
                        if j == i or back[0] is None or back[1] is None:
                            continue
                        m.AddBoolOr([fwd[0].Not(), fwd[1].Not(), back[0].Not(), back[1].Not()])
        target = env.task.target_loads
        self.done = [m.NewBoolVar("") for _ in range(h)]
        dumped = 0
        for t in range(h):
            dumped = dumped + sum(deliveries[t])
            m.Add(dumped >= target * self.done[t])
            if t > 0:
                m.AddImplication(self.done[t - 1], self.done[t])
        m.Add(self.done[h - 1] == 1)
        m.Minimize(1 + sum(1 - d for d in self.done))
        if symmetry:
            for i in range(n):
                for j in range(i + 1, n):
                    if starts[i] == starts[j]:
                        # interchangeable trucks: the lower id dumps no fewer loads (a chain orders a group)
                        m.Add(sum(self._deliveries(i)) >= sum(self._deliveries(j)))
                        break
        self.variables = len(m.Proto().variables)

    def _deliveries(self, i: int) -> list[cp_model.IntVar]:
        return [lit for layer in self.states[i][: self.horizon] for st, lit in layer.items() if self.graph.delivers(st)]

    def hint(self, states: list[list[TruckState]], steps: int) -> None:
        """Hint every literal with a plan's truck states (``states[i][t]``); done from ``steps`` on."""
        for i, layers in enumerate(self.states):
            path = list(states[i])
            while len(path) <= self.horizon:
                path.append(self.graph.successors(path[-1])[0])
            for t, lits in enumerate(layers):
                for st, lit in lits.items():
                    self.model.AddHint(lit, st == path[t])
        for t, d in enumerate(self.done):
            self.model.AddHint(d, t + 1 >= steps)

    def plan(self, solver: cp_model.CpSolver, steps: int) -> list[list[int]]:
        paths = [[next(st for st, lit in layer.items() if solver.BooleanValue(lit)) for layer in layers[: steps + 1]]
                 for layers in self.states]
        return [[self.graph.action(p[t], p[t + 1]) for p in paths] for t in range(steps)]




class _Reporter(cp_model.CpSolverSolutionCallback):
    def __init__(self, started: float, floor: int, history: list[dict], progress: Progress | None) -> None:
        super().__init__()
        self.started, self.floor, self.history, self.progress = started, floor, history, progress

    def on_solution_callback(self) -> None:
        self._report(round(self.ObjectiveValue()), max(self.floor, int(np.ceil(self.BestObjectiveBound()))))

    def bound(self, value: float) -> None:
        last = self.history[-1]["upper_bound"] if self.history else None
        self._report(last, max(self.floor, int(np.ceil(value))))

    def _report(self, upper: int | None, lower: int) -> None:
        event = {"seconds": round(time.perf_counter() - self.started, 2), "upper_bound": upper, "lower_bound": lower}
        self.history.append(event)
        if self.progress:
            self.progress(event)


def default_workers() -> int:
    return max(1, min(8, os.cpu_count() or 1))


def plan_cpsat(
    config: TaskConfig | None = None,
    *,
    hint: list[list[int]] | None = None,
    horizon: int | None = None,
    time_limit_s: float = 60.0,
    workers: int | None = None,
    floor: int = 1,
    symmetry: bool = True,
    seed: int = 0,
    progress: Progress | None = None,
) -> PlanResult:
    """Bounds on the fewest steps of ``config``'s test task by CP-SAT, within ``time_limit_s``.

    ``hint``: a plan that finishes ([step][truck] actions, e.g. the best rule's); its length is the
    horizon unless ``horizon`` is given (default without either: the test step limit). ``floor``: a lower
    bound already proven (e.g. :func:`trainer.planning.optimal.lower_bound`), reported when CP-SAT's is
    weaker.
    """
    config = (config or TaskConfig()).with_overrides(mode="test")
    started = time.perf_counter()
    env = VectorEnv(config, batch=1)
    hint_steps = replay(config, hint) if hint else None
    if hint and hint_steps is None:
        raise ValueError("hint: the plan does not finish the test task")
    h = horizon or hint_steps or env.step_limit
    if hint and hint_steps is not None and hint_steps <= floor and hint_steps <= h:  # the hint meets the bound
        return PlanResult(env.site.name, "OPTIMAL", hint_steps, hint_steps, [list(a) for a in hint[:hint_steps]],
                          True, h, time.perf_counter() - started, workers or default_workers())
    model = _StateModel(env, h, symmetry)
    for d in model.done[: max(0, min(h, floor - 1))]:  # nothing finishes before the proven bound
        model.model.Add(d == 0)
    if hint and hint_steps is not None and hint_steps <= h:
        model.hint(plan_states(env, hint[:hint_steps]), hint_steps)
    solver = cp_model.CpSolver()
    workers = workers or default_workers()
    solver.parameters.max_time_in_seconds = max(0.01, time_limit_s - (time.perf_counter() - started))
    solver.parameters.num_workers = workers
    solver.parameters.random_seed = seed
    history: list[dict] = []
    reporter = _Reporter(started, floor, history, progress)
    solver.best_bound_callback = reporter.bound
    status = solver.Solve(model.model, reporter)
    name = solver.StatusName(status)
    if status in (cp_model.OPTIMAL, cp_model.FEASIBLE):
        upper = round(solver.ObjectiveValue())
        lower = upper if status == cp_model.OPTIMAL else max(floor, int(np.ceil(solver.BestObjectiveBound())))
        plan = model.plan(solver, upper)
        replayed = replay(config, plan) == upper
    else:
        # INFEASIBLE: nothing finishes within the horizon, so the optimum is beyond it
        upper, plan, replayed = None, [], None
        lower = h + 1 if status == cp_model.INFEASIBLE else floor
    return PlanResult(env.site.name, name, max(floor, lower), upper, plan, replayed, h,
                      time.perf_counter() - started, workers, model.variables, history)
