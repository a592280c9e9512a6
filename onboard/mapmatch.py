"""Map-matching: which cell of the flow-line graph an estimated position is in.

The policy was trained on cells (:class:`onboard.site.CellGraph`), so the
runtime must turn a position in metres into one. Each edge is cut into pieces
by progress along it: ``[0, 0.5]`` and ``[L - 0.5, L]`` units belong to its end
nodes ("a node when within half a unit of it"), ``[k - 0.5, k + 0.5]`` to its
interior cell ``k``. A position belongs to the piece nearest to it, which is
the same as projecting onto the nearest edge and reading the cell off the
progress there. All pieces are precomputed as segments and searched in one
vectorised pass with preallocated buffers (no allocation per call).

Noise would make a truck standing on a boundary flicker between two cells, and
each flicker changes the actor's input, so :meth:`MapMatcher.match` keeps the
previous cell until another one is nearer by more than a hysteresis margin;
likewise for leaving and re-entering the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.site import Site

OFF_MAP = -1


@dataclass(slots=True)  # not frozen: built every tick, and a frozen dataclass costs ~5x to build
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
    """

    def __init__(self, site: Site, off_map_m: float | None = None, hysteresis_m: float | None = None) -> None:
        g = site.graph
        s = site.scale_m
        self.off_map_m = 0.5 * s if off_map_m is None else off_map_m
        self.hysteresis_m = 0.1 * s if hysteresis_m is None else hysteresis_m
        p0, p1, cell, edge, u0, du = [], [], [], [], [], []
        for e_i, (e, chain) in enumerate(zip(site.edges, g.edge_cells, strict=True)):
            a = np.asarray(site.nodes[site.node_index[e.a]].xy) * s
            b = np.asarray(site.nodes[site.node_index[e.b]].xy) * s
            length = e.length
            # piece j belongs to chain[j]: the from node, interior cells 1..L-1, the to node
            for j in range(length + 1):
                lo, hi = (0.0, 0.5) if j == 0 else (j - 0.5, min(j + 0.5, float(length)))
                p0.append(a + (b - a) * (lo / length))
                p1.append(a + (b - a) * (hi / length))
                cell.append(chain[j])
                edge.append(e_i)
                u0.append(lo)
                du.append(hi - lo)
        p0a, p1a = np.asarray(p0), np.asarray(p1)
        d = p1a - p0a
        # Points as complex numbers x + iy: a projection is then one product with the conjugate.
        self._z0 = np.ascontiguousarray(p0a[:, 0] + 1j * p0a[:, 1])
        self._dz = np.ascontiguousarray(d[:, 0] + 1j * d[:, 1])
        self._dz_conj_scaled = np.conj(self._dz) / np.maximum((d * d).sum(axis=1), 1e-12)
        self._seg_cell = np.asarray(cell, dtype=np.int64)
        self._seg_edge = np.asarray(edge, dtype=np.int64)
        self._seg_u0 = np.asarray(u0)
        self._seg_du = np.asarray(du)
        self._cell_segs = [np.flatnonzero(self._seg_cell == c) for c in range(g.n_cells)]
        n = len(cell)
        self._r, self._w = np.empty(n, dtype=complex), np.empty(n, dtype=complex)
        self._t, self._dist = np.empty(n), np.empty(n)
        self._cell = OFF_MAP

    @property
    def n_segments(self) -> int:
        return int(self._seg_cell.shape[0])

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

    def _result(self, seg: int, cell: int) -> MatchResult:
        return MatchResult(
            cell=cell,
            edge=int(self._seg_edge[seg]),
            progress=float(self._seg_u0[seg] + self._t[seg] * self._seg_du[seg]),
            distance_m=float(self._dist[seg]),
        )

    def locate(self, x_m: float, y_m: float) -> MatchResult:
        """The nearest cell, without hysteresis and without changing :attr:`cell`."""
        self._distances(x_m, y_m)
        seg = int(self._dist.argmin())
        dist = float(self._dist[seg])
        return self._result(seg, int(self._seg_cell[seg]) if dist <= self.off_map_m else OFF_MAP)

    def match(self, x_m: float, y_m: float) -> MatchResult:
        """The cell at ``(x_m, y_m)``, sticking to the previous one within the hysteresis margin."""
        self._distances(x_m, y_m)
        dist = self._dist
        seg = int(dist.argmin())
        best = float(dist[seg])
        cur = self._cell
        if cur == OFF_MAP:
            if best > self.off_map_m - self.hysteresis_m:
                return self._result(seg, OFF_MAP)
        elif best > self.off_map_m:
            self._cell = OFF_MAP
            return self._result(seg, OFF_MAP)
        cell = int(self._seg_cell[seg])
        if cur not in (OFF_MAP, cell):
            segs = self._cell_segs[cur]
            k = int(segs[dist[segs].argmin()])
            if float(dist[k]) <= best + self.hysteresis_m:
                return self._result(k, cur)
        self._cell = cell
        return self._result(seg, cell)
