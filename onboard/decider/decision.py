"""What passes between the Controller and the Decider: a request for a decision, and the decision.

A tick that finds a decision due takes a :class:`DecisionRequest`, a snapshot of what the decision reads (the
cell to decide in, the pose, the peers as estimated at that tick). The Decider answers it with a
:class:`Decision` after the tick's command has gone out; the Controller applies it from the next tick on,
with the pose of the snapshot, so the decision is the one the tick of the snapshot would have taken. A
decision taken on the approach to a move's target (``ahead``) is for that target, and drives from the arrival
there; a next move that goes on straight ahead is driven into without braking at the boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.estimation.filters import PeerEstimate


@dataclass(frozen=True, slots=True)
class DecisionRequest:
    """A snapshot of what one decision reads, taken at the tick ``now`` that found it due."""

    now: float
    cell: int  # the cell to decide in
    x_m: float
    y_m: float
    heading_rad: float
    peers: tuple[PeerEstimate, ...]
    ahead: bool = False  # taken on the approach to ``cell``, the move's target: it drives from the arrival


@dataclass(frozen=True, slots=True)
class Decision:
    """The Decider's answer to one :class:`DecisionRequest`."""

    request: DecisionRequest
    action: int  # what to drive: WAIT while held for a one-truck cell, in service, or once the task is over
    wanted: int  # the cell the chosen move leads to (the request's cell for a wait)
    held: bool  # ... a one-truck cell the move waits for, until it clears
    hold_spot: tuple[float, float] | None  # ... on this waiting spot (None: where it stands)
    event: str | None  # "loaded" / "dumped" / "done" when the task belief changed
    done: bool  # no load remains: the task is over and the truck holds
    obs: np.ndarray | None  # a copy of the observation the actor saw (None once the task is over)
