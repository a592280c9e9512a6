"""``coophaul monitor [--link can|mavlink] [--record FILE.mcap]``: the fleet in ROS 2 (see :mod:`tools.monitor`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from onboard.contract.messages import MONITOR_ESTOP_SOURCE
from onboard.errors import CoophaulError
from onboard.runtime.config import LINK_NAMES, check_link_options, check_max_seconds
from tools.cli import COMMANDS, check_dir_path

ROS_MISSING = ("the ROS 2 monitor needs rclpy and the message packages, tf2_msgs among them: bash tools/setup.sh "
               "installs them (ROS 2 Jazzy wheels, Python 3.11; tf2_msgs is built, which needs cmake and a C++ "
               "compiler)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "monitor",
        help=COMMANDS["monitor"],
        description="A ground station on its own link that hears every truck's broadcast state and publishes "
        "it to ROS 2: /truck_<id>/odom (nav_msgs/Odometry), /truck_<id>/pose (geometry_msgs/PoseStamped), "
        "/truck_<id>/action (std_msgs/String, when it changes), /site/markers (visualization_msgs/MarkerArray), "
        "/diagnostics (diagnostic_msgs/DiagnosticArray) and /tf (tf2_msgs/TFMessage: map -> truck_<id>/base_link for "
        "every state, so RViz's fixed frame map and its TF display work, and Foxglove can follow a truck). It sends "
        "nothing to the trucks, unless --estop lets /fleet/estop stop them. ROS 2 stays on 127.0.0.1 (a Fast DDS "
        "profile, tools/monitor/fastdds_loopback.xml; nodes started with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST "
        "find it) unless the environment chose its own profile or another discovery range than LOCALHOST. Runs "
        "until SIGINT/SIGTERM or --max-seconds; prints a summary.",
    )
    p.add_argument("--link", choices=LINK_NAMES, default="can",
                   help="can: one more node on the trucks' CAN bus; mavlink: the ground-station port "
                   "127.0.0.1:14550, signed (default can)")
    p.add_argument("--site", default="default", metavar="SITE", help="site name or YAML path (default: default)")
    p.add_argument("--trucks", type=int, metavar="N", help="trucks 0..N-1 to expect (default: the site's)")
    p.add_argument("--can-interface", default="slcan", metavar="NAME",
                   help="python-can interface (slcan, socketcan, virtual; default slcan)")
    p.add_argument("--can-channel", metavar="CHANNEL",
                   help="CAN channel: serial device or slcan hub pty for slcan, can0 for socketcan")
    p.add_argument("--key", type=Path, metavar="KEYFILE",
                   help="the fleet's MAVLink signing key (required with --link mavlink); should every frame of a "
                   "truck fail the signature check, the monitor says so after 1 s and ends non-zero")
    p.add_argument("--port-offset", type=int, default=0, metavar="N", help="shift every MAVLink port by N")
    p.add_argument("--record", type=Path, metavar="FILE.mcap",
                   help="also write every published message into this MCAP file (Foxglove, mcap tools); a missing "
                   "directory is made, an existing file refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="with --record: replace an existing recording")
    p.add_argument("--fleet-hz", type=float, default=2.0, metavar="HZ",
                   help="rate of /site/markers and /diagnostics (default 2)")
    p.add_argument("--max-seconds", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    p.add_argument("--estop", action="store_true",
                   help="also listen on /fleet/estop (std_msgs/Bool): true engages the e-stop on every truck, false "
                   "releases this monitor's e-stop (the only message it then sends the trucks)")
    p.add_argument("--estop-source", type=int, default=MONITOR_ESTOP_SOURCE, metavar="ID",
                   help=f"the e-stop source id this monitor latches and releases (0..15, default "
                   f"{MONITOR_ESTOP_SOURCE}; 15 is the operator console's): a release clears only its own")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the starting process exits (used by coophaul sim --ros)")
    p.set_defaults(func=cmd_monitor)


def check_record(path: Path | None, overwrite: bool, option: str = "--record") -> Path | None:
    """``path`` if a recording may be written there: an ``.mcap`` name, not a directory, an existing file only
    with ``overwrite``, under a directory that exists or can be made (the recorder makes it); else a one-line
    error. None passes (no recording)."""
    if path is None:
        return None
    if path.suffix != ".mcap":
        raise CoophaulError(f"{option}: a recording is an MCAP file, give a name ending in .mcap, got {str(path)!r}")
    if path.is_dir():
        raise CoophaulError(f"{option}: is a directory, got {str(path)!r}")
    if os.path.lexists(path):
        if not path.is_file():
            raise CoophaulError(f"{option}: {str(path)!r} exists and is not a regular file")
        if not overwrite:
            raise CoophaulError(f"{option}: {str(path)!r} exists (pass --overwrite to replace that recording)")
    else:
        check_dir_path(path, option)  # the first part of it that exists must be a directory
    return path


def _check(args: argparse.Namespace) -> tuple[Any, list[int]]:
    """Every option, before anything is opened; returns the site and the trucks."""
    from onboard.contract.site import load_site

    check_max_seconds(args.max_seconds)
    if not (math.isfinite(args.fleet_hz) and 0.1 <= args.fleet_hz <= 50.0):
        raise CoophaulError(f"--fleet-hz: must be in 0.1..50, got {args.fleet_hz}")
    if args.estop_source != MONITOR_ESTOP_SOURCE and not args.estop:
        raise CoophaulError("--estop-source: only with --estop (without it the monitor sends nothing)")
    if not 0 <= args.estop_source <= 15:
        raise CoophaulError(f"--estop-source: must be in 0..15 (a CAN e-stop carries 4 bits), got {args.estop_source}")
    if args.link == "mavlink" and args.key is None:
        raise CoophaulError("--key: required with --link mavlink (the fleet's signing key)")
    check_link_options(args)
    check_record(args.record, args.overwrite)
    site = load_site(args.site)
    n = site.n_trucks if args.trucks is None else args.trucks
    if not 1 <= n <= site.n_trucks:
        raise CoophaulError(f"--trucks: must be in 1..{site.n_trucks} (site {site.name!r}), got {n}")
    return site, list(range(n))


def _open_link(args: argparse.Namespace, trucks: list[int]) -> Any:
    from onboard.links.base import Role

    if args.link == "can":
        from onboard.contract.messages import TruckState
        from onboard.links.can_link import CanLink
        from onboard.links.can_schema import load_schema

        # the trucks' states only: the bus's commands, odometry and fixes (about 4 in 5 frames) are not decoded
        return CanLink.open(args.can_interface, args.can_channel or "coophaul", truck=None, role=Role.MONITOR,
                            can_filters=load_schema().filters_for(TruckState))
    from onboard.links.mavlink_keys import load_key
    from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts

    return MavlinkLink.monitor(load_key(args.key), peers=trucks, ports=MavlinkPorts().shifted(args.port_offset))


def cmd_monitor(args: argparse.Namespace) -> int:
    site, trucks = _check(args)
    try:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        from onboard.links.signature_watch import SignatureWatch
        from tools.monitor.mcap_record import McapRecorder
        from tools.monitor.node import FleetMonitor
    except ImportError:
        raise CoophaulError(ROS_MISSING) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with contextlib.ExitStack() as held:  # whatever was opened is closed, in reverse, however it ends
        link = _open_link(args, trucks)
        held.callback(link.close)
        signatures = SignatureWatch.of([link], say=lambda line: print(f"monitor: {line}", file=sys.stderr, flush=True))
        held.callback(signatures.stop)
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        held.callback(rclpy.try_shutdown)
        node = rclpy.create_node("coophaul_monitor")
        held.callback(node.destroy_node)
        recorder = McapRecorder(args.record) if args.record is not None else None
        if recorder is not None:
            held.callback(recorder.close)
        last, parent = [0.0], os.getppid()

        def progress(m: FleetMonitor) -> None:
            if args.exit_with_parent and os.getppid() != parent:
                stop.set()
            now = m.clock()
            if now - last[0] >= 5.0:
                last[0] = now
                print(f"monitor: heard trucks {sorted(m.states)} of {trucks}, {sum(m.published.values())} messages "
                      "published", file=sys.stderr, flush=True)

        profile = os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")
        where = ("127.0.0.1 only (Fast DDS profile " + profile + ")" if profile else
                 "discovery " + os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "SYSTEM_DEFAULT"))
        print(f"monitor: {args.link} link open, publishing to ROS 2 (node coophaul_monitor, {where})"
              + (f", recording {args.record}" if recorder else ""), file=sys.stderr, flush=True)
        monitor = FleetMonitor(node, link, site, trucks, recorder=recorder, fleet_hz=args.fleet_hz,
                               estop=args.estop, estop_source=args.estop_source)
        monitor.run(stop, args.max_seconds, progress)
    summary = monitor.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"monitor: heard trucks {summary['trucks_heard']}; published "
              + ", ".join(f"{topic} {count}" for topic, count in summary["published"].items())
              + (f"; recorded {recorder.messages} messages in {recorder.path}" if recorder else ""))
    if monitor.link_error is not None:  # the bus or socket went away under it: not a normal end
        raise CoophaulError(f"the {args.link} link failed: {monitor.link_error}")
    verdict = signatures.verdict()
    if verdict is not None:  # it heard the fleet, and could trust none of it
        raise CoophaulError(verdict)
    return 0
