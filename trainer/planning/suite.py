"""The hard-site suite and the limits recorded for it.

Solving a site's limit takes seconds (BFS) to minutes (CP-SAT); the result is recorded in
``limits.json`` beside this module, keyed by site name and tied to the site's sha256. A record holds the
bounds and the plan that achieves the upper bound, so it is checked cheaply: the plan is replayed through
:class:`VectorEnv` and must finish in ``upper_bound`` steps. That alone proves the optimum is at most the
upper bound, hence a site whose best rule needs at least :data:`HARD_RATIO` times the recorded upper
bound is provably hard, whatever the lower bound.
"""

from __future__ import annotations

import json
from pathlib import Path

from onboard.contract.site import Site, load_site
from onboard.errors import CoophaulError
from trainer.env.task import TaskConfig
from trainer.planning.bounds import HARD_RATIO, rule_steps
from trainer.planning.cpsat import replay

# the shipped sites proven hard (coophaul site list shows the others)
HARD_SUITE = ("queue-3", "queue-4", "reroute-3", "bottlenecks-4", "queue-8")
LIMITS = Path(__file__).with_name("limits.json")
RECORD_FIELDS = ("method", "lower_bound", "upper_bound", "gap", "exact", "seconds", "workers", "plan")


def load_limits(path: Path = LIMITS) -> dict[str, dict]:
    if not path.is_file():
        return {}
    return json.loads(path.read_text(encoding="utf-8"))


def record_limit(result: dict, path: Path = LIMITS) -> None:
    """Keep ``result`` (of :func:`trainer.planning.bounds.site_limit`) for its site, if no tighter one is kept."""
    limits = load_limits(path)
    old = limits.get(result["site"])
    entry = {"sha256": result["sha256"], **{k: result.get(k) for k in RECORD_FIELDS}}
    if old and old["sha256"] == entry["sha256"]:
        entry["lower_bound"] = max(entry["lower_bound"], old["lower_bound"])
        if old["upper_bound"] is not None and (entry["upper_bound"] is None
                                               or old["upper_bound"] < entry["upper_bound"]):
            entry.update(upper_bound=old["upper_bound"], plan=old["plan"])
        entry["exact"] = entry["upper_bound"] is not None and entry["lower_bound"] >= entry["upper_bound"]
        ub = entry["upper_bound"]
        entry["gap"] = round((ub - entry["lower_bound"]) / ub, 4) if ub else None
    limits[result["site"]] = entry
    lines = [f"{json.dumps(name)}: {json.dumps(limits[name], sort_keys=True)}" for name in sorted(limits)]
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n", encoding="utf-8")


def recorded_limit(site: Site, limits: dict[str, dict] | None = None) -> dict | None:
    """The recorded limit of ``site``, or None where none is recorded for this very site (its sha256)."""
    entry = (limits if limits is not None else load_limits()).get(site.name)
    if entry is None or entry["sha256"] != site.sha256:
        return None
    return entry


def check_record(site_arg: str, entry: dict) -> None:
    """Raise unless the record's plan finishes ``site_arg``'s test task in exactly its upper bound."""
    steps = replay(TaskConfig(site=site_arg), entry["plan"])
    if steps != entry["upper_bound"]:
        raise CoophaulError(f"{site_arg}: the recorded plan finishes in {steps} steps, not its upper bound "
                            f"{entry['upper_bound']} (record it again: coophaul site optimal {site_arg} --record)")


def site_row(site_arg: str, limits: dict[str, dict] | None = None) -> dict:
    """One line of ``coophaul site list``: trucks, cells, rules, the recorded limit and whether it is hard."""
    site = load_site(site_arg)
    steps, best, plan = rule_steps(site, TaskConfig(site=site_arg))
    entry = recorded_limit(site, limits)
    row: dict = {"site": site_arg, "name": site.name, "trucks": site.n_trucks, "cells": site.graph.n_cells,
                 "single_lane_edges": sum(e.single_lane for e in site.edges), "rules": steps, "best_rule": best,
                 "best_rule_steps": len(plan) if plan else None}
    if entry is None:
        row.update(method=None, lower_bound=None, upper_bound=None, gap=None, ratio_best_rule=None, hard=None,
                   undecided=None)
        return row
    upper = entry["upper_bound"]
    ratio = round(len(plan) / upper, 3) if plan and upper else None
    lower = entry["lower_bound"]
    row.update(method=entry["method"], lower_bound=lower, upper_bound=upper, gap=entry["gap"],
               exact=entry["exact"], ratio_best_rule=ratio, hard=bool(ratio and ratio >= HARD_RATIO),
               # not shown hard, but the bounds leave room: the best rule needs >= 1.15x the lower bound
               undecided=bool(plan and not (ratio and ratio >= HARD_RATIO) and len(plan) >= HARD_RATIO * lower))
    return row
