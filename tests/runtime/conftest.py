"""Shared fixtures of the runtime tests: a greedy-imitating bundle (fitted and exported once per session)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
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


@pytest.fixture()
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """A ROS_DOMAIN_ID no other test on this host holds (a lock file per id), set for this test and what it starts:
    another monitor on the host (a user's, a concurrent test run's) publishes the same topic names."""
    import fcntl
    import random

    for domain in random.sample(range(1, 101), 100):
        f = open(f"/tmp/coophaul-ros-domain-{domain}.lock", "a")  # noqa: SIM115 - held for the test, closed below
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        try:
            yield domain
        finally:
            f.close()
        return
    raise RuntimeError("no free ROS domain id in 1..100")
