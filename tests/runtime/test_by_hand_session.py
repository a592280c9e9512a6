"""The README's two trucks by hand: the hub, the world and each runtime are processes of their own, started as a
user would, and the whole session ends by itself once the task is done."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from onboard.bundle import install_bundle
from onboard.contract.site import load_site
from tests.runtime.conftest import REPO

SESSION_TIMEOUT_S = 150.0


def _spawn(args: list[str], log: Path, stdout: int | None = None) -> subprocess.Popen[bytes]:
    """``python ARGS`` from the repository root; stderr to ``log``, stdout to ``log`` with ``.out`` or piped."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with log.open("wb") as err, log.with_suffix(".out").open("wb") as out:
        return subprocess.Popen([sys.executable, *args], stdout=stdout or out, stderr=err, cwd=REPO, env=env)


def test_runtimes_and_hub_stop_by_themselves_once_the_task_is_done(greedy_bundle: tuple[Path, Path, Path],
                                                                   tmp_path: Path) -> None:
    """``--until-done`` on the world and the runtimes, ``--until-closed`` on the hub: every process exits 0 with
    nobody stopping it, each runtime having counted the task done and braked, and the hub last."""
    bundle, _, pub = greedy_bundle
    site = load_site("default")
    for truck in (0, 1):
        install_bundle(bundle, tmp_path / f"t{truck}", truck, pub, site.sha256)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["hub"] = _spawn(["-m", "onboard.links.slcan_hub", "--ports", "4", "--until-closed", "--link-dir",
                               str(tmp_path / "can")], tmp_path / "hub.log", stdout=subprocess.PIPE)
        assert procs["hub"].stdout is not None
        links = json.loads(procs["hub"].stdout.readline())["links"]
        procs["world"] = _spawn(["-m", "firmware_sim", "--link", "can", "--can-channels", f"{links[0]},{links[1]}",
                                 "--speedup", "6", "--until-done"], tmp_path / "world.log")
        for truck in (0, 1):
            procs[f"truck_{truck}"] = _spawn(
                ["-m", "onboard.runtime", "--root", str(tmp_path / f"t{truck}"), "--truck", str(truck), "--link",
                 "can", "--can-interface", "slcan", "--can-channel", links[2 + truck], "--speedup", "6",
                 "--pub", str(pub), "--summary", str(tmp_path / f"t{truck}.json"), "--until-done"],
                tmp_path / f"truck_{truck}.log")
        deadline = time.monotonic() + SESSION_TIMEOUT_S
        while time.monotonic() < deadline and any(p.poll() is None for p in procs.values()):
            if any(p.poll() for p in procs.values()):  # one failed: no need to wait for the rest
                break
            time.sleep(0.5)
        running = [name for name, p in procs.items() if p.poll() is None]
        logs = {name: (tmp_path / f"{name}.log").read_text(errors="replace")[-600:] for name in procs}
        assert not running, f"still running after {SESSION_TIMEOUT_S:g} s: {running}; logs: {logs}"
        assert {name: p.returncode for name, p in procs.items()} == dict.fromkeys(procs, 0), logs
        final = json.loads((tmp_path / "world.out").read_text().splitlines()[-1])
        assert final["stopped"] == "done" and final["delivered"] == site.task.target_loads
        for truck in (0, 1):
            summary = json.loads((tmp_path / f"t{truck}.json").read_text())
            assert summary["task_done"] is True, summary
            assert "the task is done" in logs[f"truck_{truck}"]
        assert "every port closed again" in logs["hub"]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(5)
