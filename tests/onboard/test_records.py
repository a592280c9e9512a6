"""The messages are values: equal messages hash alike, so they can key a dict or fill a set."""

from __future__ import annotations

import dataclasses

import pytest

from onboard.contract.messages import ArmCommand, DriveCommand, EStop, FirmwareStatus, PositionFix, TruckState

MESSAGES = [TruckState, FirmwareStatus, PositionFix, DriveCommand, ArmCommand, EStop]


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_messages_hash_by_value(cls: type) -> None:
    values = [i for i, _ in enumerate(dataclasses.fields(cls))]
    assert hash(cls(*values)) == hash(cls(*values))
    assert len({cls(*values), cls(*values)}) == 1
    other = [v + 1 for v in values]
    assert cls(*other) != cls(*values)
