"""Hostile bundles: whatever bytes the manifest or files hold, the loader answers BundleError or a valid bundle.

Mutations signed with the right key get past the signature and so reach the parser and the file
checks; unsigned ones must always be refused.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from onboard.bundle import BundleError, BundleInfo, verify_bundle
from onboard.contract.observation import actor_io
from tests.export.conftest import SITE
from tools.commands.keys import load_signing_key
from tools.fuzz.bundles import fuzz_bundle_loader, scratch_dir

# COOPHAUL_FUZZ_EXAMPLES=5000 for a longer search than CI's
FUZZ = settings(max_examples=int(os.environ.get("COOPHAUL_FUZZ_EXAMPLES", "300")), deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@pytest.fixture
def scratch(bundle: Path) -> Iterator[Path]:
    with tempfile.TemporaryDirectory(dir=scratch_dir()) as tmp:
        yield Path(tmp)


def fresh(bundle: Path, scratch: Path) -> Path:
    case = scratch / "case"
    if case.exists():
        shutil.rmtree(case)
    shutil.copytree(bundle, case)
    return case


def load(case: Path, pub: Path, truck: int = 0) -> BundleInfo | None:
    """None for a refusal; anything but BundleError propagates and fails the test."""
    try:
        return verify_bundle(case, pub, truck, SITE.sha256, actor_io=actor_io(SITE))
    except BundleError as exc:
        assert "\n" not in str(exc)
        return None


def mutate(data: bytes, op: str, at: int, payload: bytes) -> bytes:
    i = at % (len(data) + 1)
    return {"truncate": data[:i], "insert": data[:i] + payload, "replace": payload,
            "overwrite": data[:i] + payload + data[i + len(payload):]}[op]


ops = st.sampled_from(["truncate", "insert", "replace", "overwrite"])


@FUZZ
@given(op=ops, at=st.integers(0, 4000), payload=st.binary(max_size=64))
def test_unsigned_manifest_changes_are_always_refused(bundle: Path, keys: tuple[Path, Path], scratch: Path,
                                                      op: str, at: int, payload: bytes) -> None:
    case = fresh(bundle, scratch)
    original = (case / "manifest.json").read_bytes()
    data = mutate(original, op, at, payload)
    (case / "manifest.json").write_bytes(data)
    info = load(case, keys[1])
    assert info is None or data == original


@FUZZ
@given(op=ops, at=st.integers(0, 4000), payload=st.binary(max_size=64), truck=st.integers(-2, 3))
def test_signed_garbage_manifests_never_crash_the_parser(bundle: Path, keys: tuple[Path, Path], scratch: Path,
                                                         op: str, at: int, payload: bytes, truck: int) -> None:
    case = fresh(bundle, scratch)
    data = mutate((case / "manifest.json").read_bytes(), op, at, payload)
    (case / "manifest.json").write_bytes(data)
    (case / "manifest.sig").write_bytes(load_signing_key(keys[0]).sign(data))
    info = load(case, keys[1], truck)
    if info is not None:  # accepted: then it really is a consistent bundle for this truck
        assert str(truck) in info.manifest["models"] and info.model.is_file()


@FUZZ
@given(field=st.sampled_from(["format", "kind", "site", "site_sha256", "trucks", "layout_version", "obs_dim",
                              "n_actions", "action_names", "models", "files", "created"]),
       value=json_values, drop=st.booleans())
@example(field="action_names", value=["", "", "", ""], drop=False)  # found in CI: right count, wrong names
def test_signed_manifests_with_wrong_types_are_refused(bundle: Path, keys: tuple[Path, Path], scratch: Path,
                                                       field: str, value: object, drop: bool) -> None:
    case = fresh(bundle, scratch)
    m = json.loads((case / "manifest.json").read_bytes())
    original = m[field]
    if drop:
        del m[field]
    else:
        m[field] = value
    data = json.dumps(m).encode()
    (case / "manifest.json").write_bytes(data)
    (case / "manifest.sig").write_bytes(load_signing_key(keys[0]).sign(data))
    info = load(case, keys[1])
    # only the free-text fields may take another valid value
    assert info is None or (not drop and (value == original or field in ("site", "created")))


@FUZZ
@given(name=st.sampled_from(["truck_0.onnx", "truck_1.onnx", "manifest.sig"]), op=ops, at=st.integers(0, 20000),
       payload=st.binary(min_size=1, max_size=64))
def test_damaged_files_are_always_refused(bundle: Path, keys: tuple[Path, Path], scratch: Path, name: str, op: str,
                                          at: int, payload: bytes) -> None:
    case = fresh(bundle, scratch)
    original = (case / name).read_bytes()
    data = mutate(original, op, at, payload)
    (case / name).write_bytes(data)
    assert load(case, keys[1]) is None or data == original


def test_fuzz_bundle_loader_finds_no_crash() -> None:
    result = fuzz_bundle_loader(cases=1500, seed=7)
    assert result["crashes"] == 0, result["crash_examples"]
    assert result["accepted_tampered"] == 0
    assert result["rejected"] + result["accepted"] == 1500
    assert result["rejected"] > 1000 and result["accepted"] > 0  # both outcomes exercised
