"""The league: every method on every site of a suite, and a leaderboard against the rules and the limit.

Methods: the study's four setups, independent DDPG and centralised MADDPG (each ``swarms`` swarms, seeds
``0..swarms-1``, trained as ``coophaul train`` trains them, resumed where a run was cut off), the rules
(greedy, queue-aware, reroute: deterministic, one test episode), random (``swarms`` seeded episodes), and
the optimum or its bounds (recorded, or solved here). A method's result on a site is its finish rate over
swarms and the median test steps of its finishing swarms with a 95 % bootstrap interval, as a ratio to
the optimum (to both bounds where only bounds are known) and to the best rule. The winner of a site is
the method with the fewest median steps among those that finish at least :data:`WIN_FINISH_RATE` of
their swarms (the limit itself does not compete).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from onboard.contract.site import load_site
from trainer.baselines.dispatch import random_policy
from trainer.env.task import TaskConfig
from trainer.planning.bounds import rule_steps, site_limit
from trainer.planning.suite import HARD_SUITE, recorded_limit
from trainer.reproduce import LEARNED_BASELINES, SETUPS, Setup, check_reusable, train_setup
from trainer.rollout import run_episodes
from trainer.stats import bootstrap_ci

SUITES = {"hard": HARD_SUITE}
WIN_FINISH_RATE = 0.9


def site_dir(site: str) -> str:
    """A site's folder name in the league's output: its file stem (a shipped name is its own)."""
    return Path(site).stem


def _row(steps: list[int | None], kind: str, lower: int | None, upper: int | None, rule: int | None) -> dict:
    done = np.asarray([s for s in steps if s is not None], dtype=np.float64)
    median = float(np.median(done)) if done.size else None
    lo, hi = bootstrap_ci(done, "median") if done.size else (None, None)

    def ratio(x: float | None, ref: int | None) -> float | None:
        return round(x / ref, 3) if x is not None and ref else None

    return {"kind": kind, "swarms": len(steps), "finished": int(done.size),
            "finish_rate": done.size / len(steps) if steps else 0.0, "median_steps": median,
            "median_ci95": [lo, hi], "vs_upper_bound": ratio(median, upper), "vs_lower_bound": ratio(median, lower),
            "vs_best_rule": ratio(median, rule), "test_steps": steps}


def site_league(site: str, swarms: int, out: Path, overrides: dict[str, Any], setups: tuple[Setup, ...],
                quiet: bool, runner: Callable[..., dict] | None, limit_seconds: float) -> dict:
    s = load_site(site)
    config = TaskConfig(site=site)
    limit = recorded_limit(s)
    if limit is None:
        limit = site_limit(site, time_limit_s=limit_seconds)
    lower, upper = limit["lower_bound"], limit["upper_bound"]
    rules, best, plan = rule_steps(s, config)
    best_steps = len(plan) if plan else None
    rows: dict[str, dict] = {}
    for setup in setups:
        trained = train_setup(setup, swarms, out, {**overrides, "site": site}, quiet, runner)
        rows[setup.name] = {**_row([sw["test_steps"] for sw in trained["results"]["swarms"]], "learned", lower,
                                   upper, best_steps), "seconds": round(trained["seconds"], 1)}
    for name, steps in rules.items():
        rows[name] = _row([steps], "rule", lower, upper, best_steps)
    rand = run_episodes(config, random_policy(s, seed=0), batch=swarms, seed=0)
    rows["random"] = _row([None if x < 0 else int(x) for x in rand], "random", lower, upper, best_steps)
    contenders = {k: r for k, r in rows.items() if r["finish_rate"] >= WIN_FINISH_RATE and r["median_steps"]}
    winner = min(contenders, key=lambda k: (contenders[k]["median_steps"], -contenders[k]["finish_rate"]),
                 default=None)
    return {"site": site, "name": s.name, "trucks": s.n_trucks, "cells": s.graph.n_cells,
            "method": limit["method"], "lower_bound": lower, "upper_bound": upper, "best_rule": best,
            "best_rule_steps": best_steps, "winner": winner, "rows": rows}


def league(sites: tuple[str, ...], swarms: int, out: Path, overrides: dict[str, Any] | None = None,
           setups: tuple[Setup, ...] = SETUPS + LEARNED_BASELINES, quiet: bool = False,
           runner: Callable[..., dict] | None = None, limit_seconds: float = 120.0,
           say: Callable[[str], None] | None = None) -> dict:
    """Train and test every method on every site; write ``league.json``, ``LEADERBOARD.md``, ``leaderboard.png``.

    A site's runs live in ``out/<site>/<setup>``; a rerun reuses finished runs and resumes cut-off ones.
    """
    overrides = overrides or {}
    for site in sites:  # refuse a mismatched --out before anything trains
        check_reusable(setups, swarms, out / site_dir(site), {**overrides, "site": site})
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for site in sites:
        if say:
            say(f"{site}: training {len(setups)} setups x {swarms} swarms, then the rules and random")
        results.append(site_league(site, swarms, out / site_dir(site), overrides, setups, quiet, runner,
                                   limit_seconds))
    report = {"swarms": swarms, "overrides": overrides, "win_finish_rate": WIN_FINISH_RATE, "sites": results}
    (out / "league.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    write_markdown(report, out / "LEADERBOARD.md")
    plot_leaderboard(report, out / "leaderboard.png")
    return report


def _fmt(x: float | None, spec: str = ".0f") -> str:
    return "—" if x is None else format(x, spec)


def write_markdown(report: dict, path: Path) -> None:
    lines = [f"# League: {report['swarms']} swarms per learned setup", "",
             f"Median test steps of the finishing swarms (95 % bootstrap CI); ratios of the median to the "
             f"optimum (or to the upper / lower bound) and to the best rule. Winner: the fewest median steps "
             f"among methods finishing at least {report['win_finish_rate']:.0%} of their swarms.", ""]
    for site in report["sites"]:
        exact = site["lower_bound"] == site["upper_bound"]
        limit = f"optimum {site['upper_bound']}" if exact else f"bounds {site['lower_bound']}-{site['upper_bound']}"
        lines += [f"## {site['name']} ({site['trucks']} trucks, {site['cells']} cells; {limit} by "
                  f"{site['method']}; best rule {site['best_rule']} {site['best_rule_steps']})", "",
                  "| method | finished | median steps | 95 % CI | vs optimum / upper | vs lower | vs best rule |",
                  "| --- | ---: | ---: | --- | ---: | ---: | ---: |"]
        for name, r in site["rows"].items():
            mark = " **(winner)**" if name == site["winner"] else ""
            ci = r["median_ci95"]
            lines.append(f"| {name}{mark} | {r['finished']}/{r['swarms']} | {_fmt(r['median_steps'], '.1f')} | "
                         f"{_fmt(ci[0], '.1f')}–{_fmt(ci[1], '.1f')} | {_fmt(r['vs_upper_bound'], '.3f')} | "
                         f"{_fmt(r['vs_lower_bound'], '.3f')} | {_fmt(r['vs_best_rule'], '.3f')} |")
        lines.append("")
    path.write_text("\n".join(lines))


def plot_leaderboard(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sites = report["sites"]
    fig, axes = plt.subplots(1, len(sites), figsize=(4.5 * len(sites), 4), squeeze=False)
    for ax, site in zip(axes[0], sites, strict=True):
        names = list(site["rows"])
        med = [site["rows"][n]["median_steps"] or np.nan for n in names]
        lo = [med[i] - (site["rows"][n]["median_ci95"][0] or med[i]) for i, n in enumerate(names)]
        hi = [(site["rows"][n]["median_ci95"][1] or med[i]) - med[i] for i, n in enumerate(names)]
        colors = ["tab:green" if n == site["winner"] else "tab:blue" for n in names]
        ax.barh(names, med, xerr=[lo, hi], color=colors)
        for i, n in enumerate(names):  # how many finished: a median of few finishers is worth less
            row = site["rows"][n]
            ax.annotate(f"{row['finished']}/{row['swarms']}", (0, i), xytext=(3, 0), textcoords="offset points",
                        va="center", fontsize=7, color="white" if row["finished"] else "black")
        ax.axvline(site["upper_bound"], color="k", ls="--", label="optimum / upper bound")
        if site["lower_bound"] != site["upper_bound"]:
            ax.axvline(site["lower_bound"], color="grey", ls=":", label="lower bound")
        if site["best_rule_steps"]:
            ax.axvline(site["best_rule_steps"], color="tab:red", ls="-.", label="best rule")
        ax.set_title(site["name"])
        ax.set_xlabel("median test steps of finishers (on the bar: finished)", fontsize=8)
        ax.invert_yaxis()
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
