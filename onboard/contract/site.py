"""Site maps: the YAML schema, its validation, and the cell graph both sides use.

A site is a graph of flow lines (DESIGN.md, "Site map"). For stepping, planning
and map-matching it is refined into a *cell graph*: every node is a cell, and an
edge of length ``L`` adds ``L - 1`` interior cells, so that one decision step
moves a truck by one cell (one map length unit). Cell indices are: the nodes in
file order, then the interior cells of each edge in file order, from the edge's
``from`` end to its ``to`` end.

Capacities: a load or dump node holds one truck unless ``capacity`` says
otherwise; junctions and starts hold any number; an interior cell of a
single-lane edge holds one truck, of a two-lane edge any number.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from onboard.contract.actions import next_cell
from onboard.errors import SiteError

ROLES = ("junction", "load", "dump", "start")
UNLIMITED = 255  # capacity of a cell that holds any number of trucks
TASK_DEFAULTS: dict[str, int] = {
    "target_loads": 8,
    "load_steps": 2,
    "dump_steps": 1,
    "test_step_limit": 200,
    "learn_step_limit": 10000,
}
SHIPPED = ("default", "three-trucks", "two-bottlenecks",  # the study's reproduction site and two more
           "queue-3", "queue-4", "reroute-3", "bottlenecks-4", "large-pit-8", "queue-8")  # built to be hard
SITE_FIELDS = ("name", "scale_m", "nodes", "edges", "task", "trucks", "origin")  # a site file's top-level fields


@dataclass(frozen=True)
class Node:
    id: str
    xy: tuple[float, float]
    role: str
    capacity: int


@dataclass(frozen=True)
class Edge:
    a: str  # the edge's ``from`` end
    b: str  # the edge's ``to`` end
    length: int
    lanes: int

    @property
    def single_lane(self) -> bool:
        return self.lanes == 1


@dataclass(frozen=True)
class Task:
    target_loads: int
    load_steps: int
    dump_steps: int
    test_step_limit: int
    learn_step_limit: int


@dataclass(frozen=True)
class Origin:
    """Where the map frame's (0, 0) is on Earth (WGS 84 degrees, metres above mean sea level); map +x is
    east and +y north. Optional: a site with one lets a ground station show the trucks on a world map."""

    lat: float
    lon: float
    alt: float = 0.0


@dataclass(frozen=True)
class Site:
    """A validated site map. Build one with :func:`load_site` or :func:`parse_site`."""

    name: str
    scale_m: float
    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    task: Task
    starts: tuple[str, ...]  # start node of truck i, i = 0..n_trucks-1
    source: str = field(default="<memory>", compare=False)
    origin: Origin | None = None  # not in the hash: where the site lies does not change what a policy learns

    @property
    def n_trucks(self) -> int:
        return len(self.starts)

    @cached_property
    def node_index(self) -> dict[str, int]:
        return {n.id: i for i, n in enumerate(self.nodes)}

    @cached_property
    def graph(self) -> CellGraph:
        return CellGraph.build(self)

    def canonical(self) -> dict[str, Any]:
        """The site as plain data in a fixed form: what its hash covers."""
        return {
            "name": self.name,
            "scale_m": self.scale_m,
            "nodes": {n.id: {"xy": list(n.xy), "role": n.role, "capacity": n.capacity} for n in self.nodes},
            "edges": [{"from": e.a, "to": e.b, "length": e.length, "lanes": e.lanes} for e in self.edges],
            "task": self.task.__dict__,
            "trucks": [{"id": i, "start": s} for i, s in enumerate(self.starts)],
        }

    @cached_property
    def sha256(self) -> str:
        blob = json.dumps(self.canonical(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()


@dataclass(frozen=True)
class CellGraph:
    """The site refined into unit-length cells; arrays indexed by cell.

    ``neighbors[c, k]`` is the cell reached by action ``k + 1`` from cell ``c``
    (``-1`` where cell ``c`` has fewer than ``k + 1`` exits). A node's exits are
    ordered by the index of the node at the far end of each edge; an interior
    cell's exit 0 leads towards the edge's ``from`` end, exit 1 towards its ``to``.
    """

    n_nodes: int
    neighbors: np.ndarray  # (C, D) int32
    capacity: np.ndarray  # (C,) int32
    single_link: np.ndarray  # (C, C) bool: the link c1-c2 is on a single-lane edge
    cell_edge: np.ndarray  # (C,) int32: edge of an interior cell, -1 for nodes
    cell_progress: np.ndarray  # (C,) int32: units from the edge's ``from`` end, 0 for nodes
    cell_xy: np.ndarray  # (C, 2) float64, map units
    load_cells: np.ndarray  # (C,) bool
    dump_cells: np.ndarray  # (C,) bool
    edge_cells: tuple[tuple[int, ...], ...]  # per edge: its cells from ``from`` to ``to``, ends included
    distance: np.ndarray  # (C, C) int32, steps between cells

    # cached: after the first read each is an attribute
    @cached_property
    def n_cells(self) -> int:
        return int(self.capacity.shape[0])

    @cached_property
    def max_degree(self) -> int:
        return int(self.neighbors.shape[1])

    @cached_property
    def exits(self) -> list[list[int]]:
        """``neighbors`` as plain lists (numpy scalar indexing costs more than the lookup)."""
        return self.neighbors.tolist()

    def next_cell(self, cell: int, action: int) -> int:
        """The cell ``action`` leads to from ``cell`` (:func:`onboard.contract.actions.next_cell`)."""
        return next_cell(self.exits, cell, action)

    @classmethod
    def build(cls, site: Site) -> CellGraph:
        idx = site.node_index
        n = len(site.nodes)
        xy: list[tuple[float, float]] = [nd.xy for nd in site.nodes]
        cap = [nd.capacity for nd in site.nodes]
        cell_edge = [-1] * n
        progress = [0] * n
        edge_cells: list[tuple[int, ...]] = []
        links: list[tuple[int, int, bool]] = []
        for e_i, e in enumerate(site.edges):
            a, b = idx[e.a], idx[e.b]
            chain = [a]
            (ax, ay), (bx, by) = site.nodes[a].xy, site.nodes[b].xy
            for k in range(1, e.length):
                t = k / e.length
                chain.append(len(xy))
                xy.append((ax + t * (bx - ax), ay + t * (by - ay)))
                cap.append(1 if e.single_lane else UNLIMITED)
                cell_edge.append(e_i)
                progress.append(k)
            chain.append(b)
            edge_cells.append(tuple(chain))
            links += [(c1, c2, e.single_lane) for c1, c2 in pairwise(chain)]
        c_total = len(xy)
        adj: list[list[int]] = [[] for _ in range(c_total)]
        single = np.zeros((c_total, c_total), dtype=bool)
        for c1, c2, s in links:
            adj[c1].append(c2)
            adj[c2].append(c1)
            single[c1, c2] = single[c2, c1] = s
        far_end: dict[tuple[int, int], int] = {}  # (node cell, first cell on an edge) -> node at its other end
        for ends in edge_cells:
            far_end[(ends[0], ends[1])] = ends[-1]
            far_end[(ends[-1], ends[-2])] = ends[0]
        for c in range(c_total):
            if c < n:
                adj[c].sort(key=lambda nb, c=c: far_end[(c, nb)])  # type: ignore[misc]  # (c bound per node)
            else:  # interior: towards ``from`` first
                cells = edge_cells[cell_edge[c]]
                pos = cells.index(c)
                adj[c] = [cells[pos - 1], cells[pos + 1]]
        degree = max(len(nbs) for nbs in adj)
        nbr = np.full((c_total, degree), -1, dtype=np.int32)
        for c, nbs in enumerate(adj):
            nbr[c, : len(nbs)] = nbs
        roles = [nd.role for nd in site.nodes] + ["interior"] * (c_total - n)
        return cls(
            n_nodes=n,
            neighbors=nbr,
            capacity=np.asarray(cap, dtype=np.int32),
            single_link=single,
            cell_edge=np.asarray(cell_edge, dtype=np.int32),
            cell_progress=np.asarray(progress, dtype=np.int32),
            cell_xy=np.asarray(xy, dtype=np.float64),
            load_cells=np.asarray([r == "load" for r in roles]),
            dump_cells=np.asarray([r == "dump" for r in roles]),
            edge_cells=tuple(edge_cells),
            distance=_all_pairs(adj),
        )

    def cell_name(self, site: Site, c: int) -> str:
        """A readable name: the node id, or ``A-B@k`` for unit ``k`` along edge A-B."""
        if c < self.n_nodes:
            return site.nodes[c].id
        e = site.edges[int(self.cell_edge[c])]
        return f"{e.a}-{e.b}@{int(self.cell_progress[c])}"


def _all_pairs(adj: list[list[int]]) -> np.ndarray:
    c_total = len(adj)
    dist = np.full((c_total, c_total), np.iinfo(np.int32).max // 4, dtype=np.int32)
    for src in range(c_total):
        dist[src, src] = 0
        queue = deque([src])
        while queue:
            u = queue.popleft()
            for v in adj[u]:
                if dist[src, v] > dist[src, u] + 1:
                    dist[src, v] = dist[src, u] + 1
                    queue.append(v)
    return dist


# --------------------------------------------------------------------------- parsing


def shipped_site_path(name: str) -> Path:
    return Path(__file__).resolve().parents[1] / "sites" / f"{name}.yaml"


def resolve_site_path(site: str | Path) -> Path:
    """A shipped site by name (``default``), or a path to a YAML file."""
    if isinstance(site, str) and site in SHIPPED:
        return shipped_site_path(site)
    path = Path(site)
    if path.is_dir():
        raise SiteError(f"{site}: is a directory, not a site file (a YAML file, or one of: {', '.join(SHIPPED)})")
    if not path.is_file():
        raise SiteError(f"{site}: no such site file (shipped sites: {', '.join(SHIPPED)})")
    return path


def load_site(site: str | Path = "default") -> Site:
    """Load and validate a site map; raises :class:`SiteError` naming the bad field."""
    path = resolve_site_path(site)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise SiteError(f"{path}: not a site file (not UTF-8 text; a site map is a YAML file)") from None
    except OSError as exc:
        raise SiteError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise SiteError(f"{path}:{where} not valid YAML") from None
    try:
        return parse_site(data, source=str(path))
    except SiteError as exc:
        raise SiteError(f"{path}: {exc}") from None


def _int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SiteError(f"{where}: must be an integer >= {minimum}, got {value!r}")
    return value


def _require(data: dict[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise SiteError(f"{where}{key}: missing")
    return data[key]


def _no_unknown(data: dict[Any, Any], allowed: Iterable[str], where: str, hint: str = "") -> None:
    """Refuse a field of ``data`` that is not in ``allowed``, naming the first (``where`` prefixes it)."""
    unknown = set(map(str, data)) - set(allowed)
    if unknown:
        raise SiteError(f"{where}{sorted(unknown)[0]}: unknown field{hint}")


def parse_site(data: Any, source: str = "<memory>") -> Site:
    """Validate plain data (as loaded from YAML) into a :class:`Site`."""
    if not isinstance(data, dict):
        raise SiteError("site: must be a mapping")
    _no_unknown(data, SITE_FIELDS, "", f" (a site has {', '.join(SITE_FIELDS)})")
    name = _require(data, "name", "")
    if not isinstance(name, str) or not name:
        raise SiteError("name: must be a non-empty string")
    scale = data.get("scale_m", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale < math.inf:  # NaN fails too
        raise SiteError(f"scale_m: must be a positive finite number, got {scale!r}")
    nodes = _parse_nodes(_require(data, "nodes", ""))
    ids = {n.id for n in nodes}
    edges = _parse_edges(_require(data, "edges", ""), ids)
    task = _parse_task(data.get("task", {}))
    starts = _parse_trucks(_require(data, "trucks", ""), ids)
    origin = _parse_origin(data["origin"]) if data.get("origin") is not None else None
    site = Site(str(name), float(scale), nodes, edges, task, starts, source, origin)
    _check_graph(site)
    return site


def _parse_origin(raw: Any) -> Origin:
    if not isinstance(raw, dict):
        raise SiteError("origin: must be a mapping with lat, lon and optionally alt")
    _no_unknown(raw, ("lat", "lon", "alt"), "origin.")
    values = {}
    for key, bound in (("lat", 90.0), ("lon", 180.0), ("alt", math.inf)):
        v = raw.get(key, 0.0) if key == "alt" else _require(raw, key, "origin.")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not -bound <= v <= bound or not math.isfinite(v):
            within = f" in -{bound:g}..{bound:g}" if bound < math.inf else ""
            raise SiteError(f"origin.{key}: must be a finite number{within}, got {v!r}")
        values[key] = float(v)
    return Origin(**values)


def _parse_nodes(raw: Any) -> tuple[Node, ...]:
    if not isinstance(raw, dict) or not raw:
        raise SiteError("nodes: must be a non-empty mapping of node id to node")
    nodes = []
    for key, spec in raw.items():
        nid = str(key)
        where = f"nodes.{nid}"
        if not isinstance(spec, dict):
            raise SiteError(f"{where}: must be a mapping with xy and role")
        _no_unknown(spec, ("xy", "role", "capacity"), f"{where}.")
        xy = _require(spec, "xy", f"{where}.")
        if (
            not isinstance(xy, (list, tuple))
            or len(xy) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xy)
        ):
            raise SiteError(f"{where}.xy: must be two numbers [x, y], got {xy!r}")
        if not all(math.isfinite(v) for v in xy):
            raise SiteError(f"{where}.xy: must be finite numbers, got {xy!r}")
        role = _require(spec, "role", f"{where}.")
        if role not in ROLES:
            raise SiteError(f"{where}.role: must be one of {'|'.join(ROLES)}, got {role!r}")
        default_cap = 1 if role in ("load", "dump") else UNLIMITED
        cap = _int(spec.get("capacity", default_cap), f"{where}.capacity", 1)
        nodes.append(Node(nid, (float(xy[0]), float(xy[1])), role, min(cap, UNLIMITED)))
    return tuple(nodes)


def _parse_edges(raw: Any, ids: set[str]) -> tuple[Edge, ...]:
    if not isinstance(raw, list) or not raw:
        raise SiteError("edges: must be a non-empty list")
    edges: list[Edge] = []
    seen: set[frozenset[str]] = set()
    for i, spec in enumerate(raw):
        where = f"edges[{i}]"
        if not isinstance(spec, dict):
            raise SiteError(f"{where}: must be a mapping with from, to, length")
        _no_unknown(spec, ("from", "to", "length", "lanes"), f"{where}.")
        ends = []
        for key in ("from", "to"):
            nid = str(_require(spec, key, f"{where}."))
            if nid not in ids:
                raise SiteError(f"{where}.{key}: unknown node {nid!r}")
            ends.append(nid)
        if ends[0] == ends[1]:
            raise SiteError(f"{where}: an edge from {ends[0]!r} to itself")
        pair = frozenset(ends)
        if pair in seen:
            raise SiteError(f"{where}: duplicate edge between {ends[0]!r} and {ends[1]!r}")
        seen.add(pair)
        length = _int(_require(spec, "length", f"{where}."), f"{where}.length", 1)
        lanes = spec.get("lanes", 2)
        if lanes not in (1, 2) or isinstance(lanes, bool):
            raise SiteError(f"{where}.lanes: must be 1 (single lane) or 2, got {lanes!r}")
        edges.append(Edge(ends[0], ends[1], length, int(lanes)))
    return tuple(edges)


def _parse_task(raw: Any) -> Task:
    if not isinstance(raw, dict):
        raise SiteError("task: must be a mapping")
    _no_unknown(raw, TASK_DEFAULTS, "task.")
    values = {k: _int(raw.get(k, d), f"task.{k}", 1) for k, d in TASK_DEFAULTS.items()}
    return Task(**values)


def _parse_trucks(raw: Any, ids: set[str]) -> tuple[str, ...]:
    if not isinstance(raw, list) or len(raw) < 2:
        raise SiteError("trucks: must list at least two trucks")
    starts: dict[int, str] = {}
    for i, spec in enumerate(raw):
        where = f"trucks[{i}]"
        if not isinstance(spec, dict):
            raise SiteError(f"{where}: must be a mapping with id and start")
        _no_unknown(spec, ("id", "start"), f"{where}.")
        tid = _int(_require(spec, "id", f"{where}."), f"{where}.id", 0)
        if tid in starts:
            raise SiteError(f"{where}.id: duplicate truck id {tid}")
        start = str(_require(spec, "start", f"{where}."))
        if start not in ids:
            raise SiteError(f"{where}.start: unknown node {start!r}")
        starts[tid] = start
    if sorted(starts) != list(range(len(starts))):
        raise SiteError(f"trucks: ids must be 0..{len(starts) - 1}, got {sorted(starts)}")
    return tuple(starts[i] for i in range(len(starts)))


def _check_graph(site: Site) -> None:
    roles = {n.role for n in site.nodes}
    for role, what in (("load", "excavator (load)"), ("dump", "fill area (dump)")):
        if role not in roles:
            raise SiteError(f"nodes: no {what} node (a node with role: {role})")
    adj: dict[str, set[str]] = {n.id: set() for n in site.nodes}
    for e in site.edges:
        adj[e.a].add(e.b)
        adj[e.b].add(e.a)
    root = site.starts[0]
    seen = {root}
    queue = deque([root])
    while queue:
        for v in adj[queue.popleft()] - seen:
            seen.add(v)
            queue.append(v)
    unreachable = [n.id for n in site.nodes if n.id not in seen]
    if unreachable:
        raise SiteError(f"nodes: unreachable from truck 0's start {root!r}: {', '.join(unreachable)}")
    single_ends = {end for e in site.edges if e.single_lane for end in (e.a, e.b)}
    by_node = {n.id: n for n in site.nodes}
    count: dict[str, int] = {}
    for i, start in enumerate(site.starts):
        if start in single_ends:
            raise SiteError(f"trucks[{i}].start: {start!r} is on a single-lane edge (it would block the lane)")
        count[start] = count.get(start, 0) + 1
        if count[start] > by_node[start].capacity:
            raise SiteError(f"trucks[{i}].start: {start!r} holds {by_node[start].capacity} truck(s)")
