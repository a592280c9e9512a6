"""The hard-site suite stays hard: the best rule needs at least 1.15x the recorded optimum or upper bound.

The limits are recorded (``trainer/planning/limits.json``, by ``coophaul site optimal SITE --record``), as
solving them takes seconds to minutes. The check is cheap and sound: the recorded plan is replayed through
the environment and must finish in its upper bound, so the optimum is at most that; every rule is run
now. A site whose rules improve, or whose file changes (its sha256), fails here until recorded again.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.contract.site import SHIPPED, load_site
from trainer.env.task import TaskConfig
from trainer.planning.bounds import HARD_RATIO, rule_steps
from trainer.planning.suite import HARD_SUITE, check_record, recorded_limit

REPO = Path(__file__).parent.parent.parent


@pytest.mark.parametrize("name", HARD_SUITE)
def test_hard_site_best_rule_needs_115x_the_limit(name: str) -> None:
    site = load_site(name)
    entry = recorded_limit(site)
    assert entry is not None, f"{name}: no limit recorded for this site file (coophaul site optimal {name} --record)"
    check_record(name, entry)
    steps, _, plan = rule_steps(site, TaskConfig(site=name))
    assert plan is not None, f"{name}: no rule finishes"
    assert len(plan) >= HARD_RATIO * entry["upper_bound"], (name, steps, entry["upper_bound"])
    assert entry["lower_bound"] <= entry["upper_bound"]


def test_every_shipped_site_with_a_record_replays_its_plan() -> None:
    for name in SHIPPED:
        entry = recorded_limit(load_site(name))
        if entry is not None:
            check_record(name, entry)
            assert entry["lower_bound"] <= entry["upper_bound"]


def test_site_list_json_shows_every_shipped_site() -> None:
    proc = subprocess.run([sys.executable, "-m", "tools", "site", "list", "--json"], capture_output=True, text=True,
                          timeout=300, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stderr
    rows = {r["site"]: r for r in json.loads(proc.stdout)}
    assert list(rows) == list(SHIPPED)
    for name, row in rows.items():
        assert row["trucks"] == load_site(name).n_trucks and row["cells"] == load_site(name).graph.n_cells
        assert row["hard"] is (None if row["method"] is None else row["ratio_best_rule"] >= HARD_RATIO)
        assert (row["hard"] is True) == (name in HARD_SUITE)
