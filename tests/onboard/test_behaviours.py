"""The Controller's behaviour table: its order, and that the first behaviour that proposes a command drives."""

from __future__ import annotations

import itertools

import pytest

from onboard.contract.messages import DriveCommand, FirmwareStatus, PositionFix
from onboard.contract.site import load_site
from onboard.control.behaviours import BEHAVIOURS, Behaviour, TickContext
from onboard.control.controller import Controller
from onboard.control.drive_profile import DriveProfile
from onboard.decider.task_belief import TaskBelief

SITE = load_site("default")
ORDER = ["road-return", "standoff-escape", "move", "settle", "make-way", "hold-spot", "stand"]


def test_the_table_is_in_priority_order() -> None:
    assert [b.name for b in BEHAVIOURS] == ORDER


def _controller() -> Controller:
    ctl = Controller(SITE, 0, DriveProfile(SITE, speedup=6.0), TaskBelief(), expected_peers=())
    x, y, _ = ctl.profile.start_pose(0)
    for k in range(5):
        ctl.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), 0.02 * k)
        ctl.on_message(PositionFix(0, x, y, 0.02), 0.02 * k)
        ctl.tick(0.02 * k)
    return ctl


# which of the six behaviours above stand propose: every single one, every pair, and none
ROWS = [{i} for i in range(len(ORDER) - 1)] + [set(c) for c in itertools.combinations(range(len(ORDER) - 1), 2)]


@pytest.mark.parametrize("proposing", [*ROWS, set()], ids=lambda s: "+".join(ORDER[i] for i in sorted(s)) or "none")
def test_the_first_behaviour_that_proposes_drives_and_those_below_are_preempted(
        proposing: set[int], monkeypatch: pytest.MonkeyPatch) -> None:
    """Each behaviour replaced by one that proposes (or not, as the row says) and records what it was told: the
    highest that proposes drives the tick (stand, last, always does), is told what the safety layer made of its
    command, and every one below it is preempted."""
    ctl = _controller()
    seen: dict[str, list[str]] = {b.name: [] for b in ctl.behaviours}

    def fake(b: Behaviour, i: int) -> None:
        cmd = DriveCommand(0, 0.01 * (i + 1), 0.0, True)
        propose = i in proposing or b.name == "stand"
        monkeypatch.setattr(b, "command", lambda ctx: (seen[b.name].append("asked"), cmd)[1] if propose else
                            seen[b.name].append("asked"))
        monkeypatch.setattr(b, "preempted", lambda: seen[b.name].append("preempted"))
        monkeypatch.setattr(b, "checked", lambda ctx, d: seen[b.name].append("checked"))

    for i, b in enumerate(ctl.behaviours):
        fake(b, i)
    result = ctl.tick(1.0)
    winner = min(proposing, default=len(ORDER) - 1)
    assert result.behaviour == ORDER[winner]
    for i, name in enumerate(ORDER):
        expected = ["asked"] if i < winner else ["asked", "checked"] if i == winner else ["preempted"]
        assert seen[name] == expected, (name, seen)


def test_a_context_says_what_the_behaviours_read() -> None:
    """What a tick hands its behaviours: a stopped, operating truck at its start waits, so stand drives."""
    ctl = _controller()
    result = ctl.tick(1.0)
    assert result.behaviour == "stand" and ctl.operating
    fields = set(TickContext.__dataclass_fields__)
    assert fields == {"now", "own", "off_line_m", "peers", "active", "moving", "deciding"}
