"""Decision latency of the onboard runtime, timed in a process that holds only what a truck holds.

``python -m tools.bench.decision_latency --model truck_0.onnx --site default --decisions 10000``
prints one JSON object. :mod:`tools.bench.onboard_bench` runs it as a subprocess, so that the
figure is taken in an interpreter that has imported the onboard runtime and nothing else (no
torch, whose import the bench's own export needs, and whose heap a collection would walk).

The decision timed is the runtime's real code path: a position fix into the pose filter (EKF
predict + gated update), then one :meth:`~onboard.truck_runtime.TruckRuntime.tick` that takes a
decision (map-matching, peer estimates, the observation built in place, the ONNX actor on one
thread, the capacity hold, pure pursuit, the safety check). Each decision is taken at a new cell
of a random walk over the map, with the peer somewhere else, so the observations vary.

``--bytecodes N`` also counts the bytecodes the interpreter executes in N such decisions (after as many
untimed ones), by function: a figure that, unlike microseconds, does not move with the machine's load, for
comparing one commit's decision path with another's on a noisy host (`tests/runtime/test_decision_bench.py`
holds it to a budget).

``--rehearsal-memory N`` also reports how much a process grows over N rehearsals in a row (resident MB after
2,000 and then after each quarter of N): what the understudy of :mod:`onboard.rehearsal` costs in memory.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard.drive_profile import DriveProfile
from onboard.errors import CoophaulError
from onboard.messages import FirmwareStatus, PositionFix, TruckState
from onboard.observation import TruckObservation
from onboard.pacing import margin_before, sleep_until
from onboard.policy import OnnxActor
from onboard.rehearsal import Rehearsal, bring_up
from onboard.runtime_config import RuntimeConfig
from onboard.runtime_stats import DecisionSplit, decision_path, forbidden_modules_loaded, memory_mb, settle_heap
from onboard.site import Site, load_site
from onboard.task_belief import TaskBelief
from onboard.truck_runtime import TruckRuntime
from tools.bench.host_steal import StealMeter

CONTROL_PERIOD_S = 0.02  # the runtime's 50 Hz
SPIN_S = RuntimeConfig.spin_ms * 1e-3  # the end of each period it polls the clock (--spin-ms), rehearsing there
DECISION_SPIN_MS = RuntimeConfig.decision_spin_ms  # ... and before a tick it foresees deciding (--decision-spin-ms)
CHUNK_S = RuntimeConfig.sleep_chunk_ms * 1e-3  # and it sleeps in steps of this (--sleep-chunk-ms)
REFERENCE_WHAT = "a fixed pure-Python loop timed right after each decision: the machine's own tail"


def reference_work(n: int = 1500) -> int:
    """The same-run baseline: fixed work with no numpy, no allocation, no I/O (about 50 µs here)."""
    x = 0
    for i in range(n):
        x += i * i
    return x


def percentiles(us: np.ndarray) -> dict[str, float]:
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "p99.9": round(float(p999), 1),
            "max": round(float(us.max()), 1), "n": int(us.size)}


class _Harness:
    """A truck-0 runtime brought up on ``site``, and the inputs for decisions taken at varied cells."""

    def __init__(self, site: Site, model: Path, decisions: int, seed: int,
                 decision_spin_ms: float = DECISION_SPIN_MS) -> None:
        self.site = site
        self.decision_spin_s = max(SPIN_S, decision_spin_ms * 1e-3)  # as the runtime's loop takes it
        self.foreseen = 0  # waits before a tick foreseen to decide (TruckRuntime.decision_ahead)
        self.actor = OnnxActor(model)
        profile = DriveProfile(site, speedup=8.0)
        self.core = core = TruckRuntime(site, 0, self.actor, profile)
        self.rehearsal = Rehearsal(site, 0, self.actor, profile)  # as the runtime's loop rehearses
        rng = np.random.default_rng(seed)
        self.xy = xy = site.graph.cell_xy * site.scale_m
        # a walk over the map's cells, the peer somewhere else, so decisions see varied observations
        self.walk = walk = rng.integers(0, site.graph.n_cells, size=decisions + 64)
        # brought up as the rehearsals' understudy is: firmware armed, pose fixed, peer heard
        self.t = bring_up(core, [FirmwareStatus(0, True, False, 0.0, 0.0, 7.4),
                                 PositionFix(0, float(xy[walk[0], 0]), float(xy[walk[0], 1]), 0.03),
                                 self.peer_state(int(walk[1]), False)], 100.0)
        settle_heap()  # as the runtime process does before its loop

    def peer_state(self, cell: int, loaded: bool) -> TruckState:
        x, y = self.xy[cell]
        return TruckState(1, float(x), float(y), 0.0, 0.0, cell, loaded, False, 0, 0)

    def prepare(self, i: int) -> tuple[PositionFix, int, int]:
        """Put the truck at the walk's ``i``-th cell with a decision due; returns the fix to time and the cells."""
        core, xy = self.core, self.xy
        c, pc = int(self.walk[i + 2]), int(self.walk[i + 3])
        self.t += 0.02
        t = self.t
        # the truck "is" at cell c (fix and map-match agree), so each decision is taken somewhere new
        core.pose.reset(t - 0.001, float(xy[c, 0]), float(xy[c, 1]), 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.05)
        core.matcher.reset(c)
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(self.peer_state(pc, bool(i & 1)), t)
        core.task = TaskBelief()  # teleporting would otherwise "deliver" loads and end the task
        core.force_decision()
        return PositionFix(0, float(xy[c, 0]) + 0.01, float(xy[c, 1]), 0.03), c, pc

    def decide(self, fix: PositionFix, split: DecisionSplit | None = None) -> tuple[float, bool]:
        """The timed decision: the fix into the pose filter, then a deciding tick; (µs, whether it decided).
        ``split`` notes where its time went (on the CPU, or off it: preempted, blocked, host)."""
        before = DecisionSplit.mark() if split is not None else None
        t0 = time.perf_counter()
        self.core.on_message(fix, self.t)
        decided = self.core.tick(self.t).decided
        us = (time.perf_counter() - t0) * 1e6
        if split is not None and before is not None:
            split.add(before, DecisionSplit.mark(), us)
        return us, decided

    def wait_period(self, rehearse: bool, t_next: float) -> None:
        """The rest of a control period as the runtime's loop spends it: asleep, then polling the clock for the
        last ``SPIN_S`` (``decision_spin_s`` if the tick at ``t_next`` is foreseen to decide), a decision rehearsed
        in that margin unless ``rehearse`` is False (``--no-rehearsal``); asleep as it sleeps (in steps of
        ``CHUNK_S``; 0, its default: in one)."""
        margin, foreseen = margin_before(t_next, SPIN_S, self.decision_spin_s, self.core.decision_ahead)
        self.foreseen += foreseen
        sleep_until(time.monotonic() + CONTROL_PERIOD_S, margin, self.rehearsal.run if rehearse else None, CHUNK_S)

    def idle_tick(self, rehearse: bool = True) -> None:
        """One control period as the runtime spends it between decisions: its wait, then a tick that only steers."""
        self.wait_period(rehearse, self.t + CONTROL_PERIOD_S)
        self.t += CONTROL_PERIOD_S
        self.core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), self.t)
        self.core.tick(self.t)


def _timed_reference() -> float:
    t0 = time.perf_counter()
    reference_work()
    return (time.perf_counter() - t0) * 1e6


def decision_latency(site: Site, model: Path, decisions: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Per-decision wall time (µs) of fix update + a deciding tick, over ``decisions`` decisions back to back."""
    h = _Harness(site, model, decisions, seed)
    out = np.empty(decisions)
    ref = np.empty(decisions)
    skipped = 0  # a tick whose fix map-matched off the map: timed, but it took no decision
    parts: dict[str, list[float]] = {"fix_update": [], "encode": [], "actor": []}
    obs_cells = [0] * site.n_trucks
    loaded = [False] * site.n_trucks
    service = [False] * site.n_trucks
    encoder = TruckObservation(0, site.n_trucks, site.graph.n_cells, site.task.target_loads)
    for i in range(decisions):
        fix, c, pc = h.prepare(i)
        out[i], decided = h.decide(fix)
        skipped += not decided
        ref[i] = _timed_reference()
        if i % 10 == 0:  # the pieces on their own, for where the time goes
            obs_cells[0], obs_cells[1] = c, pc
            loaded[1] = bool(i & 1)
            t1 = time.perf_counter()
            obs = encoder.build(obs_cells, loaded, service, 5)
            t2 = time.perf_counter()
            h.actor.act(obs)
            t3 = time.perf_counter()
            h.core.pose.on_fix(fix, h.t + 0.001)
            t4 = time.perf_counter()
            parts["encode"].append((t2 - t1) * 1e6)
            parts["actor"].append((t3 - t2) * 1e6)
            parts["fix_update"].append((t4 - t3) * 1e6)
    r = percentiles(ref)
    reference = {"p50": r["p50"], "p99": r["p99"], "what": REFERENCE_WHAT,
                 "decision_p99_over_reference_p99": round(float(np.percentile(out, 99) / np.percentile(ref, 99)), 2)}
    return {**percentiles(out), "ticks_without_a_decision": skipped, "reference": reference,
            "parts_p50_us": {k: round(float(np.median(v)), 1) for k, v in parts.items()}}


def decision_bytecodes(site: Site, model: Path, decisions: int = 300, seed: int = 0, top: int = 12) -> dict[str, Any]:
    """Bytecodes executed per decision (the timed decision's code path: fix update + deciding tick), counted
    with ``sys.settrace`` opcode events over ``decisions`` decisions after as many untimed ones; with the
    ``top`` functions that execute most of them."""
    h = _Harness(site, model, 2 * decisions, seed)
    for i in range(decisions):
        h.decide(h.prepare(i)[0])
    counts: collections.Counter[tuple[str, int, str]] = collections.Counter()

    def count(frame: Any, event: str, _arg: Any) -> Any:
        if event == "opcode":
            co = frame.f_code
            counts[(co.co_filename, co.co_firstlineno, co.co_name)] += 1
        return count

    def enter(frame: Any, _event: str, _arg: Any) -> Any:
        frame.f_trace_opcodes, frame.f_trace_lines = True, False
        return count

    for i in range(decisions, 2 * decisions):
        fix = h.prepare(i)[0]
        sys.settrace(enter)
        try:
            h.core.on_message(fix, h.t)
            h.core.tick(h.t)
        finally:
            sys.settrace(None)
    total = sum(counts.values())
    def where(f: str) -> str:  # package/module.py, or "<string>" for code generated at run time (dataclass inits)
        return f"{Path(f).parent.name}/{Path(f).name}" if Path(f).parent.name else f

    by_function = [{"function": f"{where(f)}:{line} {name}", "per_decision": round(n / decisions, 1)}
                   for (f, line, name), n in counts.most_common(top)]
    return {"per_decision": round(total / decisions, 1), "n": decisions, "by_function": by_function,
            "python": sys.version.split()[0],
            "what": "bytecodes the interpreter executes per decision (sys.settrace opcode events): load-independent"}


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def actor_after_gaps(actor: OnnxActor, gaps_ms: tuple[float, ...] = (0.1, 1.0, 20.0), n: int = 100) -> dict[str, float]:
    """p50 of one actor run right after a busy spin of each gap (µs): how soon this machine loses what was warm.
    The spin keeps the core busy, so what the gap costs is not the idle state's."""
    x = np.zeros(actor.obs_dim, dtype=np.float32)
    out = {}
    for gap in gaps_ms:
        us = np.empty(n)
        for i in range(n):
            actor.act(x)
            _spin(gap / 1e3)
            t0 = time.perf_counter()
            actor.act(x)
            us[i] = (time.perf_counter() - t0) * 1e6
        out[f"{gap:g}ms"] = round(float(np.median(us)), 1)
    return out


def paced_latency(site: Site, model: Path, decisions: int = 300, idle_ticks: int = 4, seed: int = 0,
                  decision_spin_ms: float = DECISION_SPIN_MS) -> dict[str, Any]:
    """The same decision taken as the runtime's loop takes it: after ``idle_ticks`` control periods of sleeping
    and steering, and a period's wait, a decision rehearsed in each period's polled margin (the runtime's
    default; the wait before the decision polled for ``decision_spin_ms``, as the loop polls before a tick it
    foresees deciding). Every other decision is taken without it (``--no-rehearsal``: ``without_rehearsal``), so
    the two share the machine's phases. The same-run baseline is the reference loop timed after one period asleep
    (cold) and right after it (warm), so the machine's own cost of coming back from idle shows beside the
    decision's; and the host's steal meanwhile."""
    h = _Harness(site, model, 2 * decisions, seed, decision_spin_ms)
    out = {True: np.empty(decisions), False: np.empty(decisions)}
    cold = np.empty(decisions)
    warm = np.empty(decisions)
    split = DecisionSplit()  # where the rehearsed decisions' time went
    with StealMeter() as steal:  # in the host's busy phases no margin is enough
        for i in range(2 * decisions):
            rehearsed = i % 2 == 0
            for _ in range(idle_ticks):
                h.idle_tick(rehearsed)
            fix, _, _ = h.prepare(i)  # before the wait, as the runtime's inputs are in before its margin
            h.wait_period(rehearsed, h.t)  # a decision is due at the tick (forced): foreseen, as the loop foresees
            out[rehearsed][i // 2], _ = h.decide(fix, split if rehearsed else None)
            if rehearsed:
                time.sleep(CONTROL_PERIOD_S)
                cold[i // 2] = _timed_reference()
                warm[i // 2] = _timed_reference()
    c, w = percentiles(cold), percentiles(warm)
    without = percentiles(out[False])
    return {**percentiles(out[True]), "idle_ticks": idle_ticks,
            "without_rehearsal": {k: without[k] for k in ("p50", "p99", "p99.9", "max")},
            "rehearsals": h.rehearsal.rehearsals,
            "split_us": split.summary(),
            "decision_spin_ms": round(h.decision_spin_s * 1e3, 3), "foreseen_waits": h.foreseen,
            "host_steal_percent": steal.percent,
            "reference_after_idle": {"p50": c["p50"], "p99": c["p99"]},
            "reference_warm": {"p50": w["p50"], "p99": w["p99"]},
            "actor_after_busy_gap_p50_us": actor_after_gaps(h.actor),
            "what": f"one decision after {idle_ticks} control periods asleep and steering, and a period's wait, "
                    f"as in the runtime's loop ({SPIN_S * 1e3:g} ms polled at each period's end, "
                    f"{h.decision_spin_s * 1e3:g} ms before a tick foreseen to decide, a decision rehearsed there)"}


def rehearsal_memory(site: Site, model: Path, rehearsals: int, warm: int = 2000) -> dict[str, Any]:
    """Resident MB of this process after ``warm`` rehearsals, and its growth after each quarter of ``rehearsals``
    more: what a runtime's understudy holds once it has run for hours (a ring fills, the heap settles)."""
    rehearsal = Rehearsal(site, 0, OnnxActor(model), DriveProfile(site, speedup=6.0))
    for _ in range(warm):
        rehearsal.run()
    base = memory_mb()["rss"]
    growth, quarter = [], max(1, rehearsals // 4)
    for done in range(quarter, rehearsals + 1, quarter):
        for _ in range(quarter):
            rehearsal.run()
        growth.append({"rehearsals": warm + done, "grown_mb": round(memory_mb()["rss"] - base, 2)})
    return {"rss_mb_after_warm": round(base, 1), "growth": growth}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.decision_latency", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="an exported actor (truck 0 of the site)")
    p.add_argument("--site", default="default", help="site name or YAML path (default: default)")
    p.add_argument("--decisions", type=int, default=10_000, help="decisions to time (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the walk over the map (default 0)")
    p.add_argument("--paced", type=int, default=0, metavar="N",
                   help="also time N decisions paced like the runtime's loop (default 0: none)")
    p.add_argument("--idle-ticks", type=int, default=4, metavar="K",
                   help="control periods between paced decisions (default 4)")
    p.add_argument("--decision-spin-ms", type=float, default=DECISION_SPIN_MS, metavar="MS",
                   help="the polled margin before a paced decision, as the runtime's --decision-spin-ms "
                   f"(default {DECISION_SPIN_MS:g}; {SPIN_S * 1e3:g} or less: the ordinary margin)")
    p.add_argument("--bytecodes", type=int, default=0, metavar="N",
                   help="also count the bytecodes executed per decision over N decisions (default 0: none)")
    p.add_argument("--rehearsal-memory", type=int, default=0, metavar="N",
                   help="also report how much the process grows over N rehearsals in a row (default 0: not)")
    args = p.parse_args(argv)
    if args.decisions < 1 or min(args.paced, args.idle_ticks, args.bytecodes, args.rehearsal_memory) < 0:
        p.error("--decisions must be at least 1, --paced, --idle-ticks, --bytecodes and --rehearsal-memory "
                "at least 0")
    if not 0.0 <= args.decision_spin_ms <= CONTROL_PERIOD_S * 1e3:
        p.error(f"--decision-spin-ms: must be in 0..{CONTROL_PERIOD_S * 1e3:g} (one control period)")
    try:
        site = load_site(args.site)
        result = decision_latency(site, args.model, args.decisions, args.seed)
        if args.paced > 0:
            result["paced"] = paced_latency(site, args.model, args.paced, args.idle_ticks, args.seed,
                                            args.decision_spin_ms)
        if args.bytecodes > 0:
            result["bytecodes"] = decision_bytecodes(site, args.model, args.bytecodes, args.seed)
        if args.rehearsal_memory > 0:
            result["rehearsal_memory"] = rehearsal_memory(site, args.model, args.rehearsal_memory)
    except CoophaulError as exc:
        print(f"decision_latency: error: {exc}", file=sys.stderr)
        return 2
    # what this process holds beyond a truck's runtime, the bench's own package aside: must be empty
    result["trainer_side_modules_loaded"] = [m for m in forbidden_modules_loaded() if m != "tools"]
    result["decision_path"] = decision_path()  # compiled in a truck's install (setup.py), else interpreted
    result["python"] = sys.executable
    json.dump(result, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
