"""A rehearsed decision (:mod:`onboard.rehearsal`) is a real one, on the understudy (that it changes nothing of
the live runtime's: ``tests/runtime/test_lockstep.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.drive_profile import DriveProfile
from onboard.observation import site_obs_dim
from onboard.rehearsal import Rehearsal
from onboard.site import load_site


class Counting:
    """An actor that counts its runs and walks through the actions."""

    def __init__(self, n_actions: int) -> None:
        self.n_actions = n_actions
        self.runs = 0
        self.observations: list[np.ndarray] = []

    def act(self, obs: np.ndarray) -> int:
        self.runs += 1
        self.observations.append(np.array(obs))
        return self.runs % self.n_actions


@pytest.mark.parametrize("site_name", ["default", "three-trucks", "two-bottlenecks"])
def test_each_rehearsal_is_one_decision_through_the_actor_for_every_truck(site_name: str) -> None:
    site = load_site(site_name)
    for truck in range(site.n_trucks):
        actor = Counting(site.graph.max_degree + 1)
        rehearsal = Rehearsal(site, truck, actor, DriveProfile(site, speedup=6.0))
        u = rehearsal.understudy
        assert u.operating and not u.task_done  # brought up: it can decide
        runs, decisions = actor.runs, u.decisions
        for _ in range(300):  # 6 s of its clock: its task never ends, nor its decisions
            rehearsal.run()
        assert rehearsal.rehearsals == 300
        assert u.decisions - decisions == 300 and actor.runs - runs == 300, (site_name, truck)
        assert u.operating and not u.task_done and not u.task.in_service
        obs = actor.observations[-1]
        assert obs.shape == (site_obs_dim(site),) and np.isfinite(obs).all() and obs.any()  # a real observation


def test_a_failing_rehearsal_stops_the_rehearsals_and_not_the_truck(capsys: pytest.CaptureFixture[str]) -> None:
    """The loop's ``on_wake`` (a unit test of that one method: the loop around it is the SIL's to show)."""
    from types import SimpleNamespace

    from onboard.runtime import RuntimeLoop

    class Failing:
        runs = 0
        rehearsals = 7  # taken before this one failed

        def run(self) -> None:
            self.runs += 1
            raise ValueError("boom")

    loop = RuntimeLoop.__new__(RuntimeLoop)
    loop.config = SimpleNamespace(truck=1)  # type: ignore[assignment]
    loop.core = SimpleNamespace(may_decide=False)  # type: ignore[assignment]
    failing = Failing()
    loop.rehearsal = failing  # type: ignore[assignment]
    loop._rehearsed = 0
    loop._rehearse()
    assert failing.runs == 0  # no decision can come: nothing rehearsed
    loop.core.may_decide = True
    loop._rehearse()  # no exception out of it
    assert failing.runs == 1 and loop.rehearsal is None
    assert loop.rehearsals == 7  # the summary still counts those taken before
    assert capsys.readouterr().err == "onboard truck 1: rehearsals stopped: ValueError: boom\n"
    loop._rehearse()
    assert failing.runs == 1
