"""Two truck processes exchange TruckState with no central node: over CAN through the slcan hub
(a third process), and over signed MAVLink on UDP 127.0.0.1.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from .harness import KEY, REPO, SlcanHubProcess, free_port_offset

PEER = REPO / "tests" / "links" / "peer_process.py"


def _run_pair(argv_of: list[list[str]]) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen([sys.executable, str(PEER), *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        for argv in argv_of
    ]
    reports = []
    for p in procs:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, f"peer failed ({p.returncode}): {out.decode()} {err.decode()[-2000:]}"
        reports.append(json.loads(out.decode().strip().splitlines()[-1]))
    return reports


def _check(reports: list[dict]) -> None:
    for r in reports:
        assert r["ok"] and r["in_order"], r
        assert all(n >= 10 for n in r["heard"].values()), r
        rejected = {k: v for k, v in r["stats"]["rejected"].items() if v}
        # A process that joins between the two CAN frames of a peer's TruckState drops that half, once.
        if rejected.get("incomplete") == 1:
            del rejected["incomplete"]
        assert not rejected, r


def test_two_processes_over_can_slcan_hub() -> None:
    hub = SlcanHubProcess(ports=2)
    try:
        _check(_run_pair([["can", "--channel", hub.ports[t], "--truck", str(t), "--peers", "0,1"] for t in (0, 1)]))
    finally:
        hub.close()


@pytest.mark.parametrize("trucks", [2, 3])
def test_processes_over_signed_mavlink_udp(trucks: int) -> None:
    offset = free_port_offset(trucks)
    peers = ",".join(str(t) for t in range(trucks))
    argv = [
        ["mavlink", "--port-offset", str(offset), "--truck", str(t), "--peers", peers, "--key-hex", KEY.hex()]
        for t in range(trucks)
    ]
    _check(_run_pair(argv))
