"""The observation a truck feeds its actor: one encoder for training and onboard.

Layout version 1, for truck ``i`` of ``N`` on a site with ``C`` cells. The
trucks are listed from the observer's point of view: itself first, then its
partners in the order ``i+1, i+2, ... (mod N)``. For each listed truck ``j``::

    [ one-hot of j's cell (C) | loaded (1) | in service (1) ]

followed by one global feature::

    [ loads remaining / target_loads (1) ]

so ``obs_dim = N * (C + 2) + 1`` floats (float32). "Cell" is the place on the
flow-line graph (a node, or a unit along an edge; see :mod:`onboard.contract.site`);
"loaded" is 1 when the truck carries soil; "in service" is 1 while it is being
loaded at the excavator or is dumping. Everything here is what a truck knows
onboard: its own map-matched place and load, its peers' broadcast state, and
the loads remaining (from the dump count peers broadcast).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from onboard.contract.actions import action_names
from onboard.contract.site import Site

LAYOUT_VERSION = 1
PER_TRUCK_EXTRA = 2  # loaded, in service


def obs_dim(n_cells: int, n_trucks: int) -> int:
    return n_trucks * (n_cells + PER_TRUCK_EXTRA) + 1


def site_obs_dim(site: Site) -> int:
    return obs_dim(site.graph.n_cells, site.n_trucks)


@dataclass(frozen=True)
class ActorIO:
    """What an actor for a site takes and gives: its observation size and its actions, by name and order."""

    obs_dim: int
    action_names: tuple[str, ...]

    @property
    def n_actions(self) -> int:
        return len(self.action_names)


def actor_io(site: Site) -> ActorIO:
    return ActorIO(site_obs_dim(site), tuple(action_names(site)))


def encode(
    cells: np.ndarray,
    loaded: np.ndarray,
    in_service: np.ndarray,
    loads_remaining: np.ndarray,
    target_loads: int,
    n_cells: int,
) -> np.ndarray:
    """Observations of every truck, truck-major, batched over any shape ``S``.

    ``cells``, ``loaded``, ``in_service``: ``(N,) + S`` (row ``j`` is truck
    ``j``); ``loads_remaining``: ``S``. Returns ``(N,) + S + (obs_dim,)``
    float32, row ``i`` being truck ``i``'s observation. Truck-major keeps every
    inner loop over the contiguous batch axis.
    """
    cells = np.asarray(cells)
    n = cells.shape[0]
    lead = cells.shape[1:]
    m = int(np.prod(lead, dtype=np.int64))
    width = n_cells + PER_TRUCK_EXTRA
    dim = n * width + 1
    cells = cells.reshape(n, m)
    loaded = np.asarray(loaded, dtype=np.float32).reshape(n, m)
    in_service = np.asarray(in_service, dtype=np.float32).reshape(n, m)
    out = np.zeros((n, m, dim), dtype=np.float32)
    row_start = np.arange(m, dtype=np.int64) * dim
    for i in range(n):  # observer
        flat = out[i].reshape(-1)
        for j in range(n):  # j-th truck in observer i's list
            src = (i + j) % n
            flat[row_start + (j * width + cells[src])] = 1.0
            out[i, :, j * width + n_cells] = loaded[src]
            out[i, :, j * width + n_cells + 1] = in_service[src]
        out[i, :, -1] = np.asarray(loads_remaining, dtype=np.float32).reshape(m) / np.float32(target_loads)
    return out.reshape(n, *lead, dim)


class TruckObservation:
    """One truck's observation built in place: the onboard form of :func:`encode`.

    The same layout, written into one preallocated ``(obs_dim,)`` float32 buffer (pass
    ``out`` to build straight into, say, the actor's bound input), so a decision costs a
    handful of element writes instead of a batched encode. Equal to ``encode(...)[truck]``
    element for element (tested on every shipped site).
    """

    __slots__ = ("_blocks", "buf", "n_cells", "target_loads")

    def __init__(self, truck: int, n_trucks: int, n_cells: int, target_loads: int,
                 out: np.ndarray | None = None) -> None:
        if not 0 <= truck < n_trucks:
            raise ValueError(f"truck: {truck} is not in 0..{n_trucks - 1}")
        dim = obs_dim(n_cells, n_trucks)
        if out is None:
            out = np.zeros(dim, dtype=np.float32)
        elif out.shape != (dim,) or out.dtype != np.float32:
            raise ValueError(f"out: expected a ({dim},) float32 buffer, got {out.shape} {out.dtype}")
        self.buf = out
        self.n_cells = n_cells
        self.target_loads = target_loads
        width = n_cells + PER_TRUCK_EXTRA
        # (source truck, block start) in the observer's order: itself, then i+1, i+2, ... (mod N)
        self._blocks = tuple(((truck + j) % n_trucks, j * width) for j in range(n_trucks))

    def build(self, cells: Sequence[int], loaded: Sequence[bool], in_service: Sequence[bool],
              loads_remaining: int) -> np.ndarray:
        """Write the observation for truck-id-ordered ``cells``/``loaded``/``in_service``; returns the buffer."""
        buf, n_cells = self.buf, self.n_cells
        buf.fill(0.0)
        for src, base in self._blocks:
            c = cells[src]
            if not 0 <= c < n_cells:
                raise ValueError(f"cells: truck {src} is in cell {c}, not in 0..{n_cells - 1}")
            buf[base + c] = 1.0
            buf[base + n_cells] = loaded[src]
            buf[base + n_cells + 1] = in_service[src]
        buf[-1] = loads_remaining / self.target_loads
        return buf


def encode_for_truck(
    truck: int,
    cells: Sequence[int],
    loaded: Sequence[bool],
    in_service: Sequence[bool],
    loads_remaining: int,
    site: Site,
) -> np.ndarray:
    """One truck's observation ``(obs_dim,)`` (a new array), as the onboard runtime builds it.

    ``cells``, ``loaded``, ``in_service``: ``(N,)`` in truck-id order. A caller deciding
    repeatedly keeps a :class:`TruckObservation` instead.
    """
    enc = TruckObservation(truck, site.n_trucks, site.graph.n_cells, site.task.target_loads)
    return enc.build(cells, loaded, in_service, int(loads_remaining))


def decode(obs: np.ndarray, n_cells: int, n_trucks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Invert :func:`encode` for one observer: ``obs`` is ``S + (obs_dim,)``.

    Returns ``cells, loaded, in_service`` as ``(N,) + S`` in the observer's
    order (itself first, then partners i+1, i+2, ...) and ``loads_remaining_frac`` ``S``.
    """
    obs = np.asarray(obs)
    width = n_cells + PER_TRUCK_EXTRA
    blocks = obs[..., : n_trucks * width].reshape(*obs.shape[:-1], n_trucks, width)
    cells = np.moveaxis(blocks[..., :n_cells].argmax(axis=-1), -1, 0)
    loaded = np.moveaxis(blocks[..., n_cells] > 0.5, -1, 0)
    in_service = np.moveaxis(blocks[..., n_cells + 1] > 0.5, -1, 0)
    return cells, loaded, in_service, obs[..., -1]


def describe(site: Site) -> list[str]:
    """Names of every observation feature, in order (for docs and model metadata)."""
    g = site.graph
    names = []
    for j in range(site.n_trucks):
        who = "self" if j == 0 else f"partner{j}"
        names += [f"{who}.cell={g.cell_name(site, c)}" for c in range(g.n_cells)]
        names += [f"{who}.loaded", f"{who}.in_service"]
    return [*names, "loads_remaining_frac"]
