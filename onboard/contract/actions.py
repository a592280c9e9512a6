"""The discrete action set of one truck (the same for every truck on a site).

``A = 1 + D`` actions, ``D`` being the largest number of exits of any cell:

* ``0`` — ``wait``: stay where you are (a truck in service always waits);
* ``k`` for ``1 <= k <= D`` — ``exit_{k-1}``: move one unit along the cell's
  exit ``k - 1`` (see :class:`onboard.contract.site.CellGraph` for the exit order). An
  exit the cell does not have is a wait.

Backing off is an ordinary move: on an edge, the exit towards the end you came
from. A move the environment blocks (a full cell, or two trucks that would pass
each other on a single-lane road) is a wait as well.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # onboard.contract.site builds its cell graph's next_cell on this module's
    from onboard.contract.site import Site

WAIT = 0


def next_cell(exits: list[list[int]], cell: int, action: int) -> int:
    """The cell ``action`` leads to from ``cell``, by a cell graph's ``exits`` table: itself for a wait, an
    exit the cell lacks, or an action out of range (a peer's broadcast is read this way too, so it is not
    validated here)."""
    row = exits[cell]
    if 1 <= action <= len(row):
        nb = row[action - 1]
        if nb >= 0:
            return nb
    return cell


def n_actions(site: Site) -> int:
    return 1 + site.graph.max_degree


def action_names(site: Site) -> list[str]:
    return ["wait"] + [f"exit_{k}" for k in range(site.graph.max_degree)]


