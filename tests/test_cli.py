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


WITHOUT_TRAIN_EXTRA = """
import sys
for name in ("torch", "pydantic"):  # as in an install without the train extra
    sys.modules[name] = None
from tools.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_without_an_extra_its_commands_are_listed_as_such_and_refused_in_one_line() -> None:
    def run(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-c", WITHOUT_TRAIN_EXTRA, *argv], capture_output=True, text=True,
                              timeout=120)

    listed = run("--help")
    assert listed.returncode == 0
    assert "not in this install: needs torch, from the train extra" in " ".join(listed.stdout.split())
    train = run("train", "--config", "maximum-fee0")
    assert train.returncode == 2 and "pip install 'coophaul[train]'" in train.stderr, train.stderr
    assert len(train.stderr.strip().splitlines()) == 1, train.stderr
