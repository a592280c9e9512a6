"""The ROS 2 monitor: the fleet as DESIGN.md's topics, seen by another ROS 2 process, and recorded as MCAP.

The feature test runs the SIL (real runtime processes over each wire) with ``coophaul monitor`` as a process of
its own on a link of its own, and a listener node in a third process (:mod:`tests.runtime.ros_listener`, as
RViz or Foxglove would be); it checks what the listener heard against the world's ground truth and the MCAP
file against what the monitor published. The others drive the monitor's node from a real python-can bus in
this process: a truck that falls silent turns STALE.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

if sys.version_info[:2] != (3, 11):  # on 3.11 a missing rclpy is a failure: the set-up installs it there
    pytest.skip("the ROS 2 wheels (ros-jazzy-*) are for CPython 3.11 only", allow_module_level=True)

import rclpy
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.signals import SignalHandlerOptions

from firmware_sim.sil import Sil, SilConfig
from onboard.contract.actions import action_names
from onboard.contract.messages import TruckState, stale_after_s
from onboard.contract.site import load_site
from onboard.links.base import Role
from onboard.links.can_link import CanLink
from tools.monitor import ros_convert as rc
from tools.monitor.mcap_record import McapRecorder, msg_definition
from tools.monitor.node import FleetMonitor

from .conftest import REPO, run_python

LISTENER = Path(__file__).with_name("ros_listener.py")


def _say(msg: str) -> None:
    print(f"sil: {msg}", file=sys.stderr, flush=True)


def _recorded(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    with path.open("rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append(msg)
    return out


@pytest.mark.parametrize("link", ["can", "mavlink"])
def test_the_monitor_shows_the_fleet_to_another_ros_node_and_records_it(greedy_bundle: tuple[Path, Path, Path],
                                                                         link: str, tmp_path: Path,
                                                                         ros_domain: int) -> None:
    bundle, _, pub = greedy_bundle
    site = load_site("default")
    ready = tmp_path / "listening"
    with (tmp_path / "listener.err").open("w") as err_file:
        listener = subprocess.Popen([sys.executable, str(LISTENER), str(site.n_trucks), str(ready)],
                                    stdout=subprocess.PIPE, stderr=err_file, text=True, cwd=REPO, env=dict(os.environ))
    try:
        deadline = time.monotonic() + 30.0
        while not ready.exists() and listener.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert ready.exists(), (tmp_path / "listener.err").read_text()
        mcap = tmp_path / "fleet.mcap"
        config = SilConfig(bundle, link=link, pub=pub, timeout_s=150.0, speedup=6.0, workdir=tmp_path / "sil",
                           ros_monitor=True, ros_record=mcap)
        with Sil(config, _say) as sil:
            result = sil.run()
            final = {t["truck"]: t for t in (sil.world_final or sil.world_status).get("trucks", [])}
        time.sleep(1.0)  # the last messages in flight
    finally:
        listener.send_signal(signal.SIGTERM)
        out, _ = listener.communicate(timeout=30)
    err = (tmp_path / "listener.err").read_text()
    heard = json.loads(out.strip().splitlines()[-1])
    _say(f"{link}: finished {result['finished']}, monitor {result['ros_monitor']}, listener "
         f"{ {k: heard[k] for k in ('diagnostics', 'markers', 'levels')} }")
    assert result["finished"]
    mon = result["ros_monitor"]
    assert mon is not None and mon["trucks_heard"] == [0, 1], err
    names = set(action_names(site))
    for t in range(site.n_trucks):
        assert mon["published"][f"/truck_{t}/odom"] >= 100  # about 10 states a second for half a minute
        odom = heard["odom"][str(t)]
        assert odom["n"] >= 50 and odom["frame"] == "map" and odom["child"] == f"truck_{t}/base_link"
        # where the other process last saw the truck is where the world left it (both stand at the end)
        assert math.hypot(odom["x"] - final[t]["x_m"], odom["y"] - final[t]["y_m"]) < 0.3, (odom, final[t])
        # the transform tree: map -> truck_<t>/base_link for every state, where the odometry puts the truck
        tf = heard["tf"][f"truck_{t}/base_link"]
        assert tf["parent"] == "map" and tf["n"] >= 50 and tf["z"] == 0.0
        assert (tf["x"], tf["y"], tf["yaw"]) == pytest.approx((odom["x"], odom["y"], odom["yaw"]), abs=1e-6)
        assert mon["published"]["/tf"] == sum(mon["published"][f"/truck_{k}/odom"] for k in range(site.n_trucks))
        acts = heard["actions"][str(t)]
        assert set(acts) <= names and len(set(acts)) >= 2
        assert heard["levels"][f"coophaul/truck_{t}"][0] == 0  # OK while the fleet ran
    xs = [n.xy[0] * site.scale_m for n in site.nodes]
    ys = [n.xy[1] * site.scale_m for n in site.nodes]
    x0, y0, x1, y1 = heard["bbox"]
    assert min(xs) - 1.0 <= x0 and x1 <= max(xs) + 1.0 and min(ys) - 1.0 <= y0 and y1 <= max(ys) + 1.0
    assert heard["diagnostics"] >= 10 and heard["markers"] >= 10
    assert {"roads", "nodes", "node_names", "trucks", "truck_names"} <= set(heard["marker_namespaces"])
    assert heard["node_names"] == sorted(n.id for n in site.nodes)
    # the file holds every message the monitor published, and each decodes with its recorded schema
    recorded = _recorded(mcap)
    assert {k: len(v) for k, v in recorded.items()} == mon["published"]
    assert mon["recorded"]["messages"] == sum(mon["published"].values())
    last = recorded["/truck_0/pose"][-1]
    assert math.hypot(last.pose.position.x - final[0]["x_m"], last.pose.position.y - final[0]["y_m"]) < 0.3
    frames = {(tr.header.frame_id, tr.child_frame_id) for m in recorded["/tf"] for tr in m.transforms}
    assert frames == {("map", f"truck_{t}/base_link") for t in range(site.n_trucks)}
    last_tf = next(tr for m in reversed(recorded["/tf"]) for tr in m.transforms
                   if tr.child_frame_id == "truck_0/base_link")
    assert (last_tf.transform.translation.x, last_tf.transform.translation.y) == (last.pose.position.x,
                                                                                  last.pose.position.y)


def _world(sil: Sil) -> list[dict[str, Any]]:
    return sil.world_status.get("trucks") or []


def test_an_estop_published_on_fleet_estop_stops_every_truck_and_its_release_lets_them_go(
        greedy_bundle: tuple[Path, Path, Path], tmp_path: Path, ros_domain: int) -> None:
    from std_msgs.msg import Bool

    bundle, _, pub = greedy_bundle
    config = SilConfig(bundle, link="can", pub=pub, timeout_s=120.0, speedup=6.0, workdir=tmp_path / "sil",
                       ros_monitor=True, ros_estop=True)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("coophaul_test_operator")
    button = node.create_publisher(Bool, "/fleet/estop", 10)
    try:
        with Sil(config, _say) as sil:
            assert sil.wait_until(lambda: sil.operating() and all(t["odometer_m"] > 1.0 for t in _world(sil)), 60.0,
                                  "trucks under way")
            assert sil.wait_until(lambda: node.count_subscribers("/fleet/estop") >= 1, 10.0, "monitor listening")
            button.publish(Bool(data=True))
            stopped = sil.wait_until(lambda: all(t["speed_mps"] == 0.0 for t in _world(sil))
                                     and all("estop" in (sil.summary(i) or {}).get("active_vetoes", [])
                                             for i in range(sil.n)), 5.0, "e-stop from ROS")
            assert stopped, _world(sil)
            odo = [t["odometer_m"] for t in _world(sil)]
            time.sleep(1.5)  # held: the monitor re-sends it at 2 Hz
            assert [t["odometer_m"] for t in _world(sil)] == pytest.approx(odo, abs=0.01)
            button.publish(Bool(data=False))
            assert sil.wait_until(lambda: any(t["odometer_m"] > o + 0.5 for t, o in zip(_world(sil), odo,
                                                                                      strict=True)), 10.0, "released")
            sil.stop()
            summary = sil.ros_summary
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    assert summary is not None and summary["estop"]["last"] is False and summary["estop"]["sent"] >= 4


def _state(truck: int, x: float, loaded: bool, action: int) -> TruckState:
    return TruckState(truck, x, 0.5, 0.3, 0.2, 0, loaded, False, 1, action)


def test_a_truck_that_falls_silent_turns_stale_and_one_never_heard_is_stale_from_the_start(tmp_path: Path) -> None:
    site = load_site("default")
    channel = f"mon-{os.getpid()}"
    truck = CanLink.open("virtual", channel, truck=0, role=Role.RUNTIME)
    ground = CanLink.open("virtual", channel, truck=None, role=Role.MONITOR)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("coophaul_monitor_test")
    recorder = McapRecorder(tmp_path / "m.mcap")
    monitor = FleetMonitor(node, ground, site, [0, 1], recorder=recorder, fleet_hz=10.0)
    stop = threading.Event()
    runner = threading.Thread(target=monitor.run, args=(stop,), daemon=True)
    try:
        runner.start()
        for k in range(10):  # 1 s of states at 10 Hz, the action changing once
            truck.send(_state(0, 1.0 + 0.05 * k, k >= 5, 1 if k < 5 else 2))
            time.sleep(0.1)
        time.sleep(stale_after_s(TruckState) + 0.5)  # then silence
    finally:
        stop.set()
        runner.join(5)
        recorder.close()
        node.destroy_node()
        rclpy.try_shutdown()
        truck.close()
        ground.close()
    rec = _recorded(tmp_path / "m.mcap")
    assert len(rec["/truck_0/odom"]) == 10 and "/truck_1/odom" not in rec
    tfs = [tr for m in rec["/tf"] for tr in m.transforms]
    assert [(tr.header.frame_id, tr.child_frame_id) for tr in tfs] == [("map", "truck_0/base_link")] * 10
    assert tfs[-1].transform.translation.x == pytest.approx(1.45, abs=0.01)
    assert 2.0 * math.atan2(tfs[-1].transform.rotation.z, tfs[-1].transform.rotation.w) == pytest.approx(0.3, abs=1e-3)
    assert [m.data for m in rec["/truck_0/action"]] == ["exit_0", "exit_1"]  # only when it changes
    assert rec["/truck_0/odom"][-1].pose.pose.position.x == pytest.approx(1.45, abs=0.01)  # CAN's resolution

    def level(msg: Any, truck: int) -> int:
        return msg.status[truck].level if isinstance(msg.status[truck].level, int) else msg.status[truck].level[0]

    diags = rec["/diagnostics"]
    levels0 = [level(d, 0) for d in diags]
    heard_at = next(i for i, v in enumerate(levels0) if v == 0)
    assert all(v == 0 for v in levels0[heard_at:heard_at + 8])  # OK while it talks
    assert levels0[-1] == 3 and "no state for" in diags[-1].status[0].message  # STALE once silent
    assert all(level(d, 1) == 3 and d.status[1].message == "never heard" for d in diags)
    colours = [next((round(m.color.r, 2), round(m.color.a, 2)) for m in arr.markers if m.ns == "trucks" and m.id == 0)
               for arr in rec["/site/markers"] if any(m.ns == "trucks" for m in arr.markers)]
    empty, loaded, stale = ((round(c[0], 2), round(c[3], 2)) for c in (rc.EMPTY_RGBA, rc.LOADED_RGBA, rc.STALE_RGBA))
    assert colours[0] == empty and loaded in colours and colours[-1] == stale  # empty, then loaded, then silent
    assert not any(m.ns == "trucks" and m.id == 1 for m in rec["/site/markers"][-1].markers)  # never heard: not drawn


def test_each_schema_lists_every_type_it_uses_once_and_a_recorded_message_reads_back_equal(tmp_path: Path) -> None:
    odom = msg_definition("nav_msgs/msg/Odometry")
    deps = [line[5:] for line in odom.splitlines() if line.startswith("MSG: ")]
    assert len(deps) == len(set(deps))
    assert {"std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
            "geometry_msgs/TwistWithCovariance", "geometry_msgs/Quaternion", "geometry_msgs/Vector3"} <= set(deps)
    assert "visualization_msgs/Marker" in msg_definition("visualization_msgs/msg/MarkerArray")
    s = _state(1, 2.5, True, 3)
    rec = McapRecorder(tmp_path / "one.mcap")
    rec.write("/truck_1/odom", rc.odometry(s, 1234.5), 1)
    rec.close()
    (back,) = _recorded(tmp_path / "one.mcap")["/truck_1/odom"]
    assert (back.pose.pose.position.x, back.pose.pose.position.y) == (2.5, 0.5)
    assert 2.0 * math.atan2(back.pose.pose.orientation.z, back.pose.pose.orientation.w) == pytest.approx(0.3)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1234, 500_000_000)
    assert back.child_frame_id == "truck_1/base_link" and back.twist.twist.linear.x == pytest.approx(0.2)


@pytest.mark.parametrize(("argv", "says"), [
    (["monitor", "--link", "mavlink"], "--key: required with --link mavlink"),
    (["monitor", "--can-interface", "slcan"], "--can-channel: required"),
    (["monitor", "--link", "can", "--can-interface", "virtual", "--record", "/etc/hostname/x.mcap"],
     "--record: '/etc/hostname' is not a directory"),
    (["monitor", "--can-interface", "virtual", "--record", "fleet.txt"], "--record: a recording is an MCAP file"),
    (["monitor", "--can-interface", "virtual", "--estop-source", "3"], "--estop-source: only with --estop"),
    (["monitor", "--can-interface", "virtual", "--key", "/x/fleet.key"], "--key: only with --link mavlink"),
    (["monitor", "--can-interface", "virtual", "--port-offset", "7"], "--port-offset: only with --link mavlink"),
    (["monitor", "--link", "mavlink", "--key", "/x/fleet.key", "--can-channel", "P"],
     "--can-channel: only with --link can"),
    (["sim", "--bundle", "{bundle}", "--link", "can", "--port-offset", "5"], "--port-offset: only with --link mavlink"),
    (["sim", "--bundle", "{bundle}", "--lockstep", "1", "--pub", "{pub}", "--link", "mavlink"],
     "--link mavlink: not with --lockstep"),
    (["sim", "--bundle", "{bundle}", "--overwrite"], "--overwrite: only with --record"),
    (["monitor", "--can-interface", "virtual", "--trucks", "3"], "--trucks: must be in 1..2"),
    (["monitor", "--can-interface", "virtual", "--fleet-hz", "0"], "--fleet-hz: must be in 0.1..50"),
    (["monitor", "--can-interface", "virtual", "--max-seconds", "nan"], "--max-seconds: must be a finite number"),
    (["monitor", "--can-interface", "virtual", "--record", "/proc/x.mcap"], "--record: cannot write '/proc/x.mcap'"),
    (["monitor", "--can-interface", "virtual", "--estop", "--estop-source", "16"], "--estop-source: must be in 0..15"),
    (["sim", "--bundle", "{bundle}", "--record", "x.mcap"], "--record: needs --ros"),
    (["sim", "--bundle", "{bundle}", "--lockstep", "1", "--pub", "{pub}", "--ros"], "--ros: not with --lockstep"),
])
def test_bad_monitor_options_are_refused_in_one_line(argv: list[str], says: str, tmp_path: Path,
                                                      greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, pub = greedy_bundle
    argv = [a.format(bundle=bundle, pub=pub) for a in argv]
    proc = run_python(["-m", "tools", *argv], cwd=tmp_path)
    assert proc.returncode == 2 and says in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and list(tmp_path.iterdir()) == []


def test_a_recording_is_never_replaced_unasked_and_its_directory_is_made(tmp_path: Path, ros_domain: int) -> None:
    """`--record` into a directory that does not exist yet makes it; an existing recording is refused, left as it
    is, unless --overwrite."""
    record = tmp_path / "runs" / "today" / "fleet.mcap"
    argv = ["-m", "tools", "monitor", "--can-interface", "virtual", "--max-seconds", "1", "--record", str(record)]
    first = run_python(argv, timeout=90)
    assert first.returncode == 0, first.stderr
    recorded = record.read_bytes()
    assert recorded.startswith(b"\x89MCAP")
    again = run_python(argv, timeout=90)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1, again.stderr
    assert "exists (pass --overwrite to replace that recording)" in again.stderr and record.read_bytes() == recorded
    replaced = run_python([*argv, "--overwrite"], timeout=90)
    assert replaced.returncode == 0, replaced.stderr
    assert record.read_bytes().startswith(b"\x89MCAP") and record.read_bytes() != recorded  # a new recording


@pytest.mark.parametrize("same_key", [False, True])
def test_a_monitor_whose_key_fails_every_frame_of_a_truck_says_so_and_its_bounded_run_fails(
        same_key: bool, tmp_path: Path, ros_domain: int) -> None:
    from onboard.links.mavlink_keys import generate_key, save_key
    from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts, free_port_offset

    fleet = generate_key()
    key = save_key(tmp_path / "monitor.key", fleet if same_key else generate_key())
    offset = free_port_offset(2)
    monitor = subprocess.Popen([sys.executable, "-m", "tools", "monitor", "--link", "mavlink", "--key", str(key),
                                "--port-offset", str(offset), "--max-seconds", "6", "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                               env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        with MavlinkLink.peer(0, [0, 1], fleet, ports=MavlinkPorts().shifted(offset)) as truck:
            while monitor.poll() is None:  # truck 0's states at 10 Hz, to the ground-station port, as it runs
                truck.send(_state(0, 1.0, False, 1))
                time.sleep(0.1)
        out, err = monitor.communicate(timeout=30)
    finally:
        if monitor.poll() is None:
            monitor.kill()
    said = [ln for ln in err.splitlines() if "signature check" in ln]
    if same_key:
        assert monitor.returncode == 0 and said == [], err
        assert json.loads(out)["trucks_heard"] == [0]
        return
    # said while it ran, then again as the one-line error it ends with
    live, verdict = said
    assert re.fullmatch(r"monitor: all \d+ frames from truck 0 failed the signature check: wrong --key\?", live), err
    assert re.fullmatch(r"coophaul monitor: error: all \d+ frames from truck 0 failed the signature check: "
                        r"wrong --key\?", verdict), err
    assert monitor.returncode == 2 and json.loads(out)["trucks_heard"] == [], err


def _bound(pid: int) -> list[tuple[str, str]]:
    """(protocol, local address) of every IPv4/IPv6 socket process ``pid`` holds."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = []
    for proto in ("udp", "tcp", "udp6", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                hexaddr = fields[1].split(":")[0]
                addr = (socket.inet_ntop(socket.AF_INET, bytes.fromhex(hexaddr)[::-1]) if len(hexaddr) == 8
                        else hexaddr)
                out.append((proto, addr))
    return out


@pytest.mark.parametrize("user_env", [{}, {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"},
                                      {"ROS_LOCALHOST_ONLY": "1"}], ids=["unset", "LOCALHOST", "LOCALHOST_ONLY"])
def test_the_monitor_runs_for_its_max_seconds_on_a_bus_with_nobody_and_binds_only_loopback(
        tmp_path: Path, user_env: dict[str, str]) -> None:
    """From a user's shell: nothing set, or the discovery range the project's machines ask for (LOCALHOST, which on
    its own leaves a socket on 0.0.0.0 and one on the host's address), or its deprecated form."""
    env = {k: v for k, v in os.environ.items() if k not in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY",
                                                            "FASTRTPS_DEFAULT_PROFILES_FILE")}
    env |= {"PYTHONPATH": str(REPO), **user_env}
    monitor = subprocess.Popen([sys.executable, "-m", "tools", "monitor", "--can-interface", "virtual",
                                "--max-seconds", "4", "--json", "--record", str(tmp_path / "empty.mcap")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    deadline = time.monotonic() + 30.0  # rclpy up, its participant's sockets open (however long its start takes)
    while not _bound(monitor.pid) and monitor.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)  # and any the participant opens after its first
    bound = _bound(monitor.pid) if monitor.poll() is None else []
    out, err = monitor.communicate(timeout=30)
    assert monitor.returncode == 0, err
    # DDS's sockets all on 127.0.0.1: rmw_fastrtps's own LOCALHOST mode also binds 0.0.0.0 and the host's address
    assert bound and all(addr == "127.0.0.1" for _, addr in bound), bound
    assert "127.0.0.1 only" in err
    summary = json.loads(out)
    assert summary["trucks_heard"] == [] and summary["published"]["/diagnostics"] >= 2
    rec = _recorded(tmp_path / "empty.mcap")
    assert all(s.message == "never heard" for s in rec["/diagnostics"][-1].status)
