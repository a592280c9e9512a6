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


LOADED = """
import sys
from tools.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(sorted(m for m in ("torch", "pydantic", "ortools", "rclpy", "matplotlib") if m in sys.modules))
"""


def test_a_command_loads_only_what_it_needs() -> None:
    """The list and a light command's help import none of the heavy packages other commands need; a command that
    needs them gets them."""
    def loaded(*argv: str) -> str:
        done = subprocess.run([sys.executable, "-c", LOADED, *argv], capture_output=True, text=True, timeout=120)
        return done.stdout.strip().splitlines()[-1]

    assert loaded("--help") == "[]"
    assert loaded("keys", "--help") == "[]"
    assert "pydantic" in loaded("train", "--help")  # its config model, for the --config names
    listed = subprocess.run([sys.executable, "-m", "tools", "--help"], capture_output=True, text=True, timeout=60)
    assert all(help_text[:20] in " ".join(listed.stdout.split()) for help_text in COMMANDS.values())
