"""The runtime's options: one dataclass, and the command-line arguments that fill it.

Both fronts use :func:`add_arguments` / :func:`config_from_args`: ``coophaul onboard`` and
``python -m onboard.runtime`` (which a truck runs without the tools package installed).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

# under --root, where `coophaul flash` puts them: the bundles' public key, the fleet's MAVLink signing key
from onboard.bundle import FLEET_KEY_NAME, PUB_NAME
from onboard.control.drive_profile import check_speedup
from onboard.errors import CoophaulError
from onboard.runtime.realtime import DEFAULT_RT_PRIORITY, check_priority

LINK_NAMES = ("can", "mavlink")
DONE_LINGER_S = 2.0
"""With ``--until-done``: how long a truck that knows the task is done goes on broadcasting (braked) before it
stops: 20 of its state periods, so that a peer that lost a few of them still hears the last count."""


@dataclass(frozen=True)
class RuntimeConfig:
    """Everything one truck's runtime needs to start."""

    root: Path
    """The truck's bundle root: ``root/current`` is the installed bundle (see :mod:`onboard.bundle`)."""
    truck: int
    """This truck's id on the site."""
    site: str = "default"
    """Shipped site name or YAML path; its sha256 must match the bundle's."""
    link: str = "can"
    """``can`` (one bus to the firmware and the peers) or ``mavlink`` (signed UDP, DESIGN.md port plan)."""
    can_interface: str = "slcan"
    """python-can interface: ``slcan`` (a serial adapter or a slcan hub port), ``socketcan``, ``virtual``."""
    can_channel: str | None = None
    """The CAN channel: a serial device / pty path for slcan, ``can0`` for socketcan."""
    key: Path | None = None
    """MAVLink signing key (32 raw bytes or 64 hex digits); default ``root/fleet.key``."""
    pub: Path | None = None
    """Ed25519 public key that bundles must verify with; default ``root/signing.pub``."""
    port_offset: int = 0
    """Shift of every MAVLink UDP port (tests run several fleets side by side)."""
    speedup: float = 1.0
    """Drive profile speed-up (see :mod:`onboard.control.drive_profile`); must match the firmware's world."""
    control_hz: float = 50.0
    """Control loop rate."""
    spin_ms: float = 2.0
    """The last part of each control period spent polling the clock instead of asleep
    (:func:`onboard.runtime.pacing.sleep_until`), so that ticks wake on time; 0 sleeps only."""
    rt_priority: int = DEFAULT_RT_PRIORITY
    """``SCHED_FIFO`` priority of the loop's thread (:mod:`onboard.runtime.realtime`); 0: the normal scheduler."""
    solo: bool = False
    """Expect no peers (bring-up of one truck on a multi-truck site): no peer_stale veto for absent peers."""
    summary: Path | None = None
    """Write a JSON summary here every second and at exit (decisions, vetoes, timing, memory)."""
    max_seconds: float | None = None
    """Stop after this long (bench runs); None runs until SIGINT/SIGTERM."""
    verbose: bool = False
    """Log every decision on stderr, not only vetoes and service events."""
    exit_with_parent: bool = False
    """Stop (brake, disarm) when the process that started this one goes away (the SIL's children)."""
    until_done: bool = False
    """Stop (brake, disarm, last summary, exit 0) once the task is done by the truck's own and its peers' counts,
    :data:`DONE_LINGER_S` later, so that every peer hears the truck's last count before it goes quiet."""

    @property
    def pub_path(self) -> Path:
        return self.pub if self.pub is not None else self.root / PUB_NAME

    @property
    def key_path(self) -> Path:
        return self.key if self.key is not None else self.root / FLEET_KEY_NAME


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", type=Path, required=True, metavar="DIR",
                   help="the truck's bundle root; DIR/current is the installed bundle (coophaul flash puts it there)")
    p.add_argument("--truck", type=int, required=True, metavar="ID", help="this truck's id on the site")
    p.add_argument("--site", default="default", metavar="SITE",
                   help="shipped site name or YAML path (default: default); must be the bundle's site")
    p.add_argument("--link", choices=LINK_NAMES, default="can",
                   help="can: one CAN bus to the firmware and the peers; mavlink: signed MAVLink 2 over UDP on "
                   "127.0.0.1 (firmware 14600+id, peers 14700+id, ground station 14550)")
    p.add_argument("--can-interface", default="slcan", metavar="NAME",
                   help="python-can interface (slcan, socketcan, virtual; default slcan)")
    p.add_argument("--can-channel", metavar="CHANNEL",
                   help="CAN channel: serial device or slcan hub pty for slcan, can0 for socketcan")
    p.add_argument("--key", type=Path, metavar="KEYFILE",
                   help=f"MAVLink signing key shared by the fleet (default ROOT/{FLEET_KEY_NAME})")
    p.add_argument("--pub", type=Path, metavar="PUBKEY",
                   help=f"Ed25519 public key bundles must verify with (default ROOT/{PUB_NAME})")
    p.add_argument("--port-offset", type=int, default=0, metavar="N", help="shift every MAVLink port by N (tests)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="drive K times faster than the nominal RC truck (same paths; default 1: the RC truck's own "
                   "speed, 2 s a decision step on the default site; coophaul sim uses 6); must match the firmware")
    p.add_argument("--control-hz", type=float, default=50.0, metavar="HZ", help="control loop rate (default 50)")
    p.add_argument("--spin-ms", type=float, default=2.0, metavar="MS",
                   help="the end of each control period spent awake, reading the links (so the tick finds little "
                   "left to decode) and polling the clock, so that ticks wake on time (default 2, a tenth of a core "
                   "at 50 Hz; 0 sleeps only)")
    p.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="N",
                   help=f"run the loop's thread at SCHED_FIFO priority N (1-99; default {DEFAULT_RT_PRIORITY}; 0: the "
                   "normal scheduler), so that no task that wakes up takes the CPU from a tick; it needs root, "
                   "CAP_SYS_NICE or an rtprio limit (LimitRTPRIO= in a systemd unit), and where none is given the "
                   "runtime says so in one line and runs at the normal scheduler")
    p.add_argument("--solo", action="store_true", help="expect no peers (bring-up of a single truck)")
    p.add_argument("--summary", type=Path, metavar="FILE",
                   help="write a JSON summary (decisions, vetoes, loop jitter, memory) every second and at exit")
    p.add_argument("--max-seconds", type=float, metavar="S", help="stop after S seconds (default: run until signalled)")
    p.add_argument("--until-done", action="store_true",
                   help="stop once the task is done (no load left by this truck's and its peers' counts): "
                   f"broadcast {DONE_LINGER_S:g} s more so the peers hear the last count, then brake, disarm and "
                   "exit 0")
    p.add_argument("--verbose", action="store_true", help="log every decision, not only vetoes and service events")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop (brake and disarm) when the starting process exits (used by coophaul sim)")


def check_out_file(path: Path, option: str) -> Path:
    """``path`` if a file can be written there (not a directory, its directory exists), else a one-line error."""
    if path.is_dir():
        raise CoophaulError(f"{option}: is a directory, got {str(path)!r}")
    if not path.absolute().parent.is_dir():
        raise CoophaulError(f"{option}: no such directory {str(path.parent)!r}, got {str(path)!r}")
    return path


def check_port_offset(offset: int, option: str = "--port-offset") -> int:
    """``offset`` if it keeps every MAVLink port of the plan (any truck id) in 1..65535, else a one-line error."""
    # the port plan is only imported where it is used (it loads the MAVLink dialect)
    from onboard.links.mavlink_link import MavlinkPorts
    from onboard.links.mavlink_mapping import MAX_TRUCK

    plan = MavlinkPorts()
    lo = 1 - min(plan.gcs, plan.firmware(0), plan.peer(0))
    hi = 65535 - max(plan.gcs, plan.firmware(MAX_TRUCK), plan.peer(MAX_TRUCK))
    if not lo <= offset <= hi:
        raise CoophaulError(f"{option}: must be in {lo}..{hi} (every MAVLink port in 1..65535), got {offset}")
    return offset


def check_within_period(flag: str, ms: float, control_hz: float) -> float:
    """A duration in ms from 0 to one control period, else a one-line error naming ``flag``."""
    period_ms = 1e3 / control_hz
    if not 0.0 <= ms <= period_ms:
        raise CoophaulError(f"{flag}: must be in 0..{period_ms:g} (one control period), got {ms}")
    return ms


def check_max_seconds(value: float | None) -> float | None:
    """``--max-seconds``: None (run until signalled) or a finite number > 0, else a one-line error."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise CoophaulError(f"--max-seconds: must be a finite number > 0, got {value}")
    return value


def check_link_options(args: argparse.Namespace) -> None:
    """The link options of :func:`add_arguments` (and the monitor's): a channel where the CAN interface needs
    one, a MAVLink port offset that keeps every port valid, and no option of the other link (it would be
    ignored)."""
    if args.link == "can":
        if args.can_interface != "virtual" and not args.can_channel:
            raise CoophaulError(f"--can-channel: required with --can-interface {args.can_interface}")
        for given, name in ((args.key is not None, "--key"), (args.port_offset != 0, "--port-offset")):
            if given:
                raise CoophaulError(f"{name}: only with --link mavlink, not can (it would be ignored)")
    if args.link == "mavlink":
        if args.can_channel is not None:
            raise CoophaulError("--can-channel: only with --link can, not mavlink (it would be ignored)")
        check_port_offset(args.port_offset)


def config_from_args(args: argparse.Namespace) -> RuntimeConfig:
    if args.truck < 0:
        raise CoophaulError(f"--truck: must be >= 0, got {args.truck}")
    if not 1.0 <= args.control_hz <= 1000.0:
        raise CoophaulError(f"--control-hz: must be in 1..1000, got {args.control_hz}")
    check_within_period("--spin-ms", args.spin_ms, args.control_hz)
    check_speedup(args.speedup)
    check_priority(args.rt_priority)
    check_link_options(args)
    check_max_seconds(args.max_seconds)
    if args.summary is not None:
        check_out_file(args.summary, "--summary")
    return RuntimeConfig(
        root=args.root,
        truck=args.truck,
        site=args.site,
        link=args.link,
        can_interface=args.can_interface,
        can_channel=args.can_channel,
        key=args.key,
        pub=args.pub,
        port_offset=args.port_offset,
        speedup=args.speedup,
        control_hz=args.control_hz,
        spin_ms=args.spin_ms,
        rt_priority=args.rt_priority,
        solo=args.solo,
        summary=args.summary,
        max_seconds=args.max_seconds,
        verbose=args.verbose,
        exit_with_parent=args.exit_with_parent,
        until_done=args.until_done,
    )
