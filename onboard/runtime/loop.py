"""The truck runtime: one truck's own actor, its pose estimate, its safety layer, its links.

Two layers, so that the control logic can be tested and benchmarked without a wire:

* :class:`~onboard.runtime.truck.TruckRuntime` — the control logic, clock-free (every call takes
  ``now``): messages in, a 50 Hz tick out, a decision per decision step.
* :class:`RuntimeLoop` — the process: verifies and loads the installed bundle (refusing, with
  one line, a bundle that is unsigned, altered, or meant for another truck, site or observation
  layout), opens the links, runs the loop on a monotonic schedule at real-time priority where it
  may (:mod:`onboard.runtime.realtime`), logs vetoes, writes a summary.

Each tick reads the links, computes the command and sends it; the state broadcast to the peers and the
decision due at that tick follow the send, the decision driving from the next tick on, so neither delays a
command. The loop wakes ``--spin-ms``
before each tick and reads its links until just before it, so what came in meanwhile is decoded and fused
outside the tick, and the tick's own read finds only the last fraction of a millisecond's messages.

There is no central node: each runtime broadcasts its own :class:`~onboard.contract.messages.TruckState`
at its rate and listens to its peers'. An e-stop from any node latches in the safety layer; on
MAVLink, where the firmware listens only to its own runtime, the runtime relays it to the firmware.

This module imports nothing from ``trainer``, ``firmware_sim`` or ``tools``, and no torch.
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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from onboard.contract.arrival import BACKLOG_MAX_S, BACKLOG_QUIET_S, after_stall, in_send_order
from onboard.contract.messages import ArmCommand, DriveCommand, Message
from onboard.contract.observation import LAYOUT_VERSION, actor_io
from onboard.contract.site import Site, load_site
from onboard.control.controller import TickResult
from onboard.control.drive_profile import DriveProfile
from onboard.decider.decision import Decision
from onboard.errors import CoophaulError
from onboard.links.signature_watch import SignatureWatch
from onboard.runtime.config import DONE_LINGER_S, RuntimeConfig, add_arguments, config_from_args
from onboard.runtime.link_health import LinkHealth
from onboard.runtime.pacing import release_gil, sleep_until
from onboard.runtime.realtime import loop_policy, use_fifo
from onboard.runtime.stats import (
    Samples,
    VetoLog,
    forbidden_modules_loaded,
    memory_mb,
    settle_heap,
)
from onboard.runtime.truck import TruckRuntime

if TYPE_CHECKING:
    from onboard.bundle import PublicKeyLike
    from onboard.links.base import Link

READ_AHEAD_MARGIN_S = 0.0003  # the links' read ahead of a tick stops this long before it: about one datagram's decode

# --------------------------------------------------------------------------- bundle and links


def load_actor(root: Path, pub: Path, truck: int, site: Site) -> tuple[Any, str]:
    """Verify ``root/current`` for this truck and site, and load its actor; returns (actor, bundle id)."""
    from onboard.bundle import TRUCK_NAME, BundleError, flashed_truck

    current = root / "current"
    if not current.exists():
        raise BundleError(f"{root}: no bundle installed ({current} missing; install one with `coophaul flash`)")
    flashed = flashed_truck(root)
    if flashed is not None and flashed != truck:
        raise BundleError(f"{root}: installed for truck {flashed} ({root / TRUCK_NAME}), not truck {truck}: its id "
                          f"on the bus would be another truck's; pass --truck {flashed}, or make it truck {truck}'s "
                          "with `coophaul flash --reassign`")
    if not pub.exists():
        raise BundleError(f"{pub}: no public key to verify the bundle with (`coophaul flash` puts its --pub there; "
                          "or pass --pub)")
    return verified_actor(current, pub, truck, site)


def verified_actor(bundle: str | os.PathLike, pub: PublicKeyLike, truck: int, site: Site) -> tuple[Any, str]:
    """Verify ``bundle`` for this truck and site (signature, hashes, layout, the site's actions) and load
    its actor, checking the model's own metadata and sizes too; returns (actor, bundle id)."""
    from onboard.bundle import verify_bundle
    from onboard.decider.policy import OnnxActor, PolicyError

    io = actor_io(site)
    info = verify_bundle(bundle, pub, truck, site.sha256, LAYOUT_VERSION, actor_io=io)
    actor = OnnxActor(info.model, expect={
        "truck_id": str(truck), "site_sha256": site.sha256, "observation_layout_version": str(LAYOUT_VERSION),
        "action_names": json.dumps(list(io.action_names)),
    })
    if actor.obs_dim != io.obs_dim or actor.n_actions != io.n_actions:
        raise PolicyError(f"{info.model}: takes {actor.obs_dim} features and gives {actor.n_actions} actions; site "
                          f"{site.name!r} needs {io.obs_dim} and {io.n_actions}")
    return actor, info.bundle_id


@dataclass
class Links:
    """The runtime's links: to its firmware, and to its peers (the same link on CAN)."""

    firmware: Any
    peers: Any

    @property
    def shared(self) -> bool:
        return self.firmware is self.peers

    def close(self) -> None:
        self.firmware.close()
        if not self.shared:
            self.peers.close()

    def stats(self) -> dict[str, Any]:
        if self.shared:
            return {"bus": self.firmware.stats.as_dict()}
        return {"firmware": self.firmware.stats.as_dict(), "peers": self.peers.stats.as_dict()}


def open_links(config: RuntimeConfig, site: Site) -> Links:
    from onboard.links.base import Role

    if config.link == "can":
        from onboard.links.can_link import CanLink

        bus = CanLink.open(config.can_interface, config.can_channel or "coophaul", truck=config.truck,
                           role=Role.RUNTIME)
        return Links(bus, bus)
    from onboard.links.mavlink_keys import load_key
    from onboard.links.mavlink_link import MavlinkLink, MavlinkPorts

    key = load_key(config.key_path)
    ports = MavlinkPorts().shifted(config.port_offset)
    fw = MavlinkLink.runtime(config.truck, key, ports=ports)
    try:
        peers = MavlinkLink.peer(config.truck, range(site.n_trucks), key, ports=ports)
    except BaseException:
        fw.close()
        raise
    return Links(fw, peers)


# --------------------------------------------------------------------------- the process


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class RuntimeLoop:
    """The runtime process: bundle, links, a monotonic 50 Hz schedule, logs and a summary."""

    RECV_BUDGET = 400  # messages drained per link per tick, so a flood cannot stall the loop

    def __init__(self, config: RuntimeConfig) -> None:
        self.config = config
        self.site = load_site(config.site)
        if not 0 <= config.truck < self.site.n_trucks:
            raise CoophaulError(f"--truck: {config.truck} is not a truck of site {self.site.name!r} "
                                f"(0..{self.site.n_trucks - 1})")
        profile = DriveProfile(self.site, speedup=config.speedup)
        profile.check_starts()  # a site that starts two trucks within the separation: no fleet can be placed so
        actor, self.bundle_id = load_actor(config.root, config.pub_path, config.truck, self.site)
        self.core = TruckRuntime(self.site, config.truck, actor, profile,
                                 expected_peers=() if config.solo else None)
        self.links = open_links(config, self.site)
        self.signatures = SignatureWatch.of([self.links.firmware, self.links.peers],
                                            say=lambda line: _log(f"onboard truck {config.truck}: {line}"))
        if config.rt_priority:  # the loop's thread only, after the links' readers started (onboard.runtime.realtime)
            try:
                use_fifo(config.rt_priority)
            except CoophaulError as exc:
                _log(f"onboard truck {config.truck}: {exc}; running at the normal scheduler")
        self.vetoes = VetoLog()
        self.jitter_s = Samples()
        self.tick_us = Samples()  # read the links .. command sent, the decision not included
        self.tick_parts_us = (Samples(1 << 14), Samples(1 << 14), Samples(1 << 14))  # of it: links read, control, sends
        self.broadcast_us = Samples(1 << 14)  # the state sent to the peers, after the command (not in tick_us)
        self.overruns = 0
        self.ticks = 0
        self.send_errors = 0
        self.relayed_estops = 0
        self.backdated = 0  # messages fed at an earlier time than their drain's (a backlog)
        self.max_backdate_s = 0.0
        self.catch_ups = 0  # drains after a stall that read on until the links were quiet
        self.read_ahead = 0  # messages read and fed in the window before a tick (_read_ahead), not in it
        self._t_drain = -math.inf
        self._stop = False
        self.done_at: float | None = None  # when the Decider first found the task done (--until-done stops after)
        self._t0_wall = time.time()
        self.health = LinkHealth()

    def request_stop(self, *_: object) -> None:
        self._stop = True

    def run(self) -> int:
        cfg = self.config
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        period = 1.0 / cfg.control_hz
        spin_s = min(cfg.spin_ms * 1e-3, period)
        core = self.core
        _log(f"onboard truck {cfg.truck}: bundle {self.bundle_id} on site {self.site.name}, link {cfg.link}, "
             f"decision step {core.step_s:.3f} s, control {cfg.control_hz:g} Hz")
        t_start = time.monotonic()
        next_tick = t_start
        next_summary = t_start + 1.0
        parent = os.getppid()
        settle_heap()
        try:
            while not self._stop:
                now = time.monotonic()
                if cfg.max_seconds is not None and now - t_start >= cfg.max_seconds:
                    break
                if cfg.until_done and self.done_at is not None and now - self.done_at >= DONE_LINGER_S:
                    _log(f"onboard truck {cfg.truck}: the task is done (delivered {core.decider.task.delivered} "
                         "here); stopping")
                    break
                t_read = time.perf_counter()
                now = self._drain(now)
                t_control = time.perf_counter()
                result = core.control(now)
                t_send = time.perf_counter()
                self._send(result)
                t_sent = time.perf_counter()
                self.tick_us.add((t_sent - t_read) * 1e6)
                self.tick_parts_us[0].add((t_control - t_read) * 1e6)
                self.tick_parts_us[1].add((t_send - t_control) * 1e6)
                self.tick_parts_us[2].add((t_sent - t_send) * 1e6)
                if result.state is not None:  # the peers' copy of this tick's pose follows the command
                    self._broadcast(result.state)
                    self.broadcast_us.add((time.perf_counter() - t_sent) * 1e6)
                decision = core.decide()
                if decision is not None and decision.done and self.done_at is None:
                    self.done_at = now
                self._note(result, decision)
                self.ticks += 1
                if now >= next_summary:
                    self.write_summary()
                    next_summary = now + 1.0
                    for line in self.health.lines(now, self.links.stats()):  # so a mis-set truck says why it stands
                        _log(f"onboard truck {cfg.truck}: {line}")
                    if cfg.exit_with_parent and os.getppid() != parent:
                        _log(f"onboard truck {cfg.truck}: the starting process is gone; stopping")
                        break
                next_tick += period
                wait = next_tick - time.monotonic()
                if wait > 0:
                    self._read_ahead(next_tick, spin_s)
                    sleep_until(next_tick)
                    self.jitter_s.add(time.monotonic() - next_tick)
                else:
                    self.overruns += 1
                    self.jitter_s.add(-wait)
                    if wait < -period:  # more than a whole tick late: start the schedule again from now
                        next_tick = time.monotonic()
        finally:
            self._shutdown()
        return self.signatures.finish()  # 1 where a sender was heard and none of its frames verified

    def _inputs(self) -> tuple[Link, ...]:
        """The links to read: the firmware's, and the peers' where that is a link of its own (MAVLink)."""
        return (self.links.firmware,) if self.links.shared else (self.links.firmware, self.links.peers)

    def _read_ahead(self, deadline: float, window_s: float) -> None:
        """Asleep until ``window_s`` before the tick at ``deadline``, then read the links one message at a time and
        feed what comes in, until :data:`READ_AHEAD_MARGIN_S` before the tick (one datagram's decode) so the tick
        starts on time; nothing after a stall of the process."""
        wait = deadline - time.monotonic()
        if wait > window_s:
            time.sleep(wait - window_s)
        if after_stall(time.monotonic() - self._t_drain, 1.0 / self.config.control_hz):
            return  # a stall: the tick's drain reads the backlog whole and spreads it over its span
        links = self._inputs()
        end = deadline - READ_AHEAD_MARGIN_S
        while (now := time.monotonic()) < end:
            batches = [[] if (msg := link.recv(0.0)) is None else [msg] for link in links]
            if any(batches):
                self._feed(batches, now)
                self.read_ahead += sum(map(len, batches))
            else:
                release_gil()

    def _drain(self, now: float) -> float:
        """Read every link, then feed what came in the order (and at the times) it was sent; returns
        the time of the drain (later than ``now`` when it had to read a backlog to its end).

        A backlog (after a stall of this process) is spread back over the span its streams show
        (:mod:`onboard.contract.arrival`), so old fixes and odometry are not taken for new ones. For that the
        drain must see all of it: after a stall it reads on until the links are quiet."""
        links = self._inputs()
        if after_stall(now - self._t_drain, 1.0 / self.config.control_hz):
            t_read = time.monotonic()
            batches = [link.recv_backlog(self.RECV_BUDGET, BACKLOG_QUIET_S, BACKLOG_MAX_S) for link in links]
            self.catch_ups += 1
            now += time.monotonic() - t_read  # what came in while it read is of now, not of the stall
        else:
            batches = [link.recv_queued(self.RECV_BUDGET) for link in links]
        self._feed(batches, now)
        return now

    def _feed(self, batches: list[list[Message]], now: float) -> None:
        """Give the links' ``batches``, read at ``now``, to the runtime in the order (and at the times) they were
        sent (:func:`onboard.contract.arrival.in_send_order`)."""
        core = self.core
        since, self._t_drain = self._t_drain, now
        for t, k, msg in in_send_order(batches, now, since):
            if t < now:
                self.backdated += 1
                self.max_backdate_s = max(self.max_backdate_s, now - t)
            if core.on_message(msg, t) and k == 1:  # an e-stop heard from the peers (MAVLink's own link)
                self._relay_estop(msg)
        return now

    def _relay_estop(self, msg: Message) -> None:
        """MAVLink: the firmware hears only its runtime, so an e-stop from the fleet is passed on."""
        with contextlib.suppress(CoophaulError):
            self.links.firmware.send(msg)
            self.relayed_estops += 1

    def _send(self, result: TickResult) -> None:
        """The tick's own output to the firmware: arm, then the drive command (in copies when slowed)."""
        fw = self.links.firmware
        for msg, copies in ((result.arm, 1), (result.drive, result.drive_copies)):
            if msg is not None:
                self._send_to(fw, msg, copies)

    def _broadcast(self, state: Message) -> None:
        """This truck's state to the peers (and the monitor), once the firmware has its command."""
        self._send_to(self.links.peers, state, 1)

    def _send_to(self, link: Link, msg: Message, copies: int) -> None:
        try:
            for _ in range(copies):
                link.send(msg)
        except CoophaulError as exc:  # a busy bus: the firmware watchdog brakes if this goes on
            self.send_errors += 1
            if self.send_errors <= 5:
                _log(f"onboard truck {self.config.truck}: send failed: {exc}")

    def _note(self, result: TickResult, decision: Decision | None) -> None:
        truck, dec, wall = self.core.truck, self.core.decider, time.time()
        reasons = tuple(r.value for r in result.decision.reasons)
        if self.vetoes.record(wall, reasons) and self.vetoes.operating:
            what = f"veto {', '.join(reasons)}" if reasons else "veto cleared"
            _log(f"onboard truck {truck} t={wall - self._t0_wall:7.2f}: {what}")
        if decision is None:
            return
        if decision.event is not None:
            _log(f"onboard truck {truck} t={wall - self._t0_wall:7.2f}: {decision.event} "
                 f"(delivered {dec.task.delivered}, decision {dec.decisions})")
        elif self.config.verbose:
            _log(f"onboard truck {truck} t={wall - self._t0_wall:7.2f}: decision {dec.decisions} in cell "
                 f"{self.site.graph.cell_name(self.site, decision.request.cell)} -> action {decision.action}")

    def _shutdown(self) -> None:
        """Brake and disarm (controls off), then close the links and write the last summary."""
        fw = self.links.firmware
        for msg in (DriveCommand(self.config.truck, 0.0, 0.0, enable=False), ArmCommand(self.config.truck, arm=False)):
            with contextlib.suppress(CoophaulError, OSError):
                fw.send(msg)
        self.write_summary()
        with contextlib.suppress(CoophaulError, OSError):
            self.links.close()

    def summary(self) -> dict[str, Any]:
        core, ctl, task = self.core, self.core.controller, self.core.decider.task
        mem = memory_mb()
        x, y, h, v = ctl.pose.pose
        return {
            "truck": core.truck,
            "bundle_id": self.bundle_id,
            "site": self.site.name,
            "link": self.config.link,
            "pid": os.getpid(),
            "wall_time": round(time.time(), 3),
            "operating": ctl.operating,
            **core.counts(),
            "task_done": ctl.task_done,
            "delivered": task.delivered,
            "loaded": task.loaded,
            "in_service": task.in_service,
            "cell": ctl.cell,
            # the own loop's round trip as the wheel speeds show it: what the pose is predicted over
            "loop_round_trip_ms": round(ctl.loop.delay_s * 1e3, 1),
            "pose": {"x_m": round(x, 3), "y_m": round(y, 3), "heading_rad": round(h, 3), "speed_mps": round(v, 3),
                     "sigma_m": round(ctl.pose.position_sigma(), 4)},
            "fixes": {"accepted": ctl.pose.accepted_fixes, "rejected": ctl.pose.rejected_fixes,
                      "reinitialisations": ctl.pose.reinitialisations},
            "vetoes": dict(self.vetoes.episodes),
            "veto_ticks": dict(self.vetoes.ticks),
            "startup_vetoes": dict(self.vetoes.startup),
            "active_vetoes": list(self.vetoes.active),
            "veto_events": [[t, r] for t, r in self.vetoes.events],
            "ticks": self.ticks,
            "jitter_ms": {**self.jitter_s.summary(1e3), "overruns": self.overruns, "spin_ms": self.config.spin_ms},
            "tick_us": self.tick_us.summary(1.0, 1),  # read the links .. command sent
            "tick_parts_us": {k: v.summary(1.0, 1) for k, v in zip(("read", "control", "send"), self.tick_parts_us,
                                                                  strict=True)},
            "broadcast_us": self.broadcast_us.summary(1.0, 1),  # the state to the peers, after the command
            "decision_us": core.decision_us.summary(1.0, 1),  # after the send
            "loop_policy": loop_policy(),  # the loop thread's scheduler (--rt-priority)
            "rss_mb": round(mem["rss"], 1),
            "peak_rss_mb": round(mem["peak"], 1),
            # anon (its own) and file (shared libraries' pages) of rss_mb
            "rss_parts_mb": {k: round(mem[k], 1) for k in ("anon", "file", "shmem") if k in mem},
            "send_errors": self.send_errors,
            "relayed_estops": self.relayed_estops,
            "backlog": {"backdated": self.backdated, "max_backdate_ms": round(self.max_backdate_s * 1e3, 1),
                        "catch_ups": self.catch_ups, "read_ahead": self.read_ahead},
            "link_stats": self.links.stats(),
            "forbidden_modules": forbidden_modules_loaded(),
        }

    def write_summary(self) -> None:
        path = self.config.summary
        if path is None:
            return
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            tmp.write_text(json.dumps(self.summary()))
            os.replace(tmp, path)
        except OSError as exc:
            _log(f"onboard truck {self.config.truck}: cannot write summary {path}: {exc.strerror}")


def run(config: RuntimeConfig) -> int:
    """Start one truck's runtime; returns the exit code. User errors raise :class:`CoophaulError`."""
    return RuntimeLoop(config).run()


def build_parser(prog: str = "python -m onboard.runtime") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="The onboard runtime of one truck: verifies and loads ROOT/current (refusing a bundle whose "
        "signature or hashes fail, or that is meant for another truck, site or observation layout), then runs "
        "its own actor at one decision per decision step (taken after the tick's command is sent) with a "
        "Kalman-filtered pose, pure-pursuit driving and the safety layer in a 50 Hz loop at SCHED_FIFO priority "
        "where permitted, talking to its firmware and its peers over CAN or MAVLink. Runs "
        "until SIGINT/SIGTERM, then brakes and disarms.",
    )
    add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run(config_from_args(args))
    except CoophaulError as exc:
        print(f"onboard: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
