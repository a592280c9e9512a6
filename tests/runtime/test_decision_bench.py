"""The decision-latency benchmark's own process: it runs, reports back to back and paced figures, holds no trainer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.runtime.conftest import REPO, run_python


def test_the_latency_bench_reports_ticks_and_decisions_back_to_back_and_paced(
        greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, _ = greedy_bundle
    done = run_python(["-m", "tools.bench.decision_latency", "--model", str(bundle / "truck_0.onnx"),
                       "--decisions", "300", "--paced", "10", "--bytecodes", "50"], timeout=120)
    assert done.returncode == 0, done.stderr
    r = json.loads(done.stdout)
    for part in ("tick_us", "decision_us"):
        assert r[part]["n"] == 300 and 0 < r[part]["p50"] <= r[part]["p99"] <= r[part]["max"], r[part]
        assert r["paced"][part]["n"] == 10
    assert r["ticks_without_a_decision"] < 30
    assert r["trainer_side_modules_loaded"] == []
    b = r["bytecodes"]  # load-independent: the path each runs
    assert b["n"] == 50 and b["tick"]["per_call"] > 500 and b["decision"]["per_call"] > 100, b
    assert any(f["function"].startswith("estimation/mapmatch.py") for f in b["tick"]["by_function"])
    assert any(f["function"].startswith("decider/decider.py") for f in b["decision"]["by_function"])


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
