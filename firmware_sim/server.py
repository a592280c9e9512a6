"""The world process: every truck's firmware link served from one real-time loop, ``python -m firmware_sim``.

The world runs on the monotonic clock at ``physics_hz``; each truck's firmware drains its own
link (CAN role FIRMWARE on its own slcan hub port, or ``MavlinkLink.firmware`` on 14600+id),
applies what it was told, and reports FirmwareStatus and PositionFix at their RATES, staggered
across trucks. Over MAVLink each firmware port also answers a ground station as a Rover would
(:mod:`firmware_sim.gcs`: position telemetry, a COMMAND_ACK for every command). Runtimes follow
the same clock (CLOCK_MONOTONIC is shared by every process on the machine), so no time sync is
needed; the speed-up of :mod:`onboard.control.drive_profile` is what makes a test task short.

It prints JSON lines on stdout: ``{"event": "ready", ...}`` once its links are open, a
``"status"`` line every ``--status-every`` seconds (5, or 0.5 with ``--verbose``: ground truth
per truck, loads delivered, collisions, closest approach) and a ``"final"`` line (with events and
link statistics) when it stops on SIGINT/SIGTERM, after ``--max-seconds``, or — with
``--until-done`` — once the target loads are delivered (its ``"stopped"`` field says which). The
exit code is 1 only where a run asked to go until done stopped at ``--max-seconds`` first (see
:data:`EXIT_CODES`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from firmware_sim.firmware import FirmwareConfig, TruckFirmware
from firmware_sim.world import World, floor_mm
from onboard.contract.arrival import in_send_order
from onboard.contract.messages import FirmwareStatus, PositionFix, period_s
from onboard.contract.site import load_site
from onboard.control.drive_profile import DriveProfile
from onboard.errors import CoophaulError
from onboard.links.base import Link, Role
from onboard.runtime.config import check_max_seconds, check_port_offset

RECV_BUDGET = 200
MAX_CATCH_UP_S = 0.5  # the longest gap one iteration simulates (a longer stall of the world loses time)
# the loop sends at most one FirmwareStatus per truck a tick: slower than its rate, the reports fall behind
PHYSICS_HZ_MIN, PHYSICS_HZ_MAX = 1.0 / period_s(FirmwareStatus), 1000.0
STATUS_EVERY_MIN_S = 0.1  # the shortest gap between status lines
STATUS_EVERY_S, STATUS_EVERY_VERBOSE_S = 5.0, 0.5
EXIT_CODES = (
    "Exit codes: 0, stopped on SIGINT/SIGTERM, when the starting process exited (--exit-with-parent), at "
    "--max-seconds without --until-done, or with --until-done once the target loads are delivered; 1, with "
    "--until-done, stopped at --max-seconds before the target loads were delivered (the final line says "
    '"finished": false); 2, a bad option or site (one line on stderr, nothing served).'
)


def open_firmware_links(link: str, n: int, *, can_interface: str = "slcan", can_channels: Sequence[str] = (),
                        key_file: Path | None = None, port_offset: int = 0) -> list[Link]:
    """One firmware link per truck."""
    links: list[Link] = []
    try:
        if link == "can":
            from onboard.links.can_link import CanLink

            if (can_interface != "virtual" or can_channels) and len(can_channels) != n:
                raise CoophaulError(f"--can-channels: need one channel per truck ({n}), got {len(can_channels)}")
            for i in range(n):
                channel = can_channels[i] if can_channels else "coophaul"
                links.append(CanLink.open(can_interface, channel, truck=i, role=Role.FIRMWARE))
        elif link == "mavlink":
            from onboard.links.mavlink_keys import load_key
            from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts

            if key_file is None:
                raise CoophaulError("--key: the MAVLink signing key file is required with --link mavlink")
            key = load_key(key_file)
            ports = MavlinkPorts().shifted(port_offset)
            for i in range(n):
                links.append(MavlinkLink.firmware(i, key, ports=ports))
        else:
            raise CoophaulError(f"--link: must be can or mavlink, got {link!r}")
    except BaseException:
        for lk in links:
            lk.close()
        raise
    return links


def _ground_station_ports(links: list[Link], world: World) -> list[Any]:
    """A ground-station face (:class:`firmware_sim.gcs.GroundStationPort`) for each MAVLink firmware link."""
    mavlink_link = sys.modules.get("onboard.links.mavlink_link")  # not loaded: no MAVLink link (a CAN run)
    if mavlink_link is None or not any(isinstance(lk, mavlink_link.MavlinkLink) for lk in links):
        return []
    from firmware_sim.gcs import GroundStationPort

    t = time.monotonic()
    return [GroundStationPort(lk, i, world.site.origin, phase=t + 0.1 * i / len(links))
            for i, lk in enumerate(links) if isinstance(lk, mavlink_link.MavlinkLink)]


class WorldServer:
    """The loop: firmware links in, world physics, reports out, JSON lines to ``out``."""

    def __init__(self, world: World, firmware: list[TruckFirmware], links: list[Link], *,
                 physics_hz: float = 100.0, status_every_s: float = STATUS_EVERY_S, out: TextIO = sys.stdout) -> None:
        self.world, self.firmware, self.links = world, firmware, links
        self.gcs = _ground_station_ports(links, world)
        self.period = 1.0 / physics_hz
        self.status_every = status_every_s
        self.out = out
        self.send_errors = 0
        self.late_ticks = 0
        self.backdated = 0  # commands applied at an earlier time than their drain's (a backlog replayed)
        self._stop = False
        self._t0 = time.monotonic()

    def request_stop(self, *_: object) -> None:
        self._stop = True

    def emit(self, event: str, **fields: Any) -> None:
        line = {"event": event, "t": round(time.monotonic() - self._t0, 3), "wall_time": round(time.time(), 3),
                **fields}
        with contextlib.suppress(BrokenPipeError):
            self.out.write(json.dumps(line) + "\n")
            self.out.flush()

    def status_fields(self) -> dict[str, Any]:
        w = self.world
        return {"delivered": w.delivered, "target_loads": w.target_loads, "finished": w.finished,
                "collisions": w.collisions, "closest": w.closest,
                "min_distance_m": None if w.min_distance_m == float("inf") else floor_mm(w.min_distance_m),
                "trucks": [{**s, **fw.stats()} for s, fw in zip(w.snapshot(), self.firmware, strict=True)]}

    def serve(self, max_seconds: float | None = None, until_done: bool = False, exit_with_parent: bool = False) -> str:
        """Run the loop; returns why it stopped: ``signal``, ``max_seconds``, ``parent_exited`` or ``done``."""
        n = len(self.firmware)
        st_period, fix_period = period_s(FirmwareStatus), period_s(PositionFix)
        t = time.monotonic()
        # staggered, so the trucks' reports do not all hit the bus in one burst
        next_status = [t + st_period * i / n for i in range(n)]
        next_fix = [t + fix_period * i / n for i in range(n)]
        next_report = t
        reported_finished = False
        last = t
        next_tick = t
        parent = os.getppid()
        self.emit("ready", trucks=n, site=self.world.site.name, step_s=round(self.world.profile.step_s, 4),
                  pid=os.getpid())
        while not self._stop:
            now = time.monotonic()
            if max_seconds is not None and now - self._t0 >= max_seconds:
                return "max_seconds"
            self._advance(last, now)
            last = now
            for i, (fw, link) in enumerate(zip(self.firmware, self.links, strict=True)):
                truth = self.world.trucks[i].state
                if now >= next_status[i]:
                    next_status[i] = max(next_status[i] + st_period, now)
                    self._send(link, fw.status(truth))
                if now >= next_fix[i]:
                    next_fix[i] = max(next_fix[i] + fix_period, now)
                    fix = fw.fix(truth)
                    if fix is not None:
                        self._send(link, fix)
            for port in self.gcs:
                port.poll(now, self.world.trucks[port.truck].state)
            if now >= next_report or (self.world.finished and not reported_finished):
                reported_finished = self.world.finished  # the moment of finishing gets its own line
                next_report = now + self.status_every
                self.emit("status", **self.status_fields())
                if exit_with_parent and os.getppid() != parent:
                    return "parent_exited"
            if until_done and self.world.finished:
                return "done"
            next_tick += self.period
            wait = next_tick - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                self.late_ticks += 1
                if wait < -self.period:
                    next_tick = time.monotonic()
        return "signal"

    def _advance(self, last: float, now: float) -> None:
        """Drain every firmware link and advance the world from ``last`` to ``now``.

        What a link delivers in one drain is applied at the times it was sent (:mod:`onboard.contract.arrival`):
        in the steady state that is ``now`` for everything, and the world steps once under the new
        commands; after a stall of this process the backlog of commands is replayed in order, the world
        stepping between them, instead of the last command standing for the whole gap."""
        batches = [link.recv_queued(RECV_BUDGET) for link in self.links]
        start = max(last, now - MAX_CATCH_UP_S)  # a longer gap is not simulated: the world stood too
        t = start
        for sent, k, msg in in_send_order(batches, now, last):
            when = max(sent, start)
            if when > t and when < now:
                self.world.step([f.applied(t) for f in self.firmware], when - t)
                t = when
            self.firmware[k].on_message(msg, when)
            if when < now:
                self.backdated += 1
        if now > t:
            self.world.step([f.applied(now) for f in self.firmware], now - t)

    def _send(self, link: Link, msg: Any) -> None:
        try:
            link.send(msg)
        except CoophaulError:
            self.send_errors += 1

    def final(self, stopped: str = "error") -> None:
        self.emit("final", stopped=stopped, **self.status_fields(), events=[e.as_dict() for e in self.world.events],
                  send_errors=self.send_errors, late_ticks=self.late_ticks, backdated=self.backdated,
                  gcs={str(p.truck): {"acks": p.acks, "positions": p.positions} for p in self.gcs},
                  link_stats={str(i): lk.stats.as_dict() for i, lk in enumerate(self.links)})


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m firmware_sim",
        description="The simulated site and every truck's firmware in one real-time process: kinematic bicycles "
        "on the site map, the excavator and the fill area on ground truth, and per truck a firmware that arms "
        "on command, brakes on a 0.2 s watchdog or an e-stop, and reports odometry and noisy position fixes. "
        "Prints JSON lines (ready, status, final) on stdout.",
        epilog=EXIT_CODES,
    )
    p.add_argument("--site", default="default", help="shipped site name or YAML path (default: default)")
    p.add_argument("--trucks", type=int, help="how many trucks (default: all the site's)")
    p.add_argument("--link", choices=("can", "mavlink"), default="can", help="firmware link (default can)")
    p.add_argument("--can-interface", default="slcan", help="python-can interface (default slcan)")
    p.add_argument("--can-channels", default="", metavar="A,B,...",
                   help="one CAN channel per truck's firmware, comma-separated (slcan hub ports)")
    p.add_argument("--key", type=Path, metavar="KEYFILE", help="MAVLink signing key (required with mavlink)")
    p.add_argument("--port-offset", type=int, default=0, metavar="N", help="shift every MAVLink port by N")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="drive profile speed-up, as given to the runtimes (default 1)")
    p.add_argument("--physics-hz", type=float, default=100.0, metavar="HZ",
                   help=f"world loop rate, {PHYSICS_HZ_MIN:g}..{PHYSICS_HZ_MAX:g} (default 100)")
    p.add_argument("--status-every", type=float, metavar="S",
                   help=f"seconds between status lines, at least {STATUS_EVERY_MIN_S:g} (default "
                   f"{STATUS_EVERY_S:g}, or {STATUS_EVERY_VERBOSE_S:g} with --verbose)")
    p.add_argument("--verbose", action="store_true",
                   help=f"a status line every {STATUS_EVERY_VERBOSE_S:g} s (unless --status-every says otherwise)")
    p.add_argument("--fix-dropout", type=float, default=0.0, metavar="P", help="chance a position fix is lost")
    p.add_argument("--outliers", type=float, default=FirmwareConfig.outlier_probability, metavar="P",
                   help="chance a position fix is an outlier of 1-2 map units")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--max-seconds", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    p.add_argument("--until-done", action="store_true",
                   help="stop once the target loads are delivered (exit 1 if --max-seconds comes first)")
    p.add_argument("--exit-with-parent", action="store_true", help="stop when the starting process exits")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    links: list[Link] = []
    try:
        site = load_site(args.site)
        n = site.n_trucks if args.trucks is None else args.trucks
        if not 1 <= n <= site.n_trucks:
            raise CoophaulError(f"--trucks: site {site.name!r} has {site.n_trucks} trucks, got {n}")
        for name, value in (("--fix-dropout", args.fix_dropout), ("--outliers", args.outliers)):
            if not 0.0 <= value <= 1.0:
                raise CoophaulError(f"{name}: must be a probability in [0, 1], got {value}")
        if not PHYSICS_HZ_MIN <= args.physics_hz <= PHYSICS_HZ_MAX:  # NaN fails too
            raise CoophaulError(f"--physics-hz: must be in {PHYSICS_HZ_MIN:g}..{PHYSICS_HZ_MAX:g} (the firmware "
                                f"reports at {PHYSICS_HZ_MIN:g} Hz), got {args.physics_hz:g}")
        if args.status_every is None:
            args.status_every = STATUS_EVERY_VERBOSE_S if args.verbose else STATUS_EVERY_S
        if not STATUS_EVERY_MIN_S <= args.status_every < math.inf:
            raise CoophaulError(f"--status-every: must be a finite number >= {STATUS_EVERY_MIN_S:g} s, "
                                f"got {args.status_every:g}")
        check_max_seconds(args.max_seconds)
        if args.link == "mavlink":
            check_port_offset(args.port_offset)
        profile = DriveProfile(site, speedup=args.speedup)
        channels = [c for c in args.can_channels.split(",") if c]
        links = open_firmware_links(args.link, n, can_interface=args.can_interface, can_channels=channels,
                                    key_file=args.key, port_offset=args.port_offset)
        config = FirmwareConfig(fix_dropout=args.fix_dropout, outlier_probability=args.outliers)
        firmware = [TruckFirmware(i, scale_m=site.scale_m, speedup=args.speedup, config=config, seed=args.seed)
                    for i in range(n)]
        server = WorldServer(World(site, profile, n), firmware, links, physics_hz=args.physics_hz,
                             status_every_s=args.status_every)
        signal.signal(signal.SIGTERM, server.request_stop)
        signal.signal(signal.SIGINT, server.request_stop)
        stopped = "error"
        try:
            stopped = server.serve(args.max_seconds, args.until_done, args.exit_with_parent)
        finally:
            server.final(stopped)
        if args.until_done and stopped == "max_seconds" and not server.world.finished:
            return 1
    except (CoophaulError, ValueError) as exc:
        print(f"firmware_sim: error: {exc}", file=sys.stderr)
        return 2
    finally:
        for lk in links:
            with contextlib.suppress(CoophaulError, OSError):
                lk.close()
    return 0
