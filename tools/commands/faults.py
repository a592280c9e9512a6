"""``coophaul faults --bundle B --pub P --link can|mavlink --out DIR``: the fault campaign (firmware_sim.faults)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from tools.cli import COMMANDS, check_dir_path, stop_on_signals

QUICK_SEEDS = 3
SIL_LOGS = "sil-logs"  # DIR/sil-logs/ROW-seedN: the logs of a SIL run that misbehaved (_misbehaved)
KEPT_SUFFIXES = frozenset({".log", ".json", ".jsonl", ".txt"})


def register(sub: argparse._SubParsersAction) -> None:
    from firmware_sim.faults.rows import BY_NAME, QUICK_ROWS

    p = sub.add_parser(
        "faults",
        help=COMMANDS["faults"],
        description="Run a grid of faults over the fleet and write its table to DIR (faults.md, faults.json, "
        "faults.png; each run as it ends to DIR/runs.jsonl, so a stopped campaign resumes where it left off). Each "
        "row runs in lockstep (one process on a simulated clock, deterministic by seed: firmware_sim.lockstep) over "
        "--seeds seeds, then in the SIL (the world, the firmware and one runtime process per truck over real links, "
        "coophaul sim) --sil-seeds times, with the faults put on the wire by a tap between each runtime and its link "
        "(a pty before the slcan hub, a UDP relay on 127.0.0.1 for MAVLink) and kills done with kill -9. Per row: "
        "runs finished, loads delivered against loads each truck counted, collisions, minimum separation, the time "
        "from the fault to the brakes and the recovery after it; and the targets (0 collisions, 0 lost loads, every "
        "run finishes at or below 30 %% loss and 150 ms latency, brakes within 0.5 s of a peer's death head-on). "
        f"A SIL run that collides, loses or double-counts a load, or does not finish where its row must, keeps its "
        f"logs in DIR/{SIL_LOGS}/ROW-seedN. "
        f"Rows: {', '.join(BY_NAME)}. Exit 0 when no run of any row collided, lost or double-counted a load; 1 "
        "otherwise.",
    )
    p.add_argument("--bundle", type=Path, required=True, metavar="B", help="bundle directory from `coophaul export`")
    p.add_argument("--pub", type=Path, required=True, metavar="PUBKEY", help="the bundle's signing.pub")
    p.add_argument("--link", choices=("can", "mavlink"), default="can", help="the SIL's wire (default can)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where the table and the runs go")
    p.add_argument("--site", default="default", help="site name or YAML path (default: default)")
    p.add_argument("--lockstep", action="store_true", help="lockstep rows only, no SIL (minutes, deterministic)")
    p.add_argument("--seeds", type=int, metavar="N", help="lockstep seeds per row (default 6; --quick 3)")
    p.add_argument("--sil-seeds", type=int, metavar="N", help="SIL runs per row (default 1; 0: none)")
    p.add_argument("--rows", metavar="A,B,...", help="only these rows (default: all, or --quick's)")
    p.add_argument("--quick", action="store_true", help=f"a short grid: {', '.join(QUICK_ROWS)}, "
                   f"{QUICK_SEEDS} lockstep seeds")
    p.add_argument("--speedup", type=float, default=6.0, metavar="K", help="drive profile speed-up (default 6)")
    p.add_argument("--lockstep-timeout", type=float, default=120.0, metavar="S",
                   help="a lockstep run gives up after S simulated seconds (default 120)")
    p.add_argument("--sil-timeout", type=float, default=75.0, metavar="S",
                   help="a SIL run gives up after S seconds (default 75; a finished run takes 35-50)")
    p.add_argument("--fresh", action="store_true", help="start over, dropping the runs already in DIR")
    p.add_argument("--json", action="store_true", help="print the table as one JSON line")
    p.set_defaults(func=cmd_faults)


def _count(value: int | None, default: int, option: str, least: int) -> int:
    from onboard.errors import CoophaulError

    n = default if value is None else value
    if n < least:
        raise CoophaulError(f"{option}: must be >= {least}, got {n}")
    return n


def cmd_faults(args: argparse.Namespace) -> int:
    from firmware_sim.faults.campaign import Plan, run_campaign, write_report
    from firmware_sim.faults.outcome import FaultRun
    from firmware_sim.faults.rows import FaultRow, select_rows
    from firmware_sim.lockstep import bundle_actors
    from firmware_sim.sil import SilConfig
    from onboard.bundle import MANIFEST, bundle_id
    from onboard.contract.site import load_site
    from onboard.control.drive_profile import check_speedup
    from onboard.errors import CoophaulError

    stop_on_signals()
    rows = tuple(select_rows(args.rows, args.quick))
    seeds = _count(args.seeds, QUICK_SEEDS if args.quick else 6, "--seeds", 1)
    sil_seeds = 0 if args.lockstep else _count(args.sil_seeds, 1, "--sil-seeds", 0)
    if args.lockstep and args.sil_seeds:
        raise CoophaulError("--sil-seeds: not with --lockstep (no SIL runs)")
    check_speedup(args.speedup)
    for value, option in ((args.lockstep_timeout, "--lockstep-timeout"), (args.sil_timeout, "--sil-timeout")):
        if not value > 0.0:
            raise CoophaulError(f"{option}: must be > 0 s, got {value:g}")
    if not args.bundle.is_dir():
        raise CoophaulError(f"--bundle: {args.bundle}: no such bundle directory")
    if not args.pub.is_file():
        raise CoophaulError(f"--pub: {args.pub}: no such file")
    check_dir_path(args.out, "--out")
    if not (args.bundle / MANIFEST).is_file():
        raise CoophaulError(f"--bundle: {args.bundle}: no {MANIFEST} (not a bundle from `coophaul export`)")
    site = load_site(args.site)
    actors = bundle_actors(args.bundle, site, args.pub) if any(r.lockstep for r in rows) else []
    plan = Plan(link=args.link, rows=rows, seeds=seeds, sil_seeds=sil_seeds, lockstep=True, speedup=args.speedup,
                lockstep_timeout_s=args.lockstep_timeout, sil_timeout_s=args.sil_timeout,
                bundle_id=bundle_id((args.bundle / MANIFEST).read_bytes()), site=site.name)

    def one(row: FaultRow, mode: str, seed: int) -> FaultRun:
        if mode == "lockstep":
            from firmware_sim.faults.lockstep_faults import run_row_lockstep

            return run_row_lockstep(site, actors, row, seed, link=args.link, speedup=args.speedup,
                                    timeout_s=args.lockstep_timeout)
        from firmware_sim.faults.sil_faults import run_row_sil

        work = args.out / SIL_LOGS / f"{row.name}-seed{seed}"
        shutil.rmtree(work, ignore_errors=True)  # a resumed campaign runs this one again
        config = SilConfig(bundle=args.bundle, site=args.site, link=args.link, pub=args.pub,
                           timeout_s=args.sil_timeout, speedup=args.speedup, workdir=work)
        try:
            run = run_row_sil(config, row, seed)
        except BaseException:
            _keep_logs(work)
            raise
        if _misbehaved(row, run):
            _keep_logs(work)
        else:
            shutil.rmtree(work, ignore_errors=True)
        return run

    meta: dict[str, Any] = {"machine": f"{platform.machine()}, {os.cpu_count()} cores",
                            "loadavg_start": [round(v, 2) for v in os.getloadavg()],
                            "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    runs = _with_progress(lambda progress: run_campaign(plan, args.out, one, fresh=args.fresh, progress=progress))
    meta["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    with contextlib.suppress(OSError):
        (args.out / SIL_LOGS).rmdir()  # only when no run's logs were kept
    report = write_report(plan, runs, args.out, meta)
    t = report["targets"]
    print(json.dumps(report) if args.json else (args.out / "faults.md").read_text())
    safe = t["no_collisions"]["met"] and t["no_lost_or_double_loads"]["met"]
    print(f"coophaul faults: {len(runs)} runs over {args.link}; " + ", ".join(
        f"{k}: {'n/a' if v['met'] is None else 'met' if v['met'] else 'MISSED'}" for k, v in t.items())
        + f"; table in {args.out / 'faults.md'}", file=sys.stderr, flush=True)
    return 0 if safe else 1


def _misbehaved(row: Any, run: Any) -> bool:
    """A SIL run whose logs are worth keeping: it collided, lost or double-counted a load, or did not finish
    where its row says every run must."""
    return bool(run.collisions or run.lost or run.double or (row.target_finish and not run.finished))


def _keep_logs(work: Path) -> None:
    """Keep what a SIL run's directory says of it (its processes' logs, the runtimes' summaries, the world's last
    status lines), not the bundles installed for it or its keys."""
    if not work.is_dir():
        return
    for path in work.iterdir():
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)  # the trucks' installed bundles
        elif path.suffix not in KEPT_SUFFIXES:
            path.unlink()
    print(f"coophaul faults: kept the logs of {work.name} in {work}", file=sys.stderr, flush=True)


def _with_progress(body: Any) -> Any:
    """``body(progress)`` under a progress bar on stderr (rich)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("coophaul faults"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task("", total=None)

        def progress(run: Any, k: int, total: int) -> None:
            if run is None:
                bar.update(task, total=total, completed=0, description=f"{total} runs to do")
                return
            what = "finished" if run.finished else "not finished"
            bar.update(task, completed=k, description=f"{run.row} {run.mode} seed {run.seed}: {what}, "
                       f"{run.collisions} collisions, closest {run.min_distance_m} m")
        return body(progress)
