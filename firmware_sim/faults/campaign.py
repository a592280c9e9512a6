"""The fault campaign: every row of a grid, in lockstep over several seeds and in the SIL over fewer, into a table.

Each finished run is appended to ``DIR/runs.jsonl`` as it ends, so a campaign that was stopped takes up where it
left off (the settings it was started with are in ``DIR/campaign.json`` and must match). The table is written as
``DIR/faults.md``, ``DIR/faults.json`` and ``DIR/faults.png``; :func:`judge` holds it against the targets.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_sim.faults.outcome import FaultRun
from firmware_sim.faults.rows import KILLS, FaultRow
from onboard.errors import CoophaulError

BRAKE_TARGET_S = 0.5
RUNS = "runs.jsonl"
SETTINGS = "campaign.json"


@dataclass(frozen=True)
class Plan:
    """What a campaign runs."""

    link: str
    rows: tuple[FaultRow, ...]
    seeds: int  # lockstep seeds per row
    sil_seeds: int  # SIL runs per row (0: none)
    lockstep: bool = True
    speedup: float = 6.0
    lockstep_timeout_s: float = 120.0
    sil_timeout_s: float = 90.0
    bundle_id: str = ""
    site: str = "default"

    def runs(self) -> list[tuple[FaultRow, str, int]]:
        out = []
        for row in self.rows:
            if self.lockstep and row.lockstep:
                out += [(row, "lockstep", s) for s in range(self.seeds)]
            out += [(row, "sil", s) for s in range(self.sil_seeds)]
        return out

    def settings(self) -> dict[str, Any]:
        return {"link": self.link, "speedup": self.speedup, "lockstep_timeout_s": self.lockstep_timeout_s,
                "sil_timeout_s": self.sil_timeout_s, "bundle_id": self.bundle_id, "site": self.site}


def load_runs(out: Path, plan: Plan, fresh: bool) -> list[FaultRun]:
    """The runs an earlier start of this campaign finished (none with ``fresh``); refuses other settings."""
    out.mkdir(parents=True, exist_ok=True)
    settings, runs = out / SETTINGS, out / RUNS
    if fresh or not runs.exists():
        runs.write_text("")
        settings.write_text(json.dumps(plan.settings(), indent=2) + "\n")
        return []
    try:
        before = json.loads(settings.read_text())
    except (OSError, ValueError):
        before = None
    if before != plan.settings():
        raise CoophaulError(f"--out: {str(out)!r} holds a campaign with other settings ({SETTINGS}); "
                            "give --fresh to start it over, or another directory")
    done = []
    for line in runs.read_text().splitlines():
        try:
            done.append(FaultRun.from_dict(json.loads(line)))
        except (ValueError, TypeError):
            continue  # a line cut short when the campaign was stopped
    return done


def append_run(out: Path, run: FaultRun) -> None:
    with open(out / RUNS, "a") as f:
        f.write(json.dumps(run.as_dict()) + "\n")


def run_campaign(plan: Plan, out: Path, one: Callable[[FaultRow, str, int], FaultRun], *, fresh: bool = False,
                 progress: Callable[[FaultRun | None, int, int], None] | None = None) -> list[FaultRun]:
    """Every run of ``plan`` not already in ``out`` (``one(row, mode, seed)`` runs one); all its runs."""
    done = load_runs(out, plan, fresh)
    have = {(r.row, r.mode, r.seed) for r in done}
    todo = [(row, mode, seed) for row, mode, seed in plan.runs() if (row.name, mode, seed) not in have]
    total = len(todo)
    if progress is not None:
        progress(None, 0, total)
    for k, (row, mode, seed) in enumerate(todo, 1):
        run = one(row, mode, seed)
        append_run(out, run)
        done.append(run)
        if progress is not None:
            progress(run, k, total)
    wanted = {(row.name, mode, seed) for row, mode, seed in plan.runs()}
    return [r for r in done if (r.row, r.mode, r.seed) in wanted]


# ---------------------------------------------------------------------------------------------------- the table

def _max(values: Sequence[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return round(max(got), 3) if got else None


def _median(values: Sequence[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return round(statistics.median(got), 3) if got else None


@dataclass
class RowSummary:
    row: str
    mode: str
    runs: int
    finished: int
    delivered: int
    counted: int
    lost: int
    double: int
    collisions: int
    runs_with_collisions: int
    min_distance_m: float | None
    brake_s_max: float | None
    brake_s_median: float | None
    stale_s_max: float | None
    drive_on_m_max: float | None
    recovery_s_max: float | None
    head_on: int  # kill rows: runs whose kill came in a head-on approach
    describe: str = ""
    seeds_failing: dict[str, list[int]] = field(default_factory=dict)


def summarise(rows: Sequence[FaultRow], runs: Sequence[FaultRun]) -> list[RowSummary]:
    out = []
    for row in rows:
        for mode in ("lockstep", "sil"):
            rs = sorted((r for r in runs if r.row == row.name and r.mode == mode), key=lambda r: r.seed)
            if not rs:
                continue
            dists = [r.min_distance_m for r in rs if r.min_distance_m is not None]
            out.append(RowSummary(
                row=row.name, mode=mode, runs=len(rs), finished=sum(r.finished for r in rs),
                delivered=sum(r.delivered for r in rs), counted=sum(sum(r.counted) for r in rs),
                lost=sum(r.lost for r in rs), double=sum(r.double for r in rs),
                collisions=sum(r.collisions for r in rs), runs_with_collisions=sum(r.collisions > 0 for r in rs),
                min_distance_m=min(dists) if dists else None,
                brake_s_max=_max([r.brake_s for r in rs]), brake_s_median=_median([r.brake_s for r in rs]),
                stale_s_max=_max([r.stale_s for r in rs]), drive_on_m_max=_max([r.drive_on_m for r in rs]),
                recovery_s_max=_max([r.recovery_s for r in rs]), head_on=sum(bool(r.head_on) for r in rs),
                describe=row.describe,
                seeds_failing={k: v for k, v in {
                    "not_finished": [r.seed for r in rs if not r.finished],
                    "collision": [r.seed for r in rs if r.collisions],
                    "lost_or_double": [r.seed for r in rs if r.lost or r.double]}.items() if v}))
    return out


def judge(rows: Sequence[FaultRow], table: Sequence[RowSummary]) -> dict[str, dict[str, Any]]:
    """The issue's targets against the table: each with ``met`` and the rows that miss it."""
    by = {r.name: r for r in rows}

    def target(missing: list[str]) -> dict[str, Any]:
        return {"met": not missing, "missed_in": missing}

    headon = [s for s in table if by[s.row].kind == "kill_runtime_headon"]
    return {
        "no_collisions": target([f"{s.row}/{s.mode}" for s in table if s.collisions]),
        "no_lost_or_double_loads": target([f"{s.row}/{s.mode}" for s in table if s.lost or s.double]),
        "finish_at_or_below_30pct_loss_150ms": target(
            [f"{s.row}/{s.mode}" for s in table if by[s.row].target_finish and s.finished < s.runs]),
        "brake_within_0.5s_of_a_peer_death_head_on": target(
            [f"{s.row}/{s.mode}" for s in headon
             if s.brake_s_max is None or s.brake_s_max > BRAKE_TARGET_S]) if headon else
        {"met": None, "missed_in": [], "why": "no head-on kill row in this grid"},
        "moonshot_every_row_finishes": target([f"{s.row}/{s.mode}" for s in table if s.finished < s.runs]),
    }


def _cell(v: object, fmt: str = "{}") -> str:
    return "–" if v is None else fmt.format(v)


def markdown(plan: Plan, table: Sequence[RowSummary], targets: dict[str, dict[str, Any]], meta: dict[str, Any]
             ) -> str:
    head = (f"# Fault campaign over {plan.link}\n\n"
            f"Site `{plan.site}`, speed-up {plan.speedup:g}, bundle `{plan.bundle_id}`; lockstep {plan.seeds} seeds "
            f"per row (simulated clock, deterministic), SIL {plan.sil_seeds} per row (real processes and links). "
            + " ".join(f"{k}: {v}." for k, v in meta.items()) + "\n\n")
    cols = ["row", "mode", "runs", "finished", "loads delivered / counted", "lost", "double", "collisions",
            "min sep. m", "brake s (max / median)", "stale veto s (max)", "driven on m (max)", "recovery s (max)"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for s in table:
        lines.append("| " + " | ".join([
            s.row, s.mode, str(s.runs), f"{s.finished}/{s.runs}", f"{s.delivered} / {s.counted}", str(s.lost),
            str(s.double), f"{s.collisions} ({s.runs_with_collisions} runs)" if s.collisions else "0",
            _cell(s.min_distance_m, "{:.3f}"),
            f"{_cell(s.brake_s_max, '{:.2f}')} / {_cell(s.brake_s_median, '{:.2f}')}",
            _cell(s.stale_s_max, "{:.2f}"), _cell(s.drive_on_m_max, "{:.2f}"), _cell(s.recovery_s_max, "{:.2f}"),
        ]) + " |")
    tgt = ["", "## Targets", ""]
    for name, t in targets.items():
        verdict = "n/a" if t["met"] is None else ("met" if t["met"] else "**missed**")
        tgt.append(f"- {name.replace('_', ' ')}: {verdict}" + (f" (in {', '.join(t['missed_in'])})"
                                                                 if t["missed_in"] else ""))
    legend = ["", "## Rows", ""] + [f"- `{r.name}`: {r.describe}" for r in plan.rows] + [
        "", "## Columns", "",
        "- *loads delivered / counted*: ground truth against the sum of what each truck counted as its own; "
        "*lost* / *double*: the difference, per run, either way.",
        "- *collisions*: approaches closer than the safety layer's minimum separation, on ground truth.",
        "- *brake s*: from the fault to the brakes of the trucks it concerns (the other trucks for a kill or a "
        "silence, the truck itself for its firmware), the last of them. Lockstep: their first vetoed tick. SIL: "
        "the first stopped DriveCommand of a truck that was moving at the fault, as its tap saw it.",
        "- *stale veto s*: lockstep only: to their first veto naming the fault (peer_stale, firmware_timeout).",
        "- *driven on m*: lockstep only: how far they drove between the fault and their brakes.",
        "- *recovery s*: after a fault that ends (silence, a firmware back): lockstep, until no truck is vetoed "
        "for it; SIL, until the trucks concerned command a move again.",
    ]
    return head + "\n".join(lines + tgt + legend) + "\n"


def plot(table: Sequence[RowSummary], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{s.row}\n{s.mode}" for s in table]
    x = range(len(table))
    fig, axes = plt.subplots(4, 1, figsize=(max(8.0, 0.55 * len(table) + 2), 11), sharex=True)
    axes[0].bar(x, [s.finished / s.runs for s in table], color="tab:green")
    axes[0].set_ylabel("finished")
    axes[0].set_ylim(0, 1.05)
    axes[1].bar(x, [s.collisions for s in table], color="tab:red")
    axes[1].bar(x, [s.lost + s.double for s in table], bottom=[s.collisions for s in table], color="tab:orange")
    axes[1].set_ylabel("collisions (red)\nlost+double (orange)")
    axes[2].bar(x, [s.min_distance_m or 0.0 for s in table], color="tab:blue")
    axes[2].axhline(0.6, color="k", lw=0.8, ls="--")
    axes[2].set_ylabel("min separation m")
    axes[3].bar(x, [s.brake_s_max or 0.0 for s in table], color="tab:purple")
    axes[3].axhline(BRAKE_TARGET_S, color="k", lw=0.8, ls="--")
    axes[3].set_ylabel("brake s (max)")
    axes[3].set_xticks(list(x), labels, rotation=70, fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_report(plan: Plan, runs: Sequence[FaultRun], out: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """The table of ``runs`` as ``faults.md``, ``faults.json`` and ``faults.png`` in ``out``; returns the JSON."""
    table = summarise(plan.rows, runs)
    targets = judge(plan.rows, table)
    report = {"link": plan.link, **plan.settings(), "seeds": plan.seeds, "sil_seeds": plan.sil_seeds, **meta,
              "rows": [s.__dict__ for s in table], "targets": targets,
              "kill_rows": [r.name for r in plan.rows if r.kind in KILLS]}
    (out / "faults.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "faults.md").write_text(markdown(plan, table, targets, meta))
    if table:
        plot(table, out / "faults.png", f"coophaul fault campaign over {plan.link}")
    return report
