"""The league end to end on two tiny sites with 2 swarms and a tiny budget, and its resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
REPO = HERE.parent.parent
SETS = {"env_steps": 400, "hidden": 16, "batch_size": 16, "learning_starts": 100, "eval_every": 400,
        "checkpoint_every": 400, "eval_random_starts": 1, "threads": 1}


def _league(out: Path, *extra: str) -> subprocess.CompletedProcess:
    sets = [f"--set={k}={v}" for k, v in SETS.items()]
    cmd = [sys.executable, "-m", "tools", "league", "--site", str(HERE / "tiny.yaml"), "--site",
           str(HERE / "tiny3.yaml"), "--swarms", "2", "--out", str(out), "--quiet", "--json", *sets, *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def test_league_end_to_end_on_two_tiny_sites_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "league"
    proc = _league(out)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert [s["name"] for s in report["sites"]] == ["tiny", "tiny3"]
    for site in report["sites"]:
        assert site["method"] == "bfs" and site["lower_bound"] == site["upper_bound"]
        rows = site["rows"]
        assert {"expectation-fee0.6", "maximum-fee0.6", "maximum-fee0", "maximum-fee1", "iddpg", "maddpg-central",
                "greedy", "queue-aware", "reroute", "random"} == set(rows)
        for name in ("greedy", "queue-aware", "reroute"):
            assert rows[name]["finished"] == 1 and rows[name]["vs_upper_bound"] >= 1.0
        for r in rows.values():
            assert len(r["test_steps"]) == r["swarms"] and 0 <= r["finish_rate"] <= 1
            if r["median_steps"] is not None:
                lo, hi = r["median_ci95"]
                assert lo <= r["median_steps"] <= hi and r["median_steps"] >= site["upper_bound"]
        assert site["winner"] is None or rows[site["winner"]]["finish_rate"] >= report["win_finish_rate"]
    assert (out / "LEADERBOARD.md").read_text().count("## ") == 2
    assert (out / "leaderboard.png").stat().st_size > 1000
    # a rerun reuses every finished run: the same report
    again = _league(out)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["sites"] == report["sites"] or _same_but_seconds(json.loads(again.stdout), report)
    # another --swarms on the same --out is refused before anything trains
    other = subprocess.run([sys.executable, "-m", "tools", "league", "--site", str(HERE / "tiny.yaml"), "--swarms", "3",
                            "--out", str(out), *[f"--set={k}={v}" for k, v in SETS.items()]],
                           capture_output=True, text=True, timeout=300, cwd=REPO,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
    assert other.returncode == 2 and "other --swarms" in other.stderr


def _same_but_seconds(a: dict, b: dict) -> bool:
    for sa, sb in zip(a["sites"], b["sites"], strict=True):
        for name in sa["rows"]:
            ra = {k: v for k, v in sa["rows"][name].items() if k != "seconds"}
            rb = {k: v for k, v in sb["rows"][name].items() if k != "seconds"}
            if ra != rb:
                return False
    return True
