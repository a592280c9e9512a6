"""Map-matching: which cell of the flow-line graph an estimated position is in.

The policy was trained on cells (:class:`onboard.contract.site.CellGraph`), so the
runtime must turn a position in metres into one. Each edge is cut into pieces
by progress along it: ``[0, 0.5]`` and ``[L - 0.5, L]`` units belong to its end
nodes ("a node when within half a unit of it"), ``[k - 0.5, k + 0.5]`` to its
interior cell ``k``. A position belongs to the piece nearest to it, which is
the same as projecting onto the nearest edge and reading the cell off the
progress there. All pieces are precomputed as segments. A grid of square
buckets over the map (the broad phase) lists, for each bucket, the pieces that
can be within ``off_map_m + hysteresis_m`` of a point in it — the farthest a
piece's distance ever matters — so a query measures a handful of pieces in
plain Python; a point with none of them in reach (off the map) falls back to one
vectorised pass over all pieces, which is also the reference the grid is tested
against.

Noise would make a truck standing on a boundary flicker between two cells, and
each flicker changes the actor's input, so :meth:`MapMatcher.match` keeps the
previous cell until another one is nearer by more than a hysteresis margin;
likewise for leaving and re-entering the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.contract.site import Site

OFF_MAP = -1


@dataclass(slots=True)
class MatchResult:
    """Where a position lies on the flow lines."""

    cell: int  # OFF_MAP when farther than ``off_map_m`` from every edge
    edge: int  # edge of the nearest flow-line point
    progress: float  # units from that edge's ``from`` end, at the nearest point
    distance_m: float  # from the nearest point of the chosen cell


    @property
    def on_map(self) -> bool:
        return self.cell != OFF_MAP


class MapMatcher:
    """Position (metres) -> cell, with hysteresis; one instance per tracked truck.

    ``off_map_m`` defaults to half a map unit, ``hysteresis_m`` to a tenth of one.
    ``broad_phase=False`` measures every piece on every query (the reference the grid is tested against).
    """

    def __init__(self, site: Site, off_map_m: float | None = None, hysteresis_m: float | None = None,
                 broad_phase: bool = True) -> None:
        g = site.graph
        s = site.scale_m
        self.off_map_m = 0.5 * s if off_map_m is None else off_map_m
        self.hysteresis_m = 0.1 * s if hysteresis_m is None else hysteresis_m
        p0, p1 = [], []
        cell: list[int] = []
        edge: list[int] = []
        u0: list[float] = []
        du: list[float] = []
        for e_i, (e, chain) in enumerate(zip(site.edges, g.edge_cells, strict=True)):
            a = np.asarray(site.nodes[site.node_index[e.a]].xy) * s
            b = np.asarray(site.nodes[site.node_index[e.b]].xy) * s
            length = e.length
            # piece j belongs to chain[j]: the from node, interior cells 1..L-1, the to node
            for j in range(length + 1):
                lo, hi = (0.0, 0.5) if j == 0 else (j - 0.5, min(j + 0.5, float(length)))
                p0.append(a + (b - a) * (lo / length))
                p1.append(a + (b - a) * (hi / length))
                cell.append(int(chain[j]))
                edge.append(e_i)
                u0.append(float(lo))
                du.append(float(hi - lo))
        p0a, p1a = np.asarray(p0), np.asarray(p1)
        d = p1a - p0a
        # Points as complex numbers x + iy: a projection is then one product with the conjugate.
        self._z0 = np.ascontiguousarray(p0a[:, 0] + 1j * p0a[:, 1])
        self._dz = np.ascontiguousarray(d[:, 0] + 1j * d[:, 1])
        self._dz_conj_scaled = np.conj(self._dz) / np.maximum((d * d).sum(axis=1), 1e-12)
        self._seg_cell = np.asarray(cell, dtype=np.int64)
        self._cell_segs = [np.flatnonzero(self._seg_cell == c) for c in range(g.n_cells)]
        n = len(cell)
        self._r, self._w = np.empty(n, dtype=complex), np.empty(n, dtype=complex)
        self._t, self._dist = np.empty(n), np.empty(n)
        self._cell = OFF_MAP
        # plain lists for the per-query reads: numpy scalar indexing costs more than the maths
        self._seg_cell_l: list[int] = cell
        self._seg_edge_l: list[int] = edge
        self._seg_u0_l: list[float] = u0
        self._seg_du_l: list[float] = du
        reach = self.off_map_m + self.hysteresis_m
        self._buckets: list[tuple[tuple[int, int, complex, complex, complex], ...]] = []
        if broad_phase and math.isfinite(reach) and reach > 0.0:
            self._build_grid(p0a, p1a, reach)

    def _build_grid(self, p0: np.ndarray, p1: np.ndarray, reach: float) -> None:
        """Buckets of side ``reach / 2`` over the pieces' bounding box grown by ``reach``; each holds the
        pieces within ``reach`` + half its diagonal of its centre (a superset of those within ``reach`` of
        any of its points), in piece order, so ties break as in the full pass."""
        side = 0.5 * reach
        lo = np.minimum(p0.min(axis=0), p1.min(axis=0)) - reach
        hi = np.maximum(p0.max(axis=0), p1.max(axis=0)) + reach
        nx, ny = (int(v) + 1 for v in np.ceil((hi - lo) / side))
        self._gx, self._gy, self._side, self._nx, self._ny = float(lo[0]), float(lo[1]), side, nx, ny
        cx = lo[0] + side * (np.arange(nx) + 0.5)
        cy = lo[1] + side * (np.arange(ny) + 0.5)
        centres = (cx[:, None] + 1j * cy[None, :]).ravel()  # bucket i * ny + j
        # distance from every bucket centre to every piece, by the same projection as _distances
        r = centres[:, None] - self._z0[None, :]
        t = np.clip((r * self._dz_conj_scaled[None, :]).real, 0.0, 1.0)
        dist = np.abs(r - t * self._dz[None, :])
        near = dist <= reach + side * math.sqrt(0.5)
        z0, dzc, dz = self._z0.tolist(), self._dz_conj_scaled.tolist(), self._dz.tolist()
        cells = self._seg_cell_l
        self._buckets = [tuple((int(k), cells[k], z0[k], dzc[k], dz[k]) for k in np.flatnonzero(row)) for row in near]

    @property
    def cell(self) -> int:
        """The cell of the last :meth:`match` (``OFF_MAP`` before the first)."""
        return self._cell

    def reset(self, cell: int = OFF_MAP) -> None:
        """Forget the hysteresis state (e.g. after the pose filter re-initialised)."""
        self._cell = cell

    def _distances(self, x_m: float, y_m: float) -> None:
        """Fill ``_t`` (clamped progress along each piece, 0..1) and ``_dist`` (metres to each piece)."""
        r, w, t = self._r, self._w, self._t
        np.subtract(complex(x_m, y_m), self._z0, out=r)  # from each piece's start to the point
        np.multiply(r, self._dz_conj_scaled, out=w)  # real part: projection onto the piece, in lengths
        np.maximum(w.real, 0.0, out=t)  # clamped to the piece (two ufuncs: half np.clip's cost)
        np.minimum(t, 1.0, out=t)
        np.multiply(t, self._dz, out=w)  # the nearest point of the piece, from its start
        np.subtract(r, w, out=r)
        np.abs(r, out=self._dist)

    def _near(self, x_m: float, y_m: float, cur: int) -> tuple[float, int, float, float, int, float] | None:
        """The broad phase: ``(dist, piece, t)`` of the nearest piece and of the nearest piece of cell
        ``cur`` (``inf, -1, 0`` if none is listed), when the nearest lies within reach; else None."""
        if not self._buckets:
            return None
        i = math.floor((x_m - self._gx) / self._side)
        j = math.floor((y_m - self._gy) / self._side)
        if not (0 <= i < self._nx and 0 <= j < self._ny):
            return None
        p = complex(x_m, y_m)
        best = best_cur = math.inf
        seg = seg_cur = -1
        t_best = t_cur = 0.0
        for k, cell, z0, dzc, dz in self._buckets[i * self._ny + j]:
            r = p - z0
            t = (r * dzc).real
            t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
            d = abs(r - t * dz)
            if d < best:
                best, seg, t_best = d, k, t
            if cell == cur and d < best_cur:
                best_cur, seg_cur, t_cur = d, k, t
        if best > self.off_map_m + self.hysteresis_m:
            return None  # the nearest piece may lie outside this bucket's list: measure them all
        return best, seg, t_best, best_cur, seg_cur, t_cur

    def _scan(self, x_m: float, y_m: float, cur: int) -> tuple[float, int, float, float, int, float]:
        """What :meth:`_near` gives, measuring every piece in one vectorised pass: the reference, and
        the path for points with no piece in reach."""
        self._distances(x_m, y_m)
        dist, t = self._dist, self._t
        seg = int(dist.argmin())
        best_cur, seg_cur, t_cur = math.inf, -1, 0.0
        if cur != OFF_MAP:
            segs = self._cell_segs[cur]
            seg_cur = int(segs[dist[segs].argmin()])
            best_cur, t_cur = float(dist[seg_cur]), float(t[seg_cur])
        return float(dist[seg]), seg, float(t[seg]), best_cur, seg_cur, t_cur

    def _nearest(self, x_m: float, y_m: float, cur: int) -> tuple[float, int, float, float, int, float]:
        near = self._near(x_m, y_m, cur)
        return self._scan(x_m, y_m, cur) if near is None else near

    def _result(self, seg: int, t: float, dist: float, cell: int) -> MatchResult:
        return MatchResult(cell=cell, edge=self._seg_edge_l[seg],
                           progress=self._seg_u0_l[seg] + t * self._seg_du_l[seg], distance_m=dist)

    def locate(self, x_m: float, y_m: float) -> MatchResult:
        """The nearest cell, without hysteresis and without changing :attr:`cell`."""
        best, seg, t = self._nearest(x_m, y_m, OFF_MAP)[:3]
        return self._result(seg, t, best, self._seg_cell_l[seg] if best <= self.off_map_m else OFF_MAP)

    def match(self, x_m: float, y_m: float) -> MatchResult:
        """The cell at ``(x_m, y_m)``, sticking to the previous one within the hysteresis margin."""
        cur = self._cell
        best, seg, t, best_cur, seg_cur, t_cur = self._nearest(x_m, y_m, cur)
        if cur == OFF_MAP:
            if best > self.off_map_m - self.hysteresis_m:
                return self._result(seg, t, best, OFF_MAP)
        elif best > self.off_map_m:
            self._cell = OFF_MAP
            return self._result(seg, t, best, OFF_MAP)
        cell = self._seg_cell_l[seg]
        if cur not in (OFF_MAP, cell) and best_cur <= best + self.hysteresis_m:
            return self._result(seg_cur, t_cur, best_cur, cur)
        self._cell = cell
        return self._result(seg, t, best, cell)
