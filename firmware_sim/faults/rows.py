"""The faults of the campaign, one grid row each, and the grids ``coophaul faults`` runs.

Every row applies at the boundary of each truck runtime's links, in both directions, unless it says otherwise:
what a runtime sends crosses its own boundary, what it receives crosses its own, so a peer's state crosses two
(the sender's and the receiver's). Windowed faults start at a random moment a few seconds after every runtime is
operating and last ``window_s``; the rest last the whole run.
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.errors import CoophaulError

KINDS = {
    "none": "no fault (the baseline)",
    "loss": "each message lost with probability `value` at each boundary",
    "latency": "each message delayed by `value` ms, jittered uniformly by +-50 %, at each boundary (order kept)",
    "fix_dropout": "each position fix lost with probability `value` (the world's firmware)",
    "stall": "a runtime, drawn at random, stopped for `value` ms every 0.6 s on average (SIGSTOP in the SIL)",
    "kill_runtime": "one runtime killed (kill -9) at a random moment; never restarted",
    "kill_runtime_headon": "one runtime killed while it and a peer drive towards each other; never restarted",
    "kill_firmware": "one truck's firmware dead for `window_s` (its drive brakes, it sends and hears nothing), "
                     "then back, disarmed",
    "inject": "bad frames (bad CRC or signature, garbage, unknown ids) and replays of frames it received lately, "
              "in turn, into one runtime's links at `value` Hz (SIL only: the links' own checks)",
    "inject_bad": "bad frames only (bad CRC or signature, garbage, unknown ids) into one runtime's links at "
                  "`value` Hz (SIL only)",
    "inject_replay": "replays only, of frames it received lately, into one runtime's links at `value` Hz (SIL only)",
    "silence": "one peer's state broadcasts cut for `window_s`, then back (its runtime and firmware run on)",
}
WINDOWED = frozenset({"kill_firmware", "silence"})
KILLS = frozenset({"kill_runtime", "kill_runtime_headon"})
PEER_FAULTS = KILLS | {"silence"}  # faults the other trucks must brake for
INJECTS = frozenset({"inject", "inject_bad", "inject_replay"})
SIL_ONLY = INJECTS


@dataclass(frozen=True)
class FaultRow:
    """One row of the grid."""

    name: str
    kind: str
    value: float = 0.0
    window_s: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise CoophaulError(f"--rows: {self.name!r} has unknown kind {self.kind!r} (one of {', '.join(KINDS)})")

    @property
    def describe(self) -> str:
        text = KINDS[self.kind].replace("`value`", f"{self.value:g}").replace("`window_s`", f"{self.window_s:g} s")
        return text

    @property
    def lockstep(self) -> bool:
        return self.kind not in SIL_ONLY

    @property
    def target_finish(self) -> bool:
        """The rows in which every run must finish: at or below 30 % loss and 150 ms latency, and the faults that
        end or that the trucks ride through."""
        if self.kind == "loss":
            return self.value <= 0.3
        if self.kind == "latency":
            return self.value <= 150.0
        return self.kind in {"none", "fix_dropout", "stall", "silence"} | INJECTS


DEFAULT_ROWS = (
    FaultRow("baseline", "none"),
    FaultRow("loss-10", "loss", 0.10),
    FaultRow("loss-30", "loss", 0.30),
    FaultRow("loss-50", "loss", 0.50),
    FaultRow("latency-50", "latency", 50.0),
    FaultRow("latency-150", "latency", 150.0),
    FaultRow("latency-300", "latency", 300.0),
    FaultRow("fix-dropout-50", "fix_dropout", 0.5),
    FaultRow("stall-150", "stall", 150.0),
    FaultRow("kill-runtime", "kill_runtime"),
    FaultRow("kill-runtime-headon", "kill_runtime_headon"),
    FaultRow("kill-firmware", "kill_firmware", window_s=2.0),
    FaultRow("inject-1khz", "inject", 1000.0),
    FaultRow("inject-bad-1khz", "inject_bad", 1000.0),
    FaultRow("inject-replay-1khz", "inject_replay", 1000.0),
    FaultRow("silence-2s", "silence", window_s=2.0),
)
QUICK_ROWS = ("baseline", "loss-30", "latency-150", "kill-runtime-headon", "kill-firmware", "inject-1khz",
              "silence-2s")
BY_NAME = {r.name: r for r in DEFAULT_ROWS}


def select_rows(names: str | None, quick: bool = False) -> list[FaultRow]:
    """The rows named (comma-separated, from :data:`DEFAULT_ROWS`), or the quick grid, or the default grid."""
    if names:
        wanted = [n.strip() for n in names.split(",") if n.strip()]
        unknown = [n for n in wanted if n not in BY_NAME]
        if unknown:
            raise CoophaulError(f"--rows: unknown row {unknown[0]!r} (rows: {', '.join(BY_NAME)})")
        return [BY_NAME[n] for n in dict.fromkeys(wanted)]
    if quick:
        return [BY_NAME[n] for n in QUICK_ROWS]
    return list(DEFAULT_ROWS)
