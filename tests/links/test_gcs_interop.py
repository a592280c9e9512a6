"""A stock ground station follows a truck's simulated firmware as it would an ArduPilot Rover in GUIDED.

The firmware is a real ``python -m firmware_sim`` over signed MAVLink 2 on 127.0.0.1; the ground station is
``stock_gcs.py``, a separate process with pymavlink's mavutil and no coophaul code.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from onboard.contract.site import load_site
from onboard.links.mavlink_dialect import mavlink2 as mav
from onboard.links.mavlink_keys import save_key

from .harness import KEY, REPO, free_port_offset

ORIGIN = {"lat": 47.3977, "lon": 8.5456, "alt": 408.0}


def site_with_origin(tmp_path: Path) -> Path:
    data = yaml.safe_load(Path(load_site("default").source).read_text())
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump({**data, "origin": ORIGIN}))
    return path


def test_a_stock_pymavlink_ground_station_arms_gets_acks_and_follows_the_position(tmp_path: Path) -> None:
    key = save_key(tmp_path / "fleet.key", KEY)
    offset = free_port_offset(2)
    world = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--site", str(site_with_origin(tmp_path)), "--link", "mavlink",
         "--key", str(key), "--port-offset", str(offset), "--max-seconds", "30"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert world.stdout is not None and json.loads(world.stdout.readline())["event"] == "ready"
        gcs = subprocess.run([sys.executable, str(Path(__file__).with_name("stock_gcs.py")), str(14600 + offset),
                              KEY.hex()], capture_output=True, text=True, timeout=60, cwd="/")
        assert gcs.returncode == 0, gcs.stderr
        seen = json.loads(gcs.stdout)
    finally:
        world.terminate()
        out, err = world.communicate(timeout=30)
    assert seen["heartbeat"] == {"type": mav.MAV_TYPE_GROUND_ROVER, "system": 1, "component": 1, "custom_mode": 15}
    assert seen["guided_ack"] == mav.MAV_RESULT_ACCEPTED
    assert seen["arm_ack"] == mav.MAV_RESULT_ACCEPTED and seen["armed"]
    assert seen["disarm_ack"] == mav.MAV_RESULT_ACCEPTED and seen["disarmed"]
    assert seen["unsupported_ack"] == mav.MAV_RESULT_UNSUPPORTED
    rates = seen["rates_hz"]
    assert rates["LOCAL_POSITION_NED"] >= 4.0 and rates["GLOBAL_POSITION_INT"] >= 4.0, rates
    assert 0.5 <= rates["HEARTBEAT"] <= 2.0, rates  # 1 Hz, plus one on each change of armed
    site = load_site("default")
    start = site.graph.cell_xy[site.node_index[site.starts[0]]] * site.scale_m  # truck 0 stands at its start
    lpn, gpi = seen["last"]["LOCAL_POSITION_NED"], seen["last"]["GLOBAL_POSITION_INT"]
    assert (lpn["x"], lpn["y"]) == (pytest.approx(start[1], abs=0.05), pytest.approx(start[0], abs=0.05))  # N, E
    assert abs(gpi["lat"] / 1e7 - ORIGIN["lat"]) < 0.01 and abs(gpi["lon"] / 1e7 - ORIGIN["lon"]) < 0.01
    assert gpi["alt"] == 408_000
    final = json.loads(out.strip().splitlines()[-1])
    assert final["event"] == "final" and final["gcs"]["0"]["acks"] >= 4, err

