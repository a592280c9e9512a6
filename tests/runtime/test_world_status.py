"""`python -m firmware_sim` prints a status line every 5 s, or every 0.5 s with --verbose."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .conftest import REPO


@pytest.mark.parametrize(("flags", "lines"), [([], 1), (["--verbose"], 4), (["--verbose", "--status-every", "1"], 2)])
def test_status_lines_come_every_few_seconds_unless_verbose(flags: list[str], lines: int) -> None:
    proc = subprocess.run([sys.executable, "-m", "firmware_sim", "--can-interface", "virtual", "--max-seconds", "1.8",
                           *flags], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    events = [json.loads(line)["event"] for line in proc.stdout.splitlines()]
    assert events[0] == "ready" and events[-1] == "final" and events.count("status") == lines, events
