"""Hand-written baselines that use only what a truck observes onboard.

Each policy maps the trucks' observations ``(N, B, obs_dim)`` (truck-major, as
:meth:`VectorEnv.observe` gives them) to actions ``(N, B)``; truck ``i``'s
action depends only on ``obs[i]`` (and, for the yield rule's tie-break, its own
id), exactly as it would onboard.

* ``random``: a uniformly random action.
* ``shortest-path``: drive the shortest path to the excavator when empty, to the
  fill area when loaded; never yield. Two such trucks meeting on a single-lane
  road stand face to face for ever.
* ``greedy``: shortest path plus a fixed yield rule at single-lane roads. A
  truck about to enter a single-lane edge waits at its end if a partner on it
  is coming towards it (or standing on it), or if a partner at the far end is
  about to enter it and has priority: a loaded truck before an empty one, then
  the lower truck id. Likewise a truck waits instead of racing a partner with
  priority into a cell that holds one truck (the excavator, the fill area). A
  truck that still finds itself face to face on a
  single-lane edge with a partner that has priority, both inside it, backs off.

The fleet-dispatch rules (``queue-aware``, ``reroute``) are in :mod:`trainer.baselines.fleet`; they keep
this yield rule (:func:`yield_moves`) and choose the goal and route differently.
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import pairwise

import numpy as np

from onboard.contract.observation import decode
from onboard.contract.site import UNLIMITED, Site

Policy = Callable[[np.ndarray], np.ndarray]


class RouteTables:
    """Shortest-path and single-lane lookup tables of a site's cell graph."""

    def __init__(self, site: Site) -> None:
        g = site.graph
        self.site = site
        c_total = g.n_cells
        self.n_cells = c_total
        self.n_trucks = site.n_trucks
        self.is_node = np.arange(c_total) < g.n_nodes
        nbr = g.neighbors
        # nbr_ext[c, a]: the cell action a leads to (itself for wait or a missing exit)
        ext = np.concatenate([np.arange(c_total)[:, None], nbr], axis=1)
        self.nbr_ext = np.where(ext < 0, np.arange(c_total)[:, None], ext)
        big = np.iinfo(np.int32).max // 4
        # next_action[kind, c]: first action on a shortest path to a load (kind 0) or dump (kind 1) cell
        self.next_action = np.zeros((2, c_total), dtype=np.int64)
        for kind, goals in enumerate((g.load_cells, g.dump_cells)):
            to_goal = g.distance[:, goals].min(axis=1)
            d_next = np.where(ext >= 0, to_goal[np.maximum(ext, 0)], big)
            d_next[:, 0] = big  # waiting never gets closer
            best = d_next.argmin(axis=1)
            self.next_action[kind] = np.where(to_goal == 0, 0, best)
        # link_edge[c, a]: the edge that move (c, a) runs along, -1 for a wait
        self.link_edge = np.full((c_total, ext.shape[1]), -1, dtype=np.int64)
        self.far_end = np.full((c_total, ext.shape[1]), -1, dtype=np.int64)
        for e, chain in enumerate(g.edge_cells):
            for k, (c1, c2) in enumerate(pairwise(chain)):
                for src, dst, end in ((c1, c2, chain[-1]), (c2, c1, chain[0])):
                    a = 1 + int(np.flatnonzero(nbr[src] == dst)[0])
                    self.link_edge[src, a] = e
                    if (src == chain[0] and k == 0) or (src == chain[-1] and k == len(chain) - 2):
                        self.far_end[src, a] = end
        self.single = g.single_link
        self.cell_edge = g.cell_edge
        self.distance = g.distance
        self.edge_single = np.asarray([e.single_lane for e in site.edges])


def random_policy(site: Site, seed: int = 0) -> Policy:
    from onboard.contract.actions import n_actions

    rng = np.random.default_rng(seed)
    a = n_actions(site)
    return lambda obs: rng.integers(0, a, size=obs.shape[:2])


def shortest_path_policy(site: Site) -> Policy:
    rt = RouteTables(site)

    def act(obs: np.ndarray) -> np.ndarray:
        out = np.zeros(obs.shape[:2], dtype=np.int64)
        for i in range(obs.shape[0]):
            cells, loaded, _, _ = decode(obs[i], rt.n_cells, rt.n_trucks)
            out[i] = rt.next_action[loaded[0].astype(np.int64), cells[0]]
        return out

    return act


def yield_moves(rt: RouteTables, i: int, cells: np.ndarray, loaded: np.ndarray, intents: np.ndarray,
                limited: np.ndarray) -> np.ndarray:
    """Truck ``i``'s action: its intended move, or a wait or back-off by the yield rule (module docstring).

    ``cells``, ``loaded``, ``intents``: ``(N, B)`` in the observer's order (itself first); ``intents[j]``
    is the move listed truck ``j`` is expected to make; ``limited``: the cells that hold a limited number.
    """
    n = rt.n_trucks
    c, mine = cells[0], loaded[0]
    a = intents[0]
    nxt = rt.nbr_ext[c, a]
    lane = rt.link_edge[c, a]
    on_single = (lane >= 0) & rt.edge_single[np.maximum(lane, 0)]
    entering = rt.is_node[c] & on_single
    inside = ~rt.is_node[c] & on_single
    wait = np.zeros_like(entering)
    back = np.zeros_like(entering)
    for j in range(1, n):
        pc, pl, pa = cells[j], loaded[j], intents[j]
        pn = rt.nbr_ext[pc, pa]
        partner_first = (pl & ~mine) | ((pl == mine) & ((i + j) % n < i))
        on_lane = rt.cell_edge[pc] == lane
        coming = rt.distance[pn, c] <= rt.distance[pc, c]  # heading to (or standing before) me
        at_far_end = pc == rt.far_end[c, a]
        entering_too = rt.link_edge[pc, pa] == lane
        wait |= entering & ((on_lane & coming) | (at_far_end & entering_too & partner_first))
        # racing into a one-truck cell: a node (excavator, fill area) or a lane cell from the same place
        race = limited[nxt] & (nxt != c) & (pn == nxt) & (pc != nxt) & (rt.is_node[nxt] | (pc == c))
        wait |= race & partner_first
        back |= inside & ~rt.is_node[pc] & (pc == nxt) & (pn == c) & partner_first
    a = np.where(wait, 0, a)
    back_action = np.where(rt.nbr_ext[c, 1] == nxt, 2, 1)  # the other exit of an interior cell
    return np.where(back, back_action, a)


def greedy_policy(site: Site) -> Policy:
    rt = RouteTables(site)
    n = rt.n_trucks
    limited = site.graph.capacity < UNLIMITED

    def act(obs: np.ndarray) -> np.ndarray:
        out = np.zeros(obs.shape[:2], dtype=np.int64)
        for i in range(obs.shape[0]):
            cells, loaded, _, _ = decode(obs[i], rt.n_cells, n)
            intents = rt.next_action[loaded.astype(np.int64), cells]
            out[i] = yield_moves(rt, i, cells, loaded, intents, limited)
        return out

    return act


POLICIES: dict[str, Callable[[Site], Policy]] = {
    "greedy": greedy_policy,
    "shortest-path": shortest_path_policy,
    "random": random_policy,
}
