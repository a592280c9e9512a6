"""The limit beyond breadth-first search: CP-SAT agrees with BFS where BFS finishes, and its plans replay."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.contract.site import load_site
from trainer.env.task import TaskConfig
from trainer.planning.bounds import rule_steps
from trainer.planning.cpsat import plan_cpsat, replay
from trainer.planning.optimal import solve

HERE = Path(__file__).parent
REPO = HERE.parent.parent
SMALL = [str(HERE / "tiny.yaml"), str(HERE / "tiny3.yaml")]


@pytest.mark.parametrize("site", SMALL)
def test_cpsat_agrees_with_bfs_and_its_plan_replays(site: str) -> None:
    config = TaskConfig(site=site)
    exact = solve(config)
    assert exact.exact
    _, _, hint = rule_steps(load_site(site), config)
    result = plan_cpsat(config, hint=hint, time_limit_s=60, workers=2)
    assert result.status == "OPTIMAL" and result.exact and result.gap == 0.0
    assert result.lower_bound == result.upper_bound == exact.optimal_steps
    assert result.replayed and replay(config, result.plan) == exact.optimal_steps


def test_cpsat_without_a_hint_finds_the_optimum_in_a_longer_horizon() -> None:
    config = TaskConfig(site=SMALL[1])
    exact = solve(config).optimal_steps
    result = plan_cpsat(config, horizon=exact + 4, time_limit_s=60, workers=2)
    assert result.upper_bound == exact == result.lower_bound


def test_cpsat_beats_the_rules_where_they_leave_time() -> None:
    config = TaskConfig(site=SMALL[1])
    _, _, hint = rule_steps(load_site(SMALL[1]), config)
    assert hint is not None and len(hint) > solve(config).optimal_steps  # every rule leaves a step here
    assert plan_cpsat(config, hint=hint, time_limit_s=60, workers=2).upper_bound < len(hint)


def test_cpsat_reports_infeasible_horizon_as_a_lower_bound() -> None:
    config = TaskConfig(site=SMALL[0])
    exact = solve(config).optimal_steps
    result = plan_cpsat(config, horizon=exact - 1, time_limit_s=30, workers=2)
    assert result.status == "INFEASIBLE" and result.upper_bound is None and result.lower_bound == exact


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools", "site", *args], capture_output=True, text=True,
                          timeout=300, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_cli_optimal_beyond_bfs_gives_cpsat_bounds_as_json() -> None:
    proc = _cli("optimal", SMALL[1], "--max-states", "10", "--time-limit", "60", "--workers", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["method"] == "cp-sat" and out["replayed"] is True
    assert out["lower_bound"] == out["upper_bound"] == 15 and out["gap"] == 0.0
    assert out["rules"] == {"greedy": 16, "queue-aware": 16, "reroute": 16} and out["best_rule_steps"] == 16


def test_cli_optimal_bfs_json_and_bad_time_limit() -> None:
    proc = _cli("optimal", SMALL[0], "--json")
    out = json.loads(proc.stdout)
    assert out["method"] == "bfs" and out["lower_bound"] == out["upper_bound"] == 11 and out["gap"] == 0.0
    bad = _cli("optimal", SMALL[0], "--time-limit", "0")
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].endswith("--time-limit: must be > 0 seconds, "
                                                                               "got 0.0")
