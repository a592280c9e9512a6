"""Fixtures shared by the link tests: one slcan hub subprocess per module that asks for it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from .harness import SlcanHubProcess


@pytest.fixture(scope="module")
def slcan_hub() -> Iterator[SlcanHubProcess]:
    hub = SlcanHubProcess(ports=4)
    yield hub
    hub.close()
