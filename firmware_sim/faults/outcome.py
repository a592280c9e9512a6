"""One run of a fault row, as the campaign reports it, whether it ran in lockstep or in the SIL."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class FaultRun:
    """What one run showed: the task, the loads, separation, and the fault's timings (None where they do not
    apply or the moment never came)."""

    row: str
    mode: str  # lockstep | sil
    link: str  # can | mavlink (lockstep: the link the campaign was run for; lockstep itself has none)
    seed: int
    finished: bool
    delivered: int  # ground truth: loads the world saw dumped
    target_loads: int
    counted: list[int]  # loads each truck counted as its own
    collisions: int
    min_distance_m: float | None
    run_s: float  # simulated (lockstep) or wall (SIL) seconds
    fault_at_s: float | None = None  # when the fault began, from the run's start
    brake_s: float | None = None  # from the fault to the brakes of the trucks it concerns (the last of them)
    stale_s: float | None = None  # ... to their veto naming the fault (peer_stale, firmware_timeout)
    drive_on_m: float | None = None  # how far those trucks drove between the fault and their brakes (the most)
    recovery_s: float | None = None  # from the fault's end until no truck is vetoed for it
    head_on: bool | None = None  # kill rows: the kill came while the two drove towards each other
    closing_mps: float | None = None  # ... at this closing speed, ...
    gap_m: float | None = None  # ... this far apart
    in_flight: int = 0  # loads the world had dumped at the end that their truck, still standing in service, would
    # count at its next decision step (a truck counts its service half a step after the world serves it)
    notes: dict[str, object] = field(default_factory=dict)

    @property
    def lost(self) -> int:
        """Loads delivered that no truck counted, nor was about to."""
        return max(0, self.delivered - sum(self.counted) - self.in_flight)

    @property
    def double(self) -> int:
        """Loads counted more than they were delivered."""
        return max(0, sum(self.counted) - self.delivered)

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["lost"], d["double"] = self.lost, self.double
        return d

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> FaultRun:
        fields = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in fields})  # type: ignore[arg-type]
