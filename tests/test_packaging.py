"""The truck's project file (packaging/onboard) and the main one agree on what the runtime needs."""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _load(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def test_the_trucks_install_needs_what_the_onboard_extra_gives_and_ships_onboard_alone() -> None:
    main, truck = _load(REPO / "pyproject.toml"), _load(REPO / "packaging" / "onboard" / "pyproject.toml")
    main_deps = set(main["project"]["dependencies"]) | set(main["project"]["optional-dependencies"]["onboard"])
    assert set(truck["project"]["dependencies"]) == main_deps
    assert truck["project"]["version"] == main["project"]["version"]
    assert truck["project"]["requires-python"] == main["project"]["requires-python"]
    assert truck["tool"]["setuptools"]["packages"]["find"]["include"] == ["onboard*"]
    data = "package-data"
    assert truck["tool"]["setuptools"][data]["onboard"] == main["tool"]["setuptools"][data]["onboard"]
