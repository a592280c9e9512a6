"""The records a tick builds (the messages, and the per-tick results of the filter, map-matching, follower and
safety layer) write their ``__init__`` out, so that mypyc compiles it (onboard/messages.py says why). These
tests hold each written ``__init__`` to its dataclass fields: the same names in the same order, the same
defaults, and every field set from its own argument, so ``replace``, ``fields`` and positional construction
keep meaning what the field list says."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from onboard.control import PathSetpoint
from onboard.estimation import PeerEstimate
from onboard.mapmatch import MatchResult
from onboard.messages import ArmCommand, DriveCommand, EStop, FirmwareStatus, PositionFix, TruckState
from onboard.safety import OwnState, SafetyDecision
from onboard.truck_runtime import TickResult

RECORDS = [TruckState, FirmwareStatus, PositionFix, DriveCommand, ArmCommand, EStop, PeerEstimate, MatchResult,
           PathSetpoint, OwnState, SafetyDecision, TickResult]
MESSAGES = [TruckState, FirmwareStatus, PositionFix, DriveCommand, ArmCommand, EStop]


def _default(f: dataclasses.Field) -> object:
    if f.default is not dataclasses.MISSING:
        return f.default
    return inspect.Parameter.empty


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__name__)
def test_init_takes_the_fields_in_order_with_their_defaults(cls: type) -> None:
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    fields = dataclasses.fields(cls)
    assert [p.name for p in params] == [f.name for f in fields]
    assert [p.default for p in params] == [_default(f) for f in fields]
    assert all(p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD for p in params)


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__name__)
def test_init_sets_each_field_from_its_own_argument(cls: type) -> None:
    values = {f.name: object() for f in dataclasses.fields(cls)}  # distinct sentinels: a swap shows
    by_position = cls(*values.values())
    by_name = cls(**values)
    for name, value in values.items():
        assert getattr(by_position, name) is value
        assert getattr(by_name, name) is value
    assert by_position == by_name
    other = dataclasses.replace(by_name, **{next(iter(values)): object()})
    assert other != by_name


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_messages_hash_by_value(cls: type) -> None:
    values = [i for i, _ in enumerate(dataclasses.fields(cls))]
    assert hash(cls(*values)) == hash(cls(*values))
    assert len({cls(*values), cls(*values)}) == 1
