"""The study's Tables 1-2 and Figures 5-8, reproduced on the default site with the baselines.

Each learned setup trains ``swarms`` independent swarms (seeds 0..swarms-1,
batched) and tests each greedily on the test task. The report puts our figures
next to the study's and says, claim by claim, where they agree.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.contract.site import load_site
from onboard.errors import CoophaulError
from trainer.baselines.dispatch import greedy_policy, random_policy
from trainer.checkpoint import CheckpointError
from trainer.config import load_config
from trainer.env.task import TaskConfig
from trainer.planning.optimal import solve
from trainer.rollout import run_episodes
from trainer.stats import summarise
from trainer.train import SwarmTrainer


@dataclass(frozen=True)
class Setup:
    name: str
    table: str
    study_finish: float | None  # % of all swarms that finished the test (study)
    study_high: float | None  # % of finished swarms with test score > 100 (study)
    label: str


SETUPS = (
    Setup("expectation-fee0.6", "Table 1", 25.5, 0.0, "expectation belief, fee 0.6 (Fig. 5)"),
    Setup("maximum-fee0.6", "Table 1", 12.6, 20.8, "maximum belief, fee 0.6 (Fig. 6)"),
    Setup("maximum-fee0", "Table 2", 31.1, 53.1, "maximum belief, no fee (Fig. 7)"),
    Setup("maximum-fee1", "Table 2", 13.7, 0.0, "maximum belief, fee 1 (Fig. 8)"),
)
LEARNED_BASELINES = (
    Setup("iddpg", "baseline", None, None, "independent DDPG (no partner network)"),
    Setup("maddpg-central", "baseline", None, None, "centralised-critic MADDPG (Lowe et al. 2017)"),
)


def _scores(results: dict) -> list[int | None]:
    return [s["test_score"] for s in results["swarms"]]


# the study's comparisons (see claims) and the setups each needs
COMPARISONS = (
    ("expectation vs maximum belief at fee 0.6", ("expectation-fee0.6", "maximum-fee0.6")),
    ("no fee vs fee 1 with the maximum belief", ("maximum-fee0", "maximum-fee1")),
    ("the most cooperative setup", ("expectation-fee0.6", "maximum-fee0.6", "maximum-fee0", "maximum-fee1")),
)
AGAIN = "pass the --swarms and --set it was made with to reuse it, or choose a new --out"


def check_reusable(setups: tuple[Setup, ...], swarms: int, out: Path, overrides: dict[str, Any]) -> None:
    """Refuse, before anything is trained, an ``out`` whose setups were trained with other ``--swarms`` or
    ``--set`` (reproduce resumes or reuses what is there, so it must be the same run)."""
    for setup in setups:
        run = out / setup.name
        top = run / "run.json"
        metas = [top] if top.is_file() else sorted(run.glob("groups/*/run.json"))  # a --dask run not merged yet
        cfg = load_config(setup.name, **overrides)
        digest = cfg.digest()
        digests = {digest, cfg.model_copy(update={"threads": 1}).digest()}  # --dask trains with one thread
        for path in metas:
            try:
                meta = json.loads(path.read_text())
            except (ValueError, OSError):
                raise CoophaulError(f"--out: {path}: not readable JSON; {AGAIN}") from None
            if not isinstance(meta, dict):
                raise CoophaulError(f"--out: {path}: not a run's run.json; {AGAIN}")
            if path == top and meta.get("seeds") != list(range(swarms)):
                raise CoophaulError(f"--out: {run} was trained with other --swarms (seeds {meta.get('seeds')}, this "
                                    f"run {list(range(swarms))}); {AGAIN}")
            if meta.get("config_digest") not in digests:
                raise CoophaulError(f"--out: {run} was trained with another config (other --set: config digest "
                                    f"{meta.get('config_digest')}, this run {digest}); {AGAIN}")


def train_setup(setup: Setup, swarms: int, out: Path, overrides: dict[str, Any], quiet: bool,
                runner: Callable[..., dict] | None = None) -> dict:
    cfg = load_config(setup.name, **overrides)
    seeds = list(range(swarms))
    started = time.perf_counter()
    try:
        if runner is not None:
            results = runner(cfg, seeds, out / setup.name)
        else:
            results = SwarmTrainer(cfg, seeds, out / setup.name, quiet=quiet).run(resume=True)
    except CheckpointError as exc:  # what check_reusable cannot see (a --dask group's seeds)
        if "mismatch" not in str(exc):
            raise
        raise CheckpointError(f"{exc}; --out {out} holds {setup.name} trained otherwise: {AGAIN}") from None
    return {"results": results, "seconds": time.perf_counter() - started}


def reproduce(swarms: int, out: Path, overrides: dict[str, Any] | None = None, quiet: bool = False,
              setups: tuple[Setup, ...] = SETUPS + LEARNED_BASELINES,
              runner: Callable[..., dict] | None = None) -> dict:
    overrides = overrides or {}
    check_reusable(setups, swarms, out, overrides)
    out.mkdir(parents=True, exist_ok=True)
    site = load_site("default")
    optimum = solve(TaskConfig()).optimal_steps
    limit = site.task.test_step_limit
    rows: dict[str, dict] = {}
    for setup in setups:
        trained = train_setup(setup, swarms, out, overrides, quiet, runner)
        rows[setup.name] = {
            "setup": setup.__dict__,
            "seconds": round(trained["seconds"], 1),
            **summarise(_scores(trained["results"])),
            "test_steps": [s["test_steps"] for s in trained["results"]["swarms"]],
        }
    greedy = int(run_episodes(TaskConfig(), greedy_policy(site))[0])
    rand = run_episodes(TaskConfig(), random_policy(site, seed=0), batch=swarms, seed=0)
    fixed = {
        "greedy": [None if greedy < 0 else limit - greedy] * swarms,  # deterministic: every "swarm" alike
        "random": [None if s < 0 else limit - int(s) for s in rand],
        "optimum": [limit - optimum] * swarms,
    }
    for name, scores in fixed.items():
        rows[name] = {
            "setup": {"name": name, "table": "baseline", "label": name, "study_finish": None, "study_high": None},
            **summarise(scores),
        }
    report = {"swarms": swarms, "site": site.name, "optimal_steps": optimum, "greedy_steps": greedy,
              "overrides": overrides, "rows": rows, "claims": claims(rows)}
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float))
    write_markdown(report, out / "REPORT.md")
    plot_transitions(out, setups)
    plot_summary(report, out / "summary.png")
    return report


def claims(rows: dict[str, dict]) -> list[dict]:
    """The study's conclusions, each checked against our numbers."""
    out = []

    def check(text: str, ok: bool | None, detail: str) -> None:
        out.append({"claim": text, "agrees": ok, "ours": detail})

    r = rows
    if {"expectation-fee0.6", "maximum-fee0.6"} <= set(r):
        e, m = r["expectation-fee0.6"], r["maximum-fee0.6"]
        check("At fee 0.6 the maximum belief gives more high-score (>100) swarms than the expectation belief",
              m["high_score_rate_of_all"] > e["high_score_rate_of_all"],
              f"{m['high_score_rate_of_all']:.0%} vs {e['high_score_rate_of_all']:.0%} of all swarms")
        check("At fee 0.6 the expectation belief finishes more often than the maximum belief (25.5 % vs 12.6 %)",
              e["finish_rate"] > m["finish_rate"], f"{e['finish_rate']:.0%} vs {m['finish_rate']:.0%}")
    if {"maximum-fee0", "maximum-fee1"} <= set(r):
        z, o = r["maximum-fee0"], r["maximum-fee1"]
        check("With the maximum belief, no fee finishes more often than fee 1 (31.1 % vs 13.7 %)",
              z["finish_rate"] > o["finish_rate"], f"{z['finish_rate']:.0%} vs {o['finish_rate']:.0%}")
        check("With the maximum belief, no fee gives more high-score swarms than fee 1 (53.1 % vs 0 %)",
              z["high_score_rate_of_all"] > o["high_score_rate_of_all"],
              f"{z['high_score_rate_of_all']:.0%} vs {o['high_score_rate_of_all']:.0%} of all swarms")
    learned = [n for n in ("expectation-fee0.6", "maximum-fee0.6", "maximum-fee0", "maximum-fee1") if n in r]
    if len(learned) == 4:
        best = max(learned, key=lambda n: (r[n]["iqm_score"], r[n]["finish_rate"]))
        check("The maximum belief with no fee is the most cooperative setup", best == "maximum-fee0",
              f"best by IQM test score: {best}")
    return out


def _fmt_pct(x: float | None) -> str:
    return "—" if x is None else f"{x:.1f} %"


def write_markdown(report: dict, path: Path) -> None:
    rows = report["rows"]
    lines = [
        f"# Study Tables 1–2 reproduced ({report['swarms']} swarms per setup, site {report['site']})",
        "",
        f"Exact optimum {report['optimal_steps']} steps (test score {200 - report['optimal_steps']}); "
        f"greedy dispatcher {report['greedy_steps']} steps. Unfinished swarms count as score 0 in the median "
        "and IQM; 95 % intervals are stratified-bootstrap (2000 resamples of swarms within each setup). "
        "'High score' is a test score > 100, as a share of the *finished* swarms (the study's form) and of all.",
        "",
        "| setup | table | swarms | finished | study finished | high score (of finished) | study high score | "
        "high score (of all) | median score [95 % CI] | IQM score [95 % CI] | train time |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|---|---:|",
    ]
    for name, r in rows.items():
        s = r["setup"]
        lines.append(
            f"| {name} | {s['table']} | {r['swarms']} | {100 * r['finish_rate']:.1f} % | "
            f"{_fmt_pct(s['study_finish'])} | {100 * r['high_score_rate_of_finished']:.1f} % | "
            f"{_fmt_pct(s['study_high'])} | {100 * r['high_score_rate_of_all']:.1f} % | "
            f"{r['median_score']:.0f} [{r['median_ci95'][0]:.0f}, {r['median_ci95'][1]:.0f}] | "
            f"{r['iqm_score']:.1f} [{r['iqm_ci95'][0]:.1f}, {r['iqm_ci95'][1]:.1f}] | "
            f"{r.get('seconds', 0):.0f} s |"
        )
    lines += ["", "## Where we agree with the study, and where not", ""]
    for c in report["claims"]:
        mark = "agrees" if c["agrees"] else "does not agree"
        lines.append(f"- {c['claim']}: **{mark}** ({c['ours']}).")
    skipped = [(what, [n for n in needs if n not in rows]) for what, needs in COMPARISONS]
    skipped = [(what, missing) for what, missing in skipped if missing]
    for what, missing in skipped:
        lines.append(f"- Not compared: {what} (not run here: {', '.join(missing)}).")
    if skipped:
        lines += ["", "Setups already trained in this --out are reused: rerun with every setup wanted (no --only, "
                  "or an --only for each) to add these comparisons."]
    lines += [
        "",
        "Figures: `transitions-<setup>.png` (learning-score and test-score transitions over episodes, like the "
        "study's Figures 5–8), `summary.png` (finish and high-score rates next to the study's).",
    ]
    path.write_text("\n".join(lines) + "\n")


def _read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def plot_transitions(out: Path, setups: tuple[Setup, ...]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for setup in setups:
        rows = _read_metrics(out / setup.name / "metrics.csv")
        if not rows:
            continue
        fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
        ep = np.asarray([int(r["episodes"]) for r in rows])
        ls = np.asarray([float(r["learning_score"]) if r["learning_score"] else np.nan for r in rows])
        ts = np.asarray([float(r["test_score"]) if r["test_score"] else np.nan for r in rows])
        a.scatter(ep, ls, s=6, alpha=0.4)
        a.set(title=f"(a) learning score transition — {setup.label}", xlabel="learning episodes",
              ylabel="learning score (10000 - TL)")
        b.scatter(ep, ts, s=6, alpha=0.4, color="#d62728")
        b.axhline(100, color="grey", lw=0.8, ls="--")
        b.set(title="(b) test score transition", xlabel="learning episodes", ylabel="test score (200 - TS)",
              ylim=(0, 200))
        fig.tight_layout()
        fig.savefig(out / f"transitions-{setup.name}.png", dpi=110)
        plt.close(fig)


def plot_summary(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, r in report["rows"].items() if r["setup"]["table"] != "baseline" or n in ("iddpg",
                                                                                                  "maddpg-central")]
    rows = [report["rows"][n] for n in names]
    x = np.arange(len(names))
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.5))
    a.bar(x - 0.2, [100 * r["finish_rate"] for r in rows], 0.4, label="ours")
    a.bar(x + 0.2, [r["setup"]["study_finish"] or 0 for r in rows], 0.4, label="study")
    a.set(title="swarms that finished the test (%)", xticks=x, xticklabels=names, ylim=(0, 105))
    b.bar(x - 0.2, [100 * r["high_score_rate_of_finished"] for r in rows], 0.4, label="ours")
    b.bar(x + 0.2, [r["setup"]["study_high"] or 0 for r in rows], 0.4, label="study")
    b.set(title="high score (>100), % of finished swarms", xticks=x, xticklabels=names, ylim=(0, 105))
    for ax in (a, b):
        ax.tick_params(axis="x", rotation=25)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
