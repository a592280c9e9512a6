"""Decision latency of the onboard runtime, timed in a process that holds only what a truck holds.

``python -m tools.bench.decision_latency --model truck_0.onnx --site default --decisions 10000``
prints one JSON object. :mod:`tools.bench.onboard_bench` runs it as a subprocess, so that the
figure is taken in an interpreter that has imported the onboard runtime and nothing else (no
torch, whose import the bench's own export needs, and whose heap a collection would walk).

The decision timed is the runtime's real code path: a position fix into the pose filter (EKF
predict + gated update), then one :meth:`~onboard.runtime.TruckRuntime.tick` that takes a
decision (map-matching, peer estimates, the observation built in place, the ONNX actor on one
thread, the capacity hold, pure pursuit, the safety check). Each decision is taken at a new cell
of a random walk over the map, with the peer somewhere else, so the observations vary.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard.drive_profile import DriveProfile
from onboard.messages import FirmwareStatus, PositionFix, TruckState
from onboard.observation import TruckObservation
from onboard.policy import OnnxActor
from onboard.runtime import TruckRuntime
from onboard.runtime_stats import forbidden_modules_loaded, settle_heap
from onboard.site import Site, load_site
from onboard.task_belief import TaskBelief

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


def decision_latency(site: Site, model: Path, decisions: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """Per-decision wall time (µs) of fix update + a deciding tick, over ``decisions`` decisions."""
    actor = OnnxActor(model)
    core = TruckRuntime(site, 0, actor, DriveProfile(site, speedup=8.0))
    rng = np.random.default_rng(seed)
    g = site.graph
    xy = g.cell_xy * site.scale_m
    # a walk over the map's cells, the peer somewhere else, so decisions see varied observations
    walk = rng.integers(0, g.n_cells, size=decisions + 64)
    t = 100.0
    for _ in range(20):  # bring it up: firmware armed, pose fixed, peer heard
        t += 0.02
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(PositionFix(0, float(xy[walk[0], 0]), float(xy[walk[0], 1]), 0.03), t)
        core.on_message(TruckState(1, float(xy[walk[1], 0]), float(xy[walk[1], 1]), 0.0, 0.0, int(walk[1]), False,
                                   False, 0, 0), t)
        core.tick(t)
    settle_heap()  # as the runtime process does before its loop
    out = np.empty(decisions)
    ref = np.empty(decisions)
    skipped = 0  # a tick whose fix map-matched off the map: timed, but it took no decision
    parts = {"fix_update": [], "encode": [], "actor": []}
    obs_cells = [0] * site.n_trucks
    loaded = [False] * site.n_trucks
    service = [False] * site.n_trucks
    encoder = TruckObservation(0, site.n_trucks, g.n_cells, site.task.target_loads)
    for i in range(decisions):
        c, pc = int(walk[i + 2]), int(walk[i + 3])
        t += 0.02
        # the truck "is" at cell c (fix and map-match agree), so each decision is taken somewhere new
        core.pose.reset(t - 0.001, float(xy[c, 0]), float(xy[c, 1]), 0.0, sigma_xy_m=0.02, sigma_heading_rad=0.05)
        core.matcher.reset(c)
        core.on_message(FirmwareStatus(0, True, False, 0.0, 0.0, 7.4), t)
        core.on_message(TruckState(1, float(xy[pc, 0]), float(xy[pc, 1]), 0.0, 0.0, pc, bool(i & 1), False, 0, 0), t)
        fix = PositionFix(0, float(xy[c, 0]) + 0.01, float(xy[c, 1]), 0.03)
        core.task = TaskBelief()  # teleporting would otherwise "deliver" loads and end the task
        core.force_decision()
        t0 = time.perf_counter()
        core.on_message(fix, t)
        decided = core.tick(t).decided
        out[i] = (time.perf_counter() - t0) * 1e6
        skipped += not decided
        t0 = time.perf_counter()
        reference_work()
        ref[i] = (time.perf_counter() - t0) * 1e6
        if i % 10 == 0:  # the pieces on their own, for where the time goes
            obs_cells[0], obs_cells[1] = c, pc
            loaded[1] = bool(i & 1)
            t1 = time.perf_counter()
            obs = encoder.build(obs_cells, loaded, service, 5)
            t2 = time.perf_counter()
            actor.act(obs)
            t3 = time.perf_counter()
            core.pose.on_fix(fix, t + 0.001)
            t4 = time.perf_counter()
            parts["encode"].append((t2 - t1) * 1e6)
            parts["actor"].append((t3 - t2) * 1e6)
            parts["fix_update"].append((t4 - t3) * 1e6)
    r = percentiles(ref)
    reference = {"p50": r["p50"], "p99": r["p99"], "what": REFERENCE_WHAT,
                 "decision_p99_over_reference_p99": round(float(np.percentile(out, 99) / np.percentile(ref, 99)), 2)}
    return {**percentiles(out), "ticks_without_a_decision": skipped, "reference": reference,
            "parts_p50_us": {k: round(float(np.median(v)), 1) for k, v in parts.items()}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.decision_latency", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="an exported actor (truck 0 of the site)")
    p.add_argument("--site", default="default", help="site name or YAML path (default: default)")
    p.add_argument("--decisions", type=int, default=10_000, help="decisions to time (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the walk over the map (default 0)")
    args = p.parse_args(argv)
    result = decision_latency(load_site(args.site), args.model, args.decisions, args.seed)
    # what this process holds beyond a truck's runtime, the bench's own package aside: must be empty
    result["trainer_side_modules_loaded"] = [m for m in forbidden_modules_loaded() if m != "tools"]
    json.dump(result, sys.stdout)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
