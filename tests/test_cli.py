"""The ``coophaul`` entry point itself: its version, and every command listed."""

from __future__ import annotations

import subprocess
import sys

from onboard import __version__
from tools.cli import COMMANDS


def test_coophaul_says_its_version_and_lists_every_command() -> None:
    version = subprocess.run([sys.executable, "-m", "tools", "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.strip() == f"coophaul {__version__}"
    listed = subprocess.run([sys.executable, "-m", "tools", "--help"], capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0 and "not in this install" not in listed.stdout  # the dev install has every extra
    assert all(f"    {name}" in listed.stdout for name in COMMANDS)
