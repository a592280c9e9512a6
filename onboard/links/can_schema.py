"""The CAN schema: ``onboard/contract/coophaul.dbc`` read by cantools, checked against RATES, indexed by id.

The DBC is the single description of frame layouts; this module derives from it
(and from :data:`onboard.contract.messages.RATES`) everything a codec needs per frame:
identifier, DLC, E2E data id, period and staleness. It refuses a DBC that breaks
the id scheme or disagrees with RATES, so the two cannot drift apart silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cantools
import cantools.database

from onboard.contract.messages import (
    ArmCommand,
    DriveCommand,
    EStop,
    FirmwareStatus,
    PositionFix,
    TruckState,
    period_s,
    stale_after_s,
)
from onboard.links.errors import LinkInitError

DBC_PATH = Path(__file__).resolve().parent.parent / "contract" / "coophaul.dbc"

KIND_SHIFT = 4  # id = (kind << 4) | truck
TRUCK_MASK = 0x0F
MAX_TRUCK = TRUCK_MASK
MAX_STANDARD_ID = 0x7FF

# DBC message name -> the onboard.contract.messages kind it carries (TruckState takes two frames).
FRAME_KINDS: dict[str, type] = {
    "EStop": EStop,
    "DriveCommand": DriveCommand,
    "ArmCommand": ArmCommand,
    "FirmwareStatus": FirmwareStatus,
    "PositionFix": PositionFix,
    "TruckStatePose": TruckState,
    "TruckStateTask": TruckState,
}


@dataclass(frozen=True)
class FrameSpec:
    """One DBC message as the codec sees it."""

    name: str
    base_id: int  # identifier for truck 0; truck t uses base_id | t
    length: int  # the only DLC accepted
    data_id: int  # E2EDataID; truck t's frames use data_id | t
    kind: type  # the onboard.contract.messages kind
    period_s: float
    stale_after_s: float
    dbc: cantools.database.Message


class CanSchema:
    """Frame specs by base id and by name, built from a DBC file and validated against RATES."""

    def __init__(self, path: Path | str = DBC_PATH) -> None:
        self.path = Path(path)
        try:
            db = cantools.database.load_file(str(self.path), database_format="dbc", strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as err:
            raise LinkInitError(f"{self.path}: cannot read CAN DBC: {err}") from err
        if not isinstance(db, cantools.database.Database):
            raise LinkInitError(f"{self.path}: not a DBC database")
        self.db = db
        self.by_base: dict[int, FrameSpec] = {}
        self.by_name: dict[str, FrameSpec] = {}
        for m in db.messages:
            spec = self._spec(m)
            self.by_base[spec.base_id] = spec
            self.by_name[spec.name] = spec
        missing = sorted(set(FRAME_KINDS) - set(self.by_name))
        if missing:
            raise LinkInitError(f"{self.path}: messages {missing} missing")

    def _spec(self, m: cantools.database.Message) -> FrameSpec:
        where = f"{self.path}: message {m.name}"
        kind = FRAME_KINDS.get(m.name)
        if kind is None:
            raise LinkInitError(f"{where}: not a known coophaul frame ({sorted(FRAME_KINDS)})")
        if m.is_extended_frame or m.frame_id > MAX_STANDARD_ID or m.frame_id & TRUCK_MASK:
            raise LinkInitError(f"{where}: id 0x{m.frame_id:X} must be an 11-bit base id with a zero truck nibble")
        attrs = m.dbc.attributes if m.dbc is not None else {}
        if "E2EDataID" not in attrs:
            raise LinkInitError(f"{where}: E2EDataID attribute missing")
        data_id = int(attrs["E2EDataID"].value)
        if data_id & TRUCK_MASK or not 0 <= data_id <= 0xFFFF:
            raise LinkInitError(f"{where}: E2EDataID 0x{data_id:X} must be 16-bit with a zero low nibble")
        signals = {s.name: s for s in m.signals}
        for name, start, length in (("CRC", 0, 8), ("Counter", 8, 8)):
            s = signals.get(name)
            if s is None or s.start != start or s.length != length or s.byte_order != "little_endian":
                raise LinkInitError(f"{where}: signal {name} must be {start}|{length}@1+")
        cycle_ms = m.cycle_time
        if cycle_ms is None or abs(cycle_ms / 1000.0 - period_s(kind)) > 1e-9:
            raise LinkInitError(
                f"{where}: GenMsgCycleTime {cycle_ms} ms disagrees with RATES ({period_s(kind) * 1000:g} ms)"
            )
        return FrameSpec(
            name=m.name,
            base_id=m.frame_id,
            length=m.length,
            data_id=data_id,
            kind=kind,
            period_s=period_s(kind),
            stale_after_s=stale_after_s(kind),
            dbc=m,
        )

    def lookup(self, arbitration_id: int) -> tuple[FrameSpec, int] | None:
        """The spec and truck of a standard identifier, or None if the schema has no such id."""
        if not 0 <= arbitration_id <= MAX_STANDARD_ID:
            return None
        spec = self.by_base.get(arbitration_id & ~TRUCK_MASK)
        return None if spec is None else (spec, arbitration_id & TRUCK_MASK)

    def filters_for(self, *kinds: type) -> list[dict[str, int]]:
        """python-can ``can_filters`` that pass only the frames carrying ``kinds`` (every truck's), so a node that
        needs few of the bus's frames does not decode the rest."""
        return [{"can_id": spec.base_id, "can_mask": MAX_STANDARD_ID & ~TRUCK_MASK, "extended": False}
                for spec in self.by_base.values() if spec.kind in kinds]

    def known_ids(self) -> frozenset[int]:
        """Every identifier the schema decodes (each base id with each truck nibble)."""
        return frozenset(base | t for base in self.by_base for t in range(MAX_TRUCK + 1))


@lru_cache(maxsize=4)
def load_schema(path: str | None = None) -> CanSchema:
    """The parsed schema, cached: parsing the DBC costs milliseconds, lookups must cost microseconds."""
    return CanSchema(DBC_PATH if path is None else path)
