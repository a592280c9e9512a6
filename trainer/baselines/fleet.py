"""Fleet-dispatch rules: the queue-aware dispatcher of mine fleet systems, and reroute-instead-of-yield.

Both use only what a truck observes onboard (every partner's cell, load and whether it is in service,
and the site map), as :func:`trainer.baselines.dispatch.greedy_policy` does, and keep its yield rule at
single-lane roads and one-truck cells; they differ in where a truck heads and by which route.

* ``reroute``: head for the nearest excavator (fill area when loaded), by the route with the least
  expected time: a single-lane road with partners on it coming the other way costs the wait until they
  are out (their distance to its near end), so a truck takes a bypass when the detour is shorter than
  that wait, and enters (or yields at) the single lane otherwise.
* ``queue-aware``: as ``reroute``, and the excavator or fill area itself is chosen by the least expected
  time to *finish service* there: the travel time by that route, then the queue it can see: partners in
  service there and partners that need the same service and will get there first (closer to it, by
  the plain distance, than to any other of its kind), each holding it for a service and a step to leave.

A truck predicts each partner's next move by the same rule, from the same observation (a partner's view
differs only in the order it lists the trucks), and then yields as the greedy dispatcher does.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable

import numpy as np

from onboard.contract.observation import decode
from onboard.contract.site import UNLIMITED, Site
from trainer.baselines.dispatch import Policy, RouteTables, yield_moves


class _Planner:
    """Expected-time routes and goals of one site, for a joint view (cells, loaded, in service by truck id)."""

    def __init__(self, site: Site, queue_aware: bool) -> None:
        self.rt = RouteTables(site)
        g = site.graph
        self.g = g
        self.queue_aware = queue_aware
        self.exits = g.exits
        self.goals = (np.flatnonzero(g.load_cells).tolist(), np.flatnonzero(g.dump_cells).tolist())
        self.service = (site.task.load_steps, site.task.dump_steps)
        self.capacity = g.capacity
        self.edge_chain = g.edge_cells
        self.edge_single = [e.single_lane for e in site.edges]
        # lane_entry[(u, v)] = edge: the link u -> v enters single-lane edge ``edge`` at its end u
        self.lane_entry: dict[tuple[int, int], int] = {}
        for e, chain in enumerate(g.edge_cells):
            if self.edge_single[e]:
                self.lane_entry[(chain[0], chain[1])] = e
                self.lane_entry[(chain[-1], chain[-2])] = e
        self.limited = g.capacity < UNLIMITED
        self._memo: dict[tuple, np.ndarray] = {}

    def _lane_wait(self, edge: int, end: int, cells: list[int], loaded: list[bool], me: int) -> int:
        """Steps until the partners on single-lane ``edge`` coming towards its end ``end`` are out of it."""
        d = self.rt.distance
        wait = 0
        for p, pc in enumerate(cells):
            if p == me or self.g.cell_edge[pc] != edge:
                continue
            heading = self.rt.nbr_ext[pc, self.rt.next_action[int(loaded[p]), pc]]
            if d[heading, end] < d[pc, end]:  # coming this way
                wait = max(wait, int(d[pc, end]))
        return wait

    def _times(self, src: int, cells: list[int], loaded: list[bool], me: int) -> tuple[list[int], list[int]]:
        """Expected steps from ``src`` to every cell, with lane waits, and the first cell of each route."""
        inf = 1 << 30
        n = len(self.exits)
        dist, first = [inf] * n, [-1] * n
        dist[src], first[src] = 0, src
        heap = [(0, src)]
        waits: dict[tuple[int, int], int] = {}
        while heap:
            du, u = heapq.heappop(heap)
            if du > dist[u]:
                continue
            for v in self.exits[u]:
                if v < 0:
                    continue
                cost = 1
                edge = self.lane_entry.get((u, v))
                if edge is not None and self.g.cell_edge[src] != edge:
                    if (u, v) not in waits:
                        waits[(u, v)] = self._lane_wait(edge, u, cells, loaded, me)
                    cost += waits[(u, v)]
                if du + cost < dist[v]:
                    dist[v] = du + cost
                    first[v] = v if u == src else first[u]
                    heapq.heappush(heap, (du + cost, v))
        return dist, first

    def _queue_finish(self, goal: int, arrive: int, kind: int, cells: list[int], loaded: list[bool],
                      service: list[bool], me: int) -> int:
        """Expected step at which truck ``me``, arriving at ``goal`` after ``arrive`` steps, finishes service."""
        s = self.service[kind]
        d = self.rt.distance
        ahead = []
        for p, pc in enumerate(cells):
            if p == me:
                continue
            if service[p] and pc == goal:
                ahead.append(0)  # in service there now: about half its service left
            elif not service[p] and int(loaded[p]) == kind:
                mine = [q for q in self.goals[kind] if d[pc, q] == min(d[pc, r] for r in self.goals[kind])]
                if mine[0] == goal and (d[pc, goal], p) < (arrive, me):
                    ahead.append(int(d[pc, goal]))
        free = [0] * int(min(self.capacity[goal], len(cells)))  # when each of the goal's places frees
        for t in sorted(ahead):
            k = int(np.argmin(free))
            took = (s + 1) // 2 + 1 if t == 0 else s + 1
            free[k] = max(free[k], t) + took
        return max(min(free), arrive) + s

    def intent(self, cells: list[int], loaded: list[bool], service: list[bool], me: int) -> int:
        """The move truck ``me`` makes by this rule before yielding (an action index)."""
        if service[me]:
            return 0
        c = cells[me]
        kind = int(loaded[me])
        dist, first = self._times(c, cells, loaded, me)
        best: tuple[int, int] | None = None
        for goal in self.goals[kind]:
            if dist[goal] >= 1 << 30:
                continue
            if self.queue_aware:
                cost = self._queue_finish(goal, dist[goal], kind, cells, loaded, service, me)
            else:
                cost = int(self.rt.distance[c, goal])
            key = (cost, dist[goal])
            if best is None or key < best[0:2]:
                best = key
                target = goal
        if best is None or target == c:
            return 0
        step = first[target]
        return 1 + self.exits[c].index(step)

    def lane_to_full(self, cells: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Entering a single-lane road whose far end is a one-truck cell a partner holds: queueing inside
        the lane would shut that partner in, so a truck waits at the entry instead."""
        c = cells[0]
        edge = self.rt.link_edge[c, action]
        far = self.rt.far_end[c, action]
        entering = self.rt.is_node[c] & (edge >= 0) & self.rt.edge_single[np.maximum(edge, 0)] & (far >= 0)
        far_cell = np.maximum(far, 0)
        held = (cells[1:] == far_cell).any(axis=0)
        length = np.asarray([len(self.edge_chain[e]) - 1 for e in np.maximum(edge, 0).ravel()]).reshape(c.shape)
        return entering & self.limited[far_cell] & held & (length > 1)

    def clear_out(self, cells: np.ndarray, loaded: np.ndarray, intents: np.ndarray) -> int:
        """A yielding truck (listed first) standing in a one-truck cell a partner is heading into would
        block it for good: it leaves by the exit nearest its goal that no such partner comes from."""
        c = int(cells[0])
        if not self.limited[c]:
            return 0
        coming = [int(pc) for pc, pa in zip(cells[1:], intents[1:], strict=True) if self.rt.nbr_ext[pc, pa] == c]
        if not coming:
            return 0
        goals = self.goals[int(loaded[0])]
        options = [(min(int(self.rt.distance[v, q]) for q in goals), k) for k, v in enumerate(self.exits[c])
                   if v >= 0 and v not in coming]
        return 1 + min(options)[1] if options else 0

    def intents(self, cells: list[int], loaded: list[bool], service: list[bool]) -> np.ndarray:
        key = (tuple(cells), tuple(loaded), tuple(service))
        hit = self._memo.get(key)
        if hit is None:
            if len(self._memo) > 65536:
                self._memo.clear()
            hit = np.asarray([self.intent(cells, loaded, service, k) for k in range(len(cells))], dtype=np.int64)
            self._memo[key] = hit
        return hit


def _policy(site: Site, queue_aware: bool) -> Policy:
    planner = _Planner(site, queue_aware)
    rt = planner.rt
    n = rt.n_trucks

    def act(obs: np.ndarray) -> np.ndarray:
        out = np.zeros(obs.shape[:2], dtype=np.int64)
        for i in range(obs.shape[0]):
            cells, loaded, service, _ = decode(obs[i], rt.n_cells, n)
            order = [(i + j) % n for j in range(n)]  # observer's list position -> truck id
            intents = np.zeros(cells.shape, dtype=np.int64)
            for b in range(cells.shape[1]):
                by_id_c, by_id_l, by_id_s = [0] * n, [False] * n, [False] * n
                for j, tid in enumerate(order):
                    by_id_c[tid], by_id_l[tid], by_id_s[tid] = int(cells[j, b]), bool(loaded[j, b]), bool(service[j, b])
                joint = planner.intents(by_id_c, by_id_l, by_id_s)
                intents[:, b] = joint[order]
            out[i] = yield_moves(rt, i, cells, loaded, intents, planner.limited)
            out[i] = np.where(planner.lane_to_full(cells, intents[0]), 0, out[i])
            for b in np.flatnonzero((out[i] == 0) & (intents[0] != 0) & ~service[0]):
                out[i, b] = planner.clear_out(cells[:, b], loaded[:, b], intents[:, b])
        return out

    return act


def reroute_policy(site: Site) -> Policy:
    return _policy(site, queue_aware=False)


def queue_aware_policy(site: Site) -> Policy:
    return _policy(site, queue_aware=True)


FLEET_POLICIES: dict[str, Callable[[Site], Policy]] = {
    "queue-aware": queue_aware_policy,
    "reroute": reroute_policy,
}
