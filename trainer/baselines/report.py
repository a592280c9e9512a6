"""Baselines next to the exact optimum: is cooperation worth learning on a site?"""

from __future__ import annotations

import numpy as np

from onboard.contract.site import load_site
from trainer.baselines.dispatch import POLICIES as SIMPLE
from trainer.baselines.fleet import FLEET_POLICIES
from trainer.env.task import TaskConfig
from trainer.planning.optimal import solve
from trainer.rollout import run_episodes

RULES = ("greedy", "queue-aware", "reroute")  # the rules a learned swarm must beat; the best of them is the bar
POLICIES = {"greedy": SIMPLE["greedy"], **FLEET_POLICIES, **{k: v for k, v in SIMPLE.items() if k != "greedy"}}


def baseline_report(site: str = "default", random_episodes: int = 64, seed: int = 0) -> dict:
    """Test steps of every baseline and the optimum (an unfinished episode has steps ``None``)."""
    config = TaskConfig(site=site)
    s = load_site(site)
    limit = s.task.test_step_limit
    out: dict = {"site": s.name, "test_step_limit": limit, "baselines": {}}
    for name, make in POLICIES.items():
        batch = random_episodes if name == "random" else 1
        steps = run_episodes(config, make(s), batch=batch, seed=seed)
        finished = steps[steps >= 0]
        out["baselines"][name] = {
            "episodes": batch,
            "finish_rate": float(finished.size / batch),
            "test_steps": int(np.median(finished)) if finished.size else None,
            "test_score": int(limit - np.median(finished)) if finished.size else None,
        }
    greedy = out["baselines"]["greedy"]["test_steps"]
    opt = solve(config, upper_bound=greedy)
    out.update(optimal_steps=opt.optimal_steps, exact=opt.exact)
    if not opt.exact:
        out.update(lower_bound=opt.lower_bound, upper_bound=opt.upper_bound)
    best = opt.optimal_steps or opt.lower_bound
    for b in out["baselines"].values():
        b["vs_optimal"] = round(b["test_steps"] / best, 3) if b["test_steps"] else None
    return out
