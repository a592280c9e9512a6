"""The limit of a site's test task: exact by breadth-first search where in reach, CP-SAT bounds beyond.

Also the rules' side of the comparison: the best rule's steps and plan, which hints the planner and sets
its horizon, and the hardness test of the hard-site suite (the best rule needs at least
:data:`HARD_RATIO` times the optimum, or the planner's best plan where only bounds are known).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from onboard.contract.site import Site, load_site
from trainer.baselines.report import POLICIES, RULES
from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv
from trainer.planning.optimal import lower_bound, solve

if TYPE_CHECKING:
    from trainer.planning.cpsat import Progress

HARD_RATIO = 1.15


def rule_plan(config: TaskConfig, policy: Callable[[np.ndarray], np.ndarray]) -> list[list[int]] | None:
    """The [step][truck] actions of ``policy`` on the test task's fixed start, or None if it does not finish."""
    env = VectorEnv(config.with_overrides(mode="test", start="fixed"), batch=1)
    obs = env.reset()
    plan = []
    for _ in range(env.step_limit):
        actions = np.asarray(policy(obs))
        plan.append([int(a) for a in actions[:, 0]])
        obs, _, term, _, _ = env.step(actions)
        if term[0]:
            return plan
    return None


def rule_steps(site: Site, config: TaskConfig) -> tuple[dict[str, int | None], str | None, list[list[int]] | None]:
    """Every rule's test steps (None: did not finish), the best rule's name and its plan."""
    steps: dict[str, int | None] = {}
    best, best_plan = None, None
    for name in RULES:
        plan = rule_plan(config, POLICIES[name](site))
        steps[name] = len(plan) if plan else None
        if plan and (best_plan is None or len(plan) < len(best_plan)):
            best, best_plan = name, plan
    return steps, best, best_plan


def site_limit(
    site_arg: str,
    *,
    max_states: int = 4_000_000,
    time_limit_s: float = 120.0,
    workers: int | None = None,
    progress: Progress | None = None,
    status: Callable[[str], None] | None = None,
) -> dict:
    """The optimum (``method: bfs``) or CP-SAT bounds (``method: cp-sat``) of a site, and its rules' steps."""
    site = load_site(site_arg)
    config = TaskConfig(site=site_arg)
    say = status or (lambda _: None)
    say("running the rules")
    steps, best, hint = rule_steps(site, config)
    say(f"breadth-first search (up to {max_states:,} states)")
    exact = solve(config, max_states=max_states, upper_bound=len(hint) if hint else None)
    out: dict = {"site": site.name, "sha256": site.sha256, "trucks": site.n_trucks, "cells": site.graph.n_cells,
                 "rules": steps, "best_rule": best, "best_rule_steps": len(hint) if hint else None}
    if exact.exact:
        out.update(method="bfs", optimal_steps=exact.optimal_steps, lower_bound=exact.optimal_steps,
                   upper_bound=exact.optimal_steps, gap=0.0, exact=True, plan=exact.plan,
                   states_explored=exact.states_explored, seconds=round(exact.seconds, 3), replayed=None)
    else:
        say(f"CP-SAT, {time_limit_s:g} s")
        floor = lower_bound(VectorEnv(config, batch=1))
        from trainer.planning.cpsat import plan_cpsat  # OR-Tools only where exact search gave up

        result = plan_cpsat(config, hint=hint, time_limit_s=time_limit_s, workers=workers, floor=floor,
                            progress=progress)
        out.update(result.as_json())
        out["method"] = "cp-sat"
        out["bfs_states_explored"] = exact.states_explored
    upper = out["upper_bound"]
    out["ratio_best_rule"] = round(out["best_rule_steps"] / upper, 3) if upper and out["best_rule_steps"] else None
    out["hard"] = bool(out["ratio_best_rule"] and out["ratio_best_rule"] >= HARD_RATIO)
    return out
