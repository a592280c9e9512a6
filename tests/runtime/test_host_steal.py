"""The bench's steal-time meter (tools/bench/host_steal.py): read from a /proc/stat-shaped file, and from this
machine's own."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from tools.bench.host_steal import StealMeter, cpu_jiffies

STAT = "cpu  {user} 0 {system} {idle} 10 0 5 {steal} 40 0\ncpu0 1 2 3 4 5 6 7 8 9 10\nintr 1 2\n"


def _write(path: Path, user: int, system: int, idle: int, steal: int) -> None:
    path.write_text(STAT.format(user=user, system=system, idle=idle, steal=steal))


def test_the_share_of_steal_between_two_reads(tmp_path: Path) -> None:
    stat = tmp_path / "stat"
    _write(stat, 100, 50, 800, 35)
    assert cpu_jiffies(stat) == (100 + 50 + 800 + 10 + 5 + 35, 35)  # guest (40) is inside user already
    with StealMeter(stat) as m:
        _write(stat, 150, 60, 860, 65)  # +50 +10 +60 +30 steal: 150 ticks, 30 of them stolen
    assert m.percent == 20.0


@pytest.mark.parametrize("text", ["", "intr 1 2\n", "cpu\n"])
def test_no_figure_where_the_file_says_nothing(tmp_path: Path, text: str) -> None:
    stat = tmp_path / "stat"
    stat.write_text(text)
    with StealMeter(stat) as m:
        pass
    assert m.percent is None
    assert StealMeter(tmp_path / "missing").__enter__().percent is None


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="Linux only")
def test_this_machine_reports_a_share_between_0_and_100() -> None:
    with StealMeter() as m:
        end = time.monotonic() + 0.3  # a few clock ticks of work
        while time.monotonic() < end:
            pass
    assert m.percent is not None and 0.0 <= m.percent <= 100.0
