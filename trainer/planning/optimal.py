"""The exact optimum of the test task: breadth-first search over the joint state.

Every environment step costs one, so the fewest steps to deliver
``target_loads`` is the depth of the first goal state a breadth-first search
reaches. The search expands each layer of distinct joint states with every
joint action at once, through the environment's own
:meth:`VectorEnv.transition` — so the optimum is of exactly the dynamics the
trucks are trained and tested on — and deduplicates the successors by a packed
integer key (cell, load, service timer of every truck, loads delivered).

Where the reachable joint state space is too large (``max_states``), the
search stops and reports bounds instead: a lower bound from a relaxation
(each truck alone on the site, loads split between trucks in the best way, and
the excavator serving one truck at a time) and, if given, an upper bound from a
policy that finished (the greedy dispatcher).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from trainer.env.task import TaskConfig
from trainer.env.vector import EnvState, VectorEnv


@dataclass
class OptimalResult:
    site: str
    optimal_steps: int | None
    plan: list[list[int]]  # [step][truck] actions; empty unless exact
    exact: bool
    lower_bound: int
    upper_bound: int | None
    states_explored: int
    seconds: float

    def as_json(self) -> dict:
        out: dict = {
            "site": self.site,
            "optimal_steps": self.optimal_steps,
            "plan": self.plan,
            "exact": self.exact,
            "states_explored": self.states_explored,
            "seconds": round(self.seconds, 3),
        }
        if not self.exact:
            out["lower_bound"] = self.lower_bound
            out["upper_bound"] = self.upper_bound
        return out


class _Keys:
    """Packs a joint state into one int64 and back."""

    def __init__(self, env: VectorEnv) -> None:
        self.n = env.n_trucks
        self.timers = max(env.task.load_steps, env.task.dump_steps) + 1
        self.per_truck = env.n_cells * 2 * self.timers
        if (env.task.target_loads + 1) * self.per_truck**self.n >= 2**62:
            raise ValueError("joint state does not fit a 64-bit key")

    def pack(self, s: EnvState) -> np.ndarray:
        key = s.delivered.astype(np.int64)
        for i in reversed(range(self.n)):
            code = (s.cell[i].astype(np.int64) * 2 + s.loaded[i]) * self.timers + s.timer[i]
            key = key * self.per_truck + code
        return key

    def unpack(self, key: np.ndarray) -> EnvState:
        key = key.astype(np.int64).copy()
        cells, loaded, timers = [], [], []
        for _ in range(self.n):
            code = key % self.per_truck
            key //= self.per_truck
            timers.append(code % self.timers)
            code //= self.timers
            loaded.append(code % 2 == 1)
            cells.append(code // 2)
        b = key.shape[0]
        return EnvState(
            np.asarray(cells, dtype=np.int32),
            np.asarray(loaded, dtype=bool),
            np.asarray(timers, dtype=np.int32),
            key.astype(np.int32),
            np.zeros(b, dtype=np.int32),
        )


def lower_bound(env: VectorEnv) -> int:
    """An admissible bound: no interaction between trucks can make them faster than this."""
    g = env.site.graph
    task = env.task
    load, dump = g.load_cells, g.dump_cells
    d_ld = int(g.distance[np.ix_(load, dump)].min())
    d_dl = int(g.distance[np.ix_(dump, load)].min())
    starts = env.state.cell[:, 0]
    to_load = g.distance[starts][:, load].min(axis=1)
    service = task.load_steps + task.dump_steps

    def alone(i: int, k: int) -> int:  # truck i alone delivering k loads
        if k == 0:
            return 0
        return int(to_load[i]) + k * (service + d_ld) + (k - 1) * d_dl

    n, target = env.n_trucks, task.target_loads
    # the fewest steps T by which the trucks, each alone, can deliver target loads between them: each truck
    # delivers the most loads it can by T (alone(i, k) grows with k), the smallest T whose sum reaches target
    bound = 0
    while sum(max((k for k in range(target + 1) if alone(i, k) <= bound), default=0) for i in range(n)) < target:
        bound += 1
    return max(bound, _excavator_bound(env))


def _excavator_bound(env: VectorEnv) -> int:
    """The excavators' throughput: an excavator holding ``c`` trucks starts at most ``c`` loadings every
    ``load_steps + 1`` steps (a truck leaves the step after it is loaded, the next one arrives then), from
    the first step a truck can be there; each load then still needs the drive to the nearest fill area and
    the dump. Nothing bounds an excavator that holds every truck at once (0 then)."""
    g = env.site.graph
    task = env.task
    loads = np.flatnonzero(g.load_cells)
    if (g.capacity[loads] >= env.n_trucks).any():
        return 0
    starts = env.state.cell[:, 0]
    first = np.maximum(1, g.distance[starts][:, loads].min(axis=0))  # a truck starting there begins at step 1
    tail = task.load_steps + g.distance[np.ix_(loads, np.flatnonzero(g.dump_cells))].min(axis=1) + task.dump_steps
    period = task.load_steps + 1
    bound = int((first + tail).min())
    while True:  # the fewest steps by which the excavators can have loaded and delivered target loads
        rounds = np.maximum(0, (bound - first - tail) // period + 1)
        if int((g.capacity[loads] * rounds).sum()) >= task.target_loads:
            return bound
        bound += 1


def solve(
    config: TaskConfig | None = None,
    max_states: int = 4_000_000,
    upper_bound: int | None = None,
) -> OptimalResult:
    """Breadth-first search for the fewest steps that finish the test task."""
    config = (config or TaskConfig()).with_overrides(mode="test")
    started = time.perf_counter()
    env = VectorEnv(config, batch=1)
    try:
        keys = _Keys(env)
    except ValueError:  # too many trucks and cells for a packed key: far beyond exact search anyway
        return OptimalResult(env.site.name, None, [], False, lower_bound(env), upper_bound, 0,
                             time.perf_counter() - started)
    n, a = env.n_trucks, env.n_actions
    joint = np.asarray(list(itertools.product(range(a), repeat=n)), dtype=np.int64).T  # (N, A^N)
    target = env.task.target_loads
    start_key = keys.pack(env.state)
    visited = np.sort(start_key)
    layers: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (keys, parent index, joint action index)
    frontier = start_key
    explored = 1
    limit = env.step_limit
    for depth in range(1, limit + 1):
        succ, parent, action = _expand(env, keys, frontier, joint, target)
        uniq, first = np.unique(succ, return_index=True)
        parent, action = parent[first], action[first]
        new = ~np.isin(uniq, visited, assume_unique=True)
        uniq, parent, action = uniq[new], parent[new], action[new]
        if uniq.size == 0:
            break
        layers.append((uniq, parent, action))
        goal = (uniq // keys.per_truck**n) >= target
        if goal.any():
            plan = _backtrack(layers, int(np.flatnonzero(goal)[0]), joint)
            return OptimalResult(
                env.site.name, depth, plan, True, depth, depth, explored + uniq.size, time.perf_counter() - started
            )
        explored += uniq.size
        if explored > max_states:
            break
        visited = np.union1d(visited, uniq)
        frontier = uniq
    return OptimalResult(
        env.site.name, None, [], False, lower_bound(env), upper_bound, explored, time.perf_counter() - started
    )


def _expand(
    env: VectorEnv, keys: _Keys, frontier: np.ndarray, joint: np.ndarray, target: int, chunk: int = 1 << 21
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every successor of every frontier state: keys, frontier index, joint action index."""
    n_joint = joint.shape[1]
    per_chunk = max(1, chunk // n_joint)
    succs, parents, actions = [], [], []
    for lo in range(0, frontier.shape[0], per_chunk):
        part = frontier[lo : lo + per_chunk]
        state = keys.unpack(np.repeat(part, n_joint))
        nxt, _ = env.transition(state, np.tile(joint, (1, part.shape[0])))
        nxt.delivered = np.minimum(nxt.delivered, target)
        succ = keys.pack(nxt)
        # drop the successors a chunk repeats (most joint actions lead to a few states)
        succ, first = np.unique(succ, return_index=True)
        succs.append(succ)
        parents.append(lo + first // n_joint)
        actions.append(first % n_joint)
    return np.concatenate(succs), np.concatenate(parents), np.concatenate(actions)


def _backtrack(
    layers: list[tuple[np.ndarray, np.ndarray, np.ndarray]], index: int, joint: np.ndarray
) -> list[list[int]]:
    plan = []
    for _, parent, action in reversed(layers):
        plan.append([int(x) for x in joint[:, action[index]]])
        index = int(parent[index])
    return plan[::-1]
