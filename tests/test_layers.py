"""The dependency direction of DESIGN.md, read from the import statements themselves (lazy ones included).

* ``onboard`` imports nothing of the trainer, the firmware simulation, the tools or the tests, and no torch;
* inside ``onboard`` each room imports only itself and the rooms before it in :data:`ROOMS`, but for the few
  decider modules the Controller meets the Decider through (:data:`ACROSS`);
* ``trainer`` never imports ``firmware_sim``;
* ``trainer`` and ``firmware_sim`` take from ``onboard`` its contract, its error tree, the links and the bundle
  format, and only the few other modules :data:`ALSO` names, each with the reason it is needed. Another one fails
  here: move what it needs into the contract, or add it to :data:`ALSO` with its reason.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# onboard's rooms, each importing only itself and those before it (errors.py is the tree every room raises from)
ROOMS = ("errors", "contract", "links", "bundle", "estimation", "control", "decider", "runtime")
# what the other packages may take from onboard
SHARED = ("onboard.contract", "onboard.errors", "onboard.links", "onboard.bundle")
ALSO = {
    "firmware_sim": {
        "onboard.control.pursuit": "the truck's kinematic model (BicycleState, simulate_step) the world moves it by",
        "onboard.control.drive_profile": "speeds and lane offsets the runtime and the world must agree on",
        "onboard.control.safety": "SafetyConfig's minimum separation, which the world counts collisions against",
        "onboard.control.controller": "the pace log reads what each tick's behaviours did (TickResult)",
        "onboard.decider.decision": "lockstep hands every decision a truck takes to its caller",
        "onboard.estimation.filters": "the fault probe's what-if replaces the peer tracker's settings",
        "onboard.runtime.config": "the option checks (max seconds, port offset) the firmware server shares",
        "onboard.runtime.truck": "lockstep runs each truck's own logic in its process",
        "onboard.runtime.loop": "lockstep verifies each truck's actor as the runtime does",
    },
    "trainer": {
        "onboard.decider.policy": "evaluate --backend onnx scores the exported actor through the truck's runner",
    },
}
# The two halves of the truck's logic meet here: the control room may take these few modules of the decider's
ACROSS = {
    "onboard.decider.decision": "the request a tick hands over and the decision it gets back",
    "onboard.decider.task_belief": "the Controller reads the Decider's task belief (loaded, in service)",
    "onboard.decider.capacity_hold": "where a held truck waits and makes way, which the behaviours drive to",
    "onboard.decider.decider": "AT_NODE_UNITS: how close to a node the Decider counts a truck as there",
}
NEVER_IN_ONBOARD = ("torch", "trainer", "firmware_sim", "tools", "tests")


def imports(package: str) -> list[tuple[str, str]]:
    """(file, absolute module) for every import in a package's modules, relative ones resolved."""
    found = []
    for path in sorted((REPO / package).rglob("*.py")):
        rel = path.relative_to(REPO)
        parts = list(rel.with_suffix("").parts)
        pkg = parts if parts[-1] == "__init__" else parts[:-1]
        pkg = [p for p in pkg if p != "__init__"]
        for node in ast.walk(ast.parse(path.read_text(), str(rel))):
            if isinstance(node, ast.Import):
                found += [(str(rel), a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = pkg[: len(pkg) - node.level + 1] if node.level else []
                module = ".".join([*base, *([node.module] if node.module else [])])
                # `from onboard import site` and `from . import x` import modules by their names
                found += [(str(rel), f"{module}.{a.name}" if node.module is None or module == "onboard" else module)
                          for a in node.names]
    return found


def room(module: str) -> str:
    return module.split(".")[1] if module.count(".") else ""


def test_onboard_imports_none_of_the_other_packages() -> None:
    bad = [(f, m) for f, m in imports("onboard") if m.split(".")[0] in NEVER_IN_ONBOARD]
    assert bad == []


def test_each_room_of_onboard_imports_only_the_rooms_before_it() -> None:
    bad = []
    for f, m in imports("onboard"):
        if not m.startswith("onboard."):
            continue
        src = room(".".join(Path(f).with_suffix("").parts))
        dst = room(m)
        if src == "control" and m in ACROSS:
            continue
        if src in ROOMS and dst in ROOMS and ROOMS.index(dst) > ROOMS.index(src):
            bad.append(f"{f} ({src}) imports {m} ({dst})")
        elif dst not in ROOMS:
            bad.append(f"{f} imports {m}: a module outside the rooms {ROOMS}")
    assert bad == []


def test_the_trainer_never_imports_the_firmware_simulation() -> None:
    assert [(f, m) for f, m in imports("trainer") if m.split(".")[0] == "firmware_sim"] == []


@pytest.mark.parametrize("package", ["trainer", "firmware_sim"])
def test_the_other_packages_take_only_the_contract_of_onboard(package: str) -> None:
    bad = sorted({f"{f} imports {m}" for f, m in imports(package) if m.split(".")[0] == "onboard"
                  and not m.startswith(tuple(s + "." for s in SHARED) + SHARED)
                  and not any(m == a or m.startswith(a + ".") for a in ALSO[package])})
    assert bad == []


def test_every_exception_is_still_used() -> None:
    """An entry of ALSO or ACROSS that no import needs any more goes, so the lists stay what the code does."""
    for package, allowed in ALSO.items():
        used = {m for _, m in imports(package)}
        assert [a for a in allowed if not any(m == a or m.startswith(a + ".") for m in used)] == [], package
    used = {m for f, m in imports("onboard") if f.startswith("onboard/control/")}
    assert [a for a in ACROSS if a not in used] == [], "ACROSS"


def test_the_check_sees_a_violation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The control: a trainer module importing the control room, and a contract module importing the runtime,
    are both found."""
    (tmp_path / "trainer").mkdir()
    (tmp_path / "trainer" / "x.py").write_text("from onboard.control.safety import SafetyLayer\n")
    (tmp_path / "onboard" / "contract").mkdir(parents=True)
    (tmp_path / "onboard" / "contract" / "y.py").write_text("from ..runtime import loop\n")
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    assert imports("trainer") == [("trainer/x.py", "onboard.control.safety")]
    assert imports("onboard") == [("onboard/contract/y.py", "onboard.runtime")]
    with pytest.raises(AssertionError):
        test_the_other_packages_take_only_the_contract_of_onboard("trainer")
    with pytest.raises(AssertionError):
        test_each_room_of_onboard_imports_only_the_rooms_before_it()
