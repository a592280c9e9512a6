"""``coophaul sim --bundle B --trucks N --link can|mavlink --json``: a software-in-the-loop run of the test task."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tools.cli import COMMANDS, stop_on_signals

if TYPE_CHECKING:
    from onboard.contract.site import Site

TIMEOUT_STEPS = 540  # the default --timeout, in decision steps (a finished test task takes 70-150 of them)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help=COMMANDS["sim"],
        description="Install BUNDLE into a bundle root per truck, start the simulated world and every truck's "
        "firmware (python -m firmware_sim) and one onboard runtime process per truck (python -m onboard.runtime), "
        "connected over CAN (the slcan hub: a software bus of ptys) or signed MAVLink 2 on 127.0.0.1, and run "
        "until the target loads are delivered (ground truth) or the timeout. Prints the result (loads, decision "
        "steps comparable with the environment's test steps, vetoes by reason, ground-truth separation "
        "violations, link statistics); progress goes to stderr. Exit code 0 only if the task finished.",
    )
    p.add_argument("--bundle", type=Path, required=True, metavar="B", help="bundle directory from `coophaul export`")
    p.add_argument("--trucks", type=int, metavar="N", help="number of trucks (must be the site's; default: the site's)")
    p.add_argument("--link", choices=("can", "mavlink"), help="the wire (default can)")
    p.add_argument("--site", default="default", help="site name or YAML path (default: default)")
    p.add_argument("--timeout", type=float, metavar="S",
                   help=f"give up after S seconds (simulated ones with --lockstep; default: {TIMEOUT_STEPS} decision "
                   "steps' time at --speedup, 180 s at 6 on the default site, 1080 s at 1)")
    p.add_argument("--pub", type=Path, metavar="PUBKEY",
                   help="the bundle's signing.pub; without it a copy is re-signed with a throwaway key for the run")
    p.add_argument("--speedup", type=float, default=6.0, metavar="K",
                   help="drive K times faster than the nominal RC truck, same paths (default 6: 0.33 s per "
                   "decision step on the default site)")
    p.add_argument("--port-offset", type=int, metavar="N",
                   help="MAVLink port shift (default: 0, the DESIGN.md ports, the ground station on 127.0.0.1:14550, "
                   "where the trucks' ports are free; else a free range); printed, and in --json")
    p.add_argument("--fix-dropout", type=float, default=0.0, metavar="P", help="chance a position fix is lost")
    p.add_argument("--stall-ms", type=float, default=0.0, metavar="MS",
                   help="stall the truck runtimes: every --stall-every seconds (0.5-1.5x, at random) stop one, drawn "
                   "at random, for MS milliseconds (SIGSTOP, then SIGCONT), as when its computer hiccups "
                   "(default 0: none; with --lockstep, on the simulated clock)")
    p.add_argument("--stall-every", type=float, default=0.6, metavar="S", help="mean seconds between stalls "
                   "(default 0.6)")
    p.add_argument("--stall-target", choices=("runtimes", "world", "all"), default="runtimes",
                   help="what --stall-ms stops: a truck runtime, the world process, or either (default runtimes)")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep roots, logs and summaries in DIR")
    p.add_argument("--ros", action="store_true",
                   help="also run the ROS 2 monitor (coophaul monitor) on a link of its own: watch the fleet in "
                   "RViz or Foxglove while it runs (needs the ros extra)")
    p.add_argument("--record", type=Path, metavar="FILE.mcap",
                   help="with --ros: the MCAP file it records into (a missing directory is made)")
    p.add_argument("--overwrite", action="store_true", help="with --record: replace an existing recording")
    p.add_argument("--lockstep", type=int, metavar="SEEDS",
                   help="instead of processes and links, run the fleet in one process on a simulated clock "
                   "(firmware_sim.lockstep: deterministic, ~100x real time) for SEEDS sensor-noise seeds from "
                   "--seed, and print each run, the finish rate and where the trucks' time went (time_s: driving, "
                   "slowing, capped, held, wait, service, ..., adding up to the run's sim_s); --pub is required, "
                   "--timeout is simulated seconds")
    p.add_argument("--runtime-python", metavar="PY",
                   help="run the truck runtimes with PY, the python of a truck's install (tools/setup.sh --onboard: "
                   "its own copy of onboard) instead of this checkout's code")
    p.add_argument("--rt-priority", type=int, metavar="N",
                   help="the truck runtimes' loops at SCHED_FIFO priority N (coophaul onboard --rt-priority; default: "
                   "the runtime's own, real-time where the process may; 0: the normal scheduler)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="first seed of --lockstep (default 0)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line")
    p.set_defaults(func=cmd_sim)


def checked_options(args: argparse.Namespace, site: Site) -> float:
    """Validate the options both modes share, in one line each, before anything starts; returns the timeout (s),
    defaulted by decision steps on ``site``."""
    from onboard.control.drive_profile import DriveProfile, check_speedup
    from onboard.errors import CoophaulError

    if not 0.0 <= args.fix_dropout <= 1.0:
        raise CoophaulError(f"--fix-dropout: must be a probability in [0, 1], got {args.fix_dropout:g}")
    if not 0.0 <= args.stall_ms <= 5000.0:
        raise CoophaulError(f"--stall-ms: must be in 0..5000 ms, got {args.stall_ms:g}")
    if args.stall_ms > 0.0 and not args.stall_every * 500.0 > args.stall_ms:
        raise CoophaulError(f"--stall-every: {args.stall_every:g} s leaves no time between stalls of "
                            f"{args.stall_ms:g} ms (the shortest gap is half of it)")
    if args.lockstep is not None:
        for given, name in ((args.keep is not None, "--keep"), (args.port_offset is not None, "--port-offset"),
                            (args.link is not None, f"--link {args.link}"),
                            (args.ros, "--ros"), (args.record is not None, "--record"),
                            (args.runtime_python is not None, "--runtime-python"),
                            (args.stall_target != "runtimes", f"--stall-target {args.stall_target}")):
            if given:
                raise CoophaulError(f"{name}: not with --lockstep (one process: no links, no files to keep, "
                                    "no runtime processes, only the runtimes stall)")
    args.link = args.link or "can"
    if args.record is not None:
        if not args.ros:
            raise CoophaulError("--record: needs --ros (the ROS 2 monitor records the MCAP file)")
        from tools.commands.monitor import check_record

        check_record(args.record, args.overwrite)
    elif args.overwrite:
        raise CoophaulError("--overwrite: only with --record")
    if args.ros and importlib.util.find_spec("rclpy") is None:
        from tools.commands.monitor import ROS_MISSING

        raise CoophaulError(f"--ros: {ROS_MISSING}")
    if args.port_offset is not None and args.link != "mavlink":
        raise CoophaulError(f"--port-offset: only with --link mavlink, not {args.link} (it would be ignored)")
    if args.port_offset is not None and args.link == "mavlink":
        from onboard.runtime.config import check_port_offset

        check_port_offset(args.port_offset)
    check_speedup(args.speedup)
    DriveProfile(site, speedup=args.speedup).check_starts()  # the world could not place the trucks
    if args.timeout is None:
        return TIMEOUT_STEPS * DriveProfile(site, speedup=args.speedup).step_s
    if not args.timeout > 0.0:
        raise CoophaulError(f"--timeout: must be > 0 s, got {args.timeout:g}")
    return float(args.timeout)


def cmd_lockstep(args: argparse.Namespace) -> int:
    from firmware_sim.firmware import FirmwareConfig
    from firmware_sim.lockstep import LockstepResult, bundle_actors, run_seeds
    from onboard.contract.site import load_site
    from onboard.errors import CoophaulError

    if args.lockstep < 1:
        raise CoophaulError(f"--lockstep: {args.lockstep} seeds; give at least 1")
    if args.rt_priority is not None:
        raise CoophaulError("--rt-priority: only for the runtime processes of the SIL, not --lockstep "
                            "(it would be ignored)")
    if args.pub is None:
        raise CoophaulError("--lockstep: needs --pub, the bundle's signing.pub (its actors are verified as on a truck)")
    site = load_site(args.site)
    timeout_s = checked_options(args, site)
    actors = bundle_actors(args.bundle, site, args.pub, args.trucks)

    def say(r: LockstepResult) -> None:
        print(f"coophaul sim: seed {r.seed}: {'finished' if r.finished else 'NOT finished'} "
              f"{r.delivered}/{r.target_loads} loads, {r.decision_steps} decision steps, {r.sim_s:.1f} s simulated, "
              f"closest {r.min_distance_m:.3f} m, {r.collisions} violations"
              + (f", {r.stalls} stalls" if r.stalls else ""), file=sys.stderr, flush=True)

    result = run_seeds(site, actors, range(args.seed, args.seed + args.lockstep), speedup=args.speedup,
                       timeout_s=timeout_s, firmware=FirmwareConfig(fix_dropout=args.fix_dropout), progress=say,
                       stall_ms=args.stall_ms, stall_every_s=args.stall_every)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0 if result["finished"] == result["seeds"] else 1


def cmd_sim(args: argparse.Namespace) -> int:
    if args.lockstep is not None:
        return cmd_lockstep(args)
    from firmware_sim.sil import SilConfig, run_sil
    from onboard.contract.site import load_site
    from onboard.runtime.realtime import check_priority

    stop_on_signals()  # unwinds through the SIL's clean-up, which stops every process it started

    site = load_site(args.site)
    timeout_s = checked_options(args, site)
    if args.rt_priority is not None:
        check_priority(args.rt_priority)
    if args.link == "mavlink" and args.port_offset is None:
        from onboard.links.mavlink_link import MavlinkPorts, free_port_offset

        # a ground station already on 14550 is welcome; the ROS monitor (--ros) binds it itself
        args.port_offset = free_port_offset(args.trucks or site.n_trucks, prefer=0, gcs=args.ros)
        gcs = MavlinkPorts().shifted(args.port_offset).gcs
        print(f"coophaul sim: MAVLink port offset {args.port_offset}: the trucks report to a ground station on "
              f"127.0.0.1:{gcs}" + ("" if args.port_offset == 0 else " (the default ports were taken)"),
              file=sys.stderr, flush=True)
    config = SilConfig(bundle=args.bundle, site=args.site, link=args.link, trucks=args.trucks, pub=args.pub,
                       timeout_s=timeout_s, speedup=args.speedup, port_offset=args.port_offset,
                       fix_dropout=args.fix_dropout, workdir=args.keep, stall_ms=args.stall_ms,
                       stall_every_s=args.stall_every, stall_target=args.stall_target, ros_monitor=args.ros,
                       ros_record=args.record, runtime_python=args.runtime_python,
                       runtime_args=() if args.rt_priority is None else ("--rt-priority", str(args.rt_priority)))
    result = run_sil(config, progress=lambda msg: print(f"coophaul sim: {msg}", file=sys.stderr, flush=True))
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    print(f"coophaul sim: {verdict(result)}", file=sys.stderr, flush=True)
    return 0 if result["finished"] else 1


def verdict(result: dict[str, Any]) -> str:
    """The run in one line: finished or not, loads, decision steps, the closest approach and violations."""
    closest = result.get("min_distance_m")
    return (f"{'finished' if result['finished'] else 'NOT finished'}: {result['loads_delivered']}/"
            f"{result['target_loads']} loads over {result['link']} in {result['decision_steps']} decision steps "
            f"({result['wall_s']:.0f} s), closest approach {'-' if closest is None else f'{closest:.3f} m'}, "
            f"{result['collisions']} separation violations")
