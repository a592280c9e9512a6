"""Shared fixtures of the runtime tests: a greedy-imitating bundle (fitted and exported once per session)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def greedy_bundle(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(bundle, signing.key, signing.pub) whose actors agree with the greedy dispatcher everywhere."""
    from tests.runtime.greedy_bundle import make_bundle

    return make_bundle(tmp_path_factory.mktemp("greedy"))


def run_python(args: list[str], timeout: float = 60.0, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    """``python ARGS`` from the repository root (or ``cwd``), output captured as text."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)
