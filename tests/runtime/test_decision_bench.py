"""The decision-latency benchmark's own process: it runs, reports back to back and paced figures, holds no trainer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.runtime.conftest import REPO, run_python


def test_the_latency_bench_reports_back_to_back_and_paced_decisions(greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, _ = greedy_bundle
    done = run_python(["-m", "tools.bench.decision_latency", "--model", str(bundle / "truck_0.onnx"),
                       "--decisions", "300", "--paced", "10", "--idle-ticks", "2", "--rehearsal-memory", "400"],
                      timeout=120)
    assert done.returncode == 0, done.stderr
    r = json.loads(done.stdout)
    assert r["n"] == 300 and r["ticks_without_a_decision"] < 30
    assert 0 < r["p50"] <= r["p99"] <= r["max"]
    assert r["reference"]["p50"] > 0
    paced = r["paced"]
    assert paced["n"] == 10 and paced["idle_ticks"] == 2 and 0 < paced["p50"] <= paced["max"]
    without = paced["without_rehearsal"]  # the same decisions, every other one, none rehearsed before them
    assert 0 < without["p50"] <= without["p99"] <= without["max"]
    assert 10 <= paced["rehearsals"] <= 2 * 10 * 3  # up to two in each of the 3 periods before each of the 10
    split = paced["split_us"]  # where each rehearsed decision's time went
    assert split["on_cpu"]["n"] == split["off_cpu"]["n"] == 10 and sum(split["over_budget"].values()) <= 10
    assert 0 < split["on_cpu"]["p50"] <= paced["max"]
    # the wait before each decision, rehearsed or not, foreseen to decide: polled for --decision-spin-ms
    assert paced["decision_spin_ms"] == 5.0 and paced["foreseen_waits"] >= 2 * 10
    assert r["decision_path"] == "interpreted"  # this checkout's code (a truck's install: test_isolation.py)
    assert set(paced["actor_after_busy_gap_p50_us"]) == {"0.1ms", "1ms", "20ms"}
    assert all(v > 0 for v in paced["actor_after_busy_gap_p50_us"].values())
    assert r["trainer_side_modules_loaded"] == []
    memory = r["rehearsal_memory"]  # 2,000 rehearsals, then four quarters of 400
    assert [g["rehearsals"] for g in memory["growth"]] == [2100, 2200, 2300, 2400]
    assert 50 < memory["rss_mb_after_warm"] < 150 and all(abs(g["grown_mb"]) < 5 for g in memory["growth"])


# What one decision executes, in bytecodes (3,807 at 048a724 with this bundle; 3,736 with the demo swarm's): a
# budget that fails on a decision path grown by a fifth, whatever the machine's load. Raise it knowingly.
DECISION_BYTECODE_BUDGET = 4_500


def test_a_decision_executes_no_more_bytecodes_than_its_budget(greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, _ = greedy_bundle
    runs = [run_python(["-m", "tools.bench.decision_latency", "--model", str(bundle / "truck_0.onnx"),
                        "--decisions", "10", "--bytecodes", "200"], timeout=120) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    counts = [json.loads(r.stdout)["bytecodes"] for r in runs]
    assert counts[0]["per_decision"] == counts[1]["per_decision"]  # load-independent: the same count twice
    b = counts[0]
    assert b["n"] == 200 and 1_000 <= b["per_decision"] <= DECISION_BYTECODE_BUDGET, b
    names = [f["function"] for f in b["by_function"]]
    assert any(n.startswith("onboard/mapmatch.py") for n in names) and not any("bench/" in n for n in names)
    assert sum(f["per_decision"] for f in b["by_function"]) <= b["per_decision"]


def test_the_latency_bench_refuses_a_missing_model_in_one_line(tmp_path: Path) -> None:
    done = run_python(["-m", "tools.bench.decision_latency", "--model", str(tmp_path / "none.onnx")], timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "none.onnx" in lines[0] and "Traceback" not in done.stderr


@pytest.mark.parametrize(("args", "message"), [
    (["env", "--seconds", "-1"], "--seconds: must be a finite number > 0, got -1.0"),
    (["env", "--seconds", "nan"], "--seconds: must be a finite number > 0, got nan"),
    (["onboard", "--jitter-seconds", "-5"], "--jitter-seconds: must be a finite number > 0, got -5.0"),
    (["onboard", "--decisions", "0"], "--decisions: must be >= 1, got 0"),
    (["onboard", "--decisions", "-5"], "--decisions: must be >= 1, got -5"),
    (["sim", "--speedup", "-3"], "--speedup: must be in 0.1..50, got -3.0"),
    (["sim", "--speedup", "nan"], "--speedup: must be in 0.1..50, got nan"),
    (["env", "--fuzz"], "--fuzz: only for bench onboard, not env (it would be ignored)"),
    (["train", "--decisions", "500"], "--decisions: only for bench onboard, not train (it would be ignored)"),
    (["env", "--link", "can"], "--link: only for bench onboard and sim, not env (it would be ignored)"),
    (["sim", "--onboard-python", "py"], "--onboard-python: only for bench onboard, not sim (it would be ignored)"),
    (["onboard", "--rounds", "2", "--onboard-python", "none"],
     "--rounds: only with a truck's install to compare (--onboard-python, or this checkout's .venv-onboard); it "
     "would be ignored"),
    (["onboard", "--rounds", "0", "--onboard-python", "py"], "--rounds: must be >= 1, got 0"),
    (["onboard", "--onboard-python", "/nonexistent/python"],
     "--onboard-python: cannot run '/nonexistent/python' (No such file or directory)"),
])
def test_bench_refuses_bad_options_before_starting(tmp_path: Path, args: list[str], message: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "tools", "bench", *args], cwd=tmp_path, capture_output=True,
                          text=True, timeout=30, env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0] == f"coophaul bench: error: {message}"
    assert list(tmp_path.iterdir()) == []
