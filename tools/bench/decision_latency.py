"""Tick and decision latency of the onboard runtime, timed in a process that holds only what a truck holds.

``python -m tools.bench.decision_latency --model truck_0.onnx --site default --decisions 10000``
prints one JSON object. :mod:`tools.bench.onboard_bench` runs it as a subprocess, so that the
figures are taken in an interpreter that has imported the onboard runtime and nothing else (no
torch, whose import the bench's own export needs, and whose heap a collection would walk).

Both are the runtime's real code paths, at a new cell of a random walk over the map each time, the peer
somewhere else, so the observations vary:

* **tick** (``tick_us``) — what each control period runs before its command goes out, the decision excluded:
  the firmware's status, a position fix and the peer's state fed in (the pose filter's update, the peer
  filter's), then :meth:`~onboard.runtime.truck.TruckRuntime.control` (predict, map-match, the behaviour
  table, pure pursuit, the safety check).
* **decision** (``decision_us``) — :meth:`~onboard.runtime.truck.TruckRuntime.decide`, which the runtime runs
  after the send: the task belief, the observation built in place, the ONNX actor on one thread, the standstill
  breaker, the capacity hold.

``--paced N`` times N more of each as the loop takes them, one control period apart (asleep, then polling the
clock for the runtime's ``--spin-ms``). ``--bytecodes N`` counts the bytecodes the interpreter executes per
tick and per decision over N of them: figures that, unlike microseconds, do not move with the machine's load.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from onboard.contract.messages import FirmwareStatus, PositionFix, TruckState
from onboard.contract.site import Site, load_site
from onboard.control.drive_profile import DriveProfile
from onboard.decider.policy import OnnxActor
from onboard.decider.task_belief import TaskBelief
from onboard.errors import CoophaulError
from onboard.runtime.config import RuntimeConfig
from onboard.runtime.pacing import sleep_until
from onboard.runtime.stats import forbidden_modules_loaded, settle_heap
from onboard.runtime.truck import TruckRuntime

CONTROL_PERIOD_S = 0.02  # the runtime's 50 Hz
SPIN_S = RuntimeConfig.spin_ms * 1e-3  # the end of each period it polls the clock (--spin-ms)
BRING_UP_TICKS = 20  # armed, fixed and operating (the safety layer passed a command)


def percentiles(us: np.ndarray) -> dict[str, float]:
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "p99.9": round(float(p999), 1),
            "max": round(float(us.max()), 1), "n": int(us.size)}


class _Harness:
    """A truck-0 runtime brought up on ``site``, and the inputs for ticks and decisions at varied cells."""

    def __init__(self, site: Site, model: Path, n: int, seed: int) -> None:
        self.site = site
        self.actor = OnnxActor(model)
        self.core = core = TruckRuntime(site, 0, self.actor, DriveProfile(site, speedup=8.0))
        rng = np.random.default_rng(seed)
        self.xy = xy = site.graph.cell_xy * site.scale_m
        self.walk = walk = rng.integers(0, site.graph.n_cells, size=n + 64)
        self.t = 100.0
        fix = PositionFix(0, float(xy[walk[0], 0]), float(xy[walk[0], 1]), 0.03)
        for _ in range(BRING_UP_TICKS):
            self.t += CONTROL_PERIOD_S
            for msg in (FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), fix, self.peer_state(int(walk[1]), False)):
                core.on_message(msg, self.t)
            core.tick(self.t)
        settle_heap()  # as the runtime process does before its loop

    def peer_state(self, cell: int, loaded: bool) -> TruckState:
        x, y = self.xy[cell]
        return TruckState(1, float(x), float(y), 0.0, 0.0, cell, loaded, False, 0, 0)

    def prepare(self, i: int) -> tuple[PositionFix, TruckState]:
        """Put the truck at the walk's ``i``-th cell with a decision due; returns the fix and peer state to feed."""
        ctl, xy = self.core.controller, self.xy
        c, pc = int(self.walk[i + 2]), int(self.walk[i + 3])
        self.t += CONTROL_PERIOD_S
        ctl.pose.reset(self.t - 0.001, float(xy[c, 0]), float(xy[c, 1]), 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.05)
        ctl.matcher.reset(c)
        self.core.task = TaskBelief()  # teleporting would otherwise "deliver" loads and end the task
        self.core.force_decision()
        return PositionFix(0, float(xy[c, 0]) + 0.01, float(xy[c, 1]), 0.03), self.peer_state(pc, bool(i & 1))

    def tick(self, fix: PositionFix, peer: TruckState) -> float:
        """The timed tick: the inputs fed in, then the command computed (µs)."""
        core, t = self.core, self.t
        t0 = time.perf_counter()
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(fix, t)
        core.on_message(peer, t)
        core.control(t)
        return (time.perf_counter() - t0) * 1e6

    def decision(self) -> tuple[float, bool]:
        """The timed decision, after the tick; (µs, whether it decided)."""
        t0 = time.perf_counter()
        d = self.core.decide()
        return (time.perf_counter() - t0) * 1e6, d is not None and not d.done


def latency(site: Site, model: Path, n: int = 10_000, seed: int = 0, paced: bool = False) -> dict[str, Any]:
    """``n`` ticks, each with a decision after it: back to back, or ``paced`` one control period apart."""
    h = _Harness(site, model, n, seed)
    ticks, decisions = np.empty(n), np.empty(n)
    skipped = 0  # a tick whose fix map-matched off the map: it asked for no decision
    for i in range(n):
        fix, peer = h.prepare(i)
        if paced:
            sleep_until(time.monotonic() + CONTROL_PERIOD_S, SPIN_S)
        ticks[i] = h.tick(fix, peer)
        decisions[i], decided = h.decision()
        skipped += not decided
    return {"tick_us": percentiles(ticks), "decision_us": percentiles(decisions), "ticks_without_a_decision": skipped}


def _count_bytecodes(work: Callable[[], object], n: int, counts: collections.Counter[tuple[str, int, str]]) -> None:
    def count(frame: Any, event: str, _arg: Any) -> Any:
        if event == "opcode":
            co = frame.f_code
            counts[(co.co_filename, co.co_firstlineno, co.co_name)] += 1
        return count

    def enter(frame: Any, _event: str, _arg: Any) -> Any:
        frame.f_trace_opcodes, frame.f_trace_lines = True, False
        return count

    sys.settrace(enter)
    try:
        work()
    finally:
        sys.settrace(None)


def bytecodes(site: Site, model: Path, n: int = 300, seed: int = 0, top: int = 12) -> dict[str, Any]:
    """Bytecodes executed per tick and per decision (``sys.settrace`` opcode events) over ``n`` of each after as
    many untimed ones; with the ``top`` functions that execute most of each."""
    h = _Harness(site, model, 2 * n, seed)
    for i in range(n):
        h.tick(*h.prepare(i))
        h.decision()
    ticks: collections.Counter[tuple[str, int, str]] = collections.Counter()
    decisions: collections.Counter[tuple[str, int, str]] = collections.Counter()
    for i in range(n, 2 * n):
        fix, peer = h.prepare(i)
        _count_bytecodes(lambda fix=fix, peer=peer: h.tick(fix, peer), n, ticks)
        _count_bytecodes(h.decision, n, decisions)

    def where(f: str) -> str:  # package/module.py, or "<string>" for code generated at run time (dataclass inits)
        return f"{Path(f).parent.name}/{Path(f).name}" if Path(f).parent.name else f

    def summary(counts: collections.Counter[tuple[str, int, str]]) -> dict[str, Any]:
        return {"per_call": round(sum(counts.values()) / n, 1),
                "by_function": [{"function": f"{where(f)}:{line} {name}", "per_call": round(c / n, 1)}
                                for (f, line, name), c in counts.most_common(top)]}

    return {"tick": summary(ticks), "decision": summary(decisions), "n": n, "python": sys.version.split()[0],
            "what": "bytecodes the interpreter executes per call (sys.settrace opcode events): load-independent"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.decision_latency", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="an exported actor (truck 0 of the site)")
    p.add_argument("--site", default="default", help="site name or YAML path (default: default)")
    p.add_argument("--decisions", type=int, default=10_000, help="ticks and decisions to time (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the walk over the map (default 0)")
    p.add_argument("--paced", type=int, default=0, metavar="N",
                   help="also time N ticks and decisions one control period apart, as the loop takes them "
                   "(default 0: none)")
    p.add_argument("--bytecodes", type=int, default=0, metavar="N",
                   help="also count the bytecodes executed per tick and per decision over N of each (default 0)")
    args = p.parse_args(argv)
    if args.decisions < 1 or min(args.paced, args.bytecodes) < 0:
        p.error("--decisions must be at least 1, --paced and --bytecodes at least 0")
    try:
        site = load_site(args.site)
        result = latency(site, args.model, args.decisions, args.seed)
        if args.paced > 0:
            result["paced"] = latency(site, args.model, args.paced, args.seed, paced=True)
        if args.bytecodes > 0:
            result["bytecodes"] = bytecodes(site, args.model, args.bytecodes, args.seed)
    except CoophaulError as exc:
        print(f"decision_latency: error: {exc}", file=sys.stderr)
        return 2
    # what this process holds beyond a truck's runtime, the bench's own package aside: must be empty
    result["trainer_side_modules_loaded"] = [m for m in forbidden_modules_loaded() if m != "tools"]
    result["python"] = sys.executable
    json.dump(result, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
