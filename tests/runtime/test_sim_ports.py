"""`coophaul sim --link mavlink` takes the DESIGN.md ports (ground station 127.0.0.1:14550) where it can, and says
which offset it took."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from onboard.links.mavlink_link import MavlinkPorts, free_port_offset

from .conftest import REPO


def test_the_preferred_offset_is_taken_where_its_ports_are_free() -> None:
    off = free_port_offset(2)
    assert free_port_offset(2, prefer=off) == off
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", MavlinkPorts().shifted(off).gcs))  # a ground station listening there
        assert free_port_offset(2, prefer=off, gcs=False) == off
        assert free_port_offset(2, prefer=off) != off
        s2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with s2:
            s2.bind(("127.0.0.1", MavlinkPorts().shifted(off).firmware(1)))
            assert free_port_offset(2, prefer=off, gcs=False) != off


def test_a_ground_station_on_14550_hears_the_trucks_of_a_default_sim(greedy_bundle: tuple[Path, Path, Path]) -> None:
    """A plain pymavlink listener on 127.0.0.1:14550 (where it can bind it) hears both trucks; either way the sim
    reports the offset it chose, on stderr and in --json."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    bundle, _, pub = greedy_bundle
    gcs = None
    with contextlib.suppress(OSError):
        gcs = mavutil.mavlink_connection("udpin:127.0.0.1:14550", dialect="ardupilotmega")
    sim = subprocess.Popen([sys.executable, "-m", "tools", "sim", "--bundle", str(bundle), "--pub", str(pub),
                            "--link", "mavlink", "--timeout", "15", "--json"], cwd=REPO, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    heard: dict[int, set[str]] = {}
    try:
        deadline = time.monotonic() + 60
        while gcs is not None and sim.poll() is None and time.monotonic() < deadline:
            m = gcs.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.5)
            if m is not None:
                heard.setdefault(m.get_srcSystem(), set()).add(m.get_type())
        out, err = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
        if gcs is not None:
            gcs.close()
    result = json.loads(out)
    offset = result["port_offset"]
    assert f"MAVLink port offset {offset}: the trucks report to a ground station on 127.0.0.1:{14550 + offset}" in err
    if gcs is not None and offset == 0:
        assert heard == {1: {"HEARTBEAT", "LOCAL_POSITION_NED"}, 2: {"HEARTBEAT", "LOCAL_POSITION_NED"}}, heard
    else:  # another process holds the DESIGN.md ports: the sim moved, and said so
        assert offset != 0 and "(the default ports were taken)" in err
