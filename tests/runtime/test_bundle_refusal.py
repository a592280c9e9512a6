"""The runtime refuses a bundle it must not run: one line on stderr, exit code 2, nothing driven.

Every case is a real ``python -m onboard.runtime`` (or ``coophaul onboard``) subprocess on an
installed bundle root; the bad bundles are made from the exported greedy bundle by the ways an
install can go wrong or be attacked (a changed model, another signer, another site, another
observation layout, another truck's model under this truck's name).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from onboard.bundle import MANIFEST, SIGNATURE, BundleError, install_bundle, read_manifest, write_manifest
from onboard.contract.site import load_site
from tools.commands.keys import load_signing_key, new_keypair

from .conftest import run_python

SITE = load_site("default")


def _resigned(src: Path, dest: Path, key: Ed25519PrivateKey, **changes: Any) -> Path:
    """A copy of ``src`` with manifest fields changed and signed again by ``key``."""
    shutil.copytree(src, dest)
    manifest = read_manifest(src)
    body = {k: v for k, v in manifest.items() if k not in ("format", "kind", "key_id", "files")}
    body.update(changes)
    (dest / MANIFEST).unlink()
    (dest / SIGNATURE).unlink()
    write_manifest(dest, body, key)
    return dest


def _root_with(bundle: Path, root: Path, truck: int, pub: Path) -> Path:
    """A truck root whose ``current`` is ``bundle``, installed by the real installer when it verifies,
    else linked by hand (as a damaged or planted install would leave it)."""
    try:
        install_bundle(bundle, root, truck, pub, SITE.sha256)
    except Exception:
        root.mkdir(parents=True, exist_ok=True)
        (root / "current").symlink_to(bundle.resolve())
    return root


def _run(root: Path, truck: int, pub: Path, front: str = "runtime") -> tuple[int, list[str]]:
    args = ["--root", str(root), "--truck", str(truck), "--pub", str(pub), "--link", "can",
            "--can-interface", "virtual", "--max-seconds", "1"]
    cmd = ["-m", "onboard.runtime", *args] if front == "runtime" else ["-m", "tools", "onboard", *args]
    proc = run_python(cmd)
    return proc.returncode, [ln for ln in proc.stderr.splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def bad(greedy_bundle: tuple[Path, Path, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    bundle, priv, pub = greedy_bundle
    where = tmp_path_factory.mktemp("bad")
    key = load_signing_key(priv)
    other_priv, _, _ = new_keypair(where / "other-keys")
    cases: dict[str, Any] = {}

    tampered = where / "tampered"
    shutil.copytree(bundle, tampered)
    model = tampered / "truck_0.onnx"
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0x01
    model.write_bytes(bytes(data))
    cases["a changed model"] = (tampered, 0, "sha256 does not match")
    cases["another signer"] = (_resigned(bundle, where / "other-signer", load_signing_key(other_priv)), 0,
                               "signature does not verify")
    cases["another site"] = (_resigned(bundle, where / "other-site", key, site="elsewhere",
                                       site_sha256="ab" * 32), 0, "bundle is for site")
    cases["another layout"] = (_resigned(bundle, where / "other-layout", key, layout_version=99), 0,
                               "observation layout 99")
    cases["truck 0's model as truck 1's"] = (_resigned(bundle, where / "swapped", key,
                                                       models={"0": "truck_0.onnx", "1": "truck_0.onnx"}), 1,
                                             "metadata truck_id is '0', expected '1'")
    return {"cases": cases, "pub": pub, "where": where}


@pytest.mark.parametrize("case", ["a changed model", "another signer", "another site", "another layout",
                                  "truck 0's model as truck 1's"])
def test_refuses_a_bad_bundle_with_one_line(bad: dict[str, Any], case: str) -> None:
    bundle, truck, reason = bad["cases"][case]
    root = _root_with(bundle, bad["where"] / f"root-{case.replace(' ', '_')}", truck, bad["pub"])
    code, lines = _run(root, truck, bad["pub"])
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith("onboard: error: ") and reason in lines[0], lines[0]


def test_refuses_a_root_with_no_bundle_through_the_cli(tmp_path: Path, greedy_bundle: tuple[Path, Path, Path]) -> None:
    code, lines = _run(tmp_path, 0, greedy_bundle[2], front="cli")
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith("coophaul onboard: error: ") and "no bundle installed" in lines[0]


def test_a_root_without_its_public_key_says_where_the_key_goes(tmp_path: Path,
                                                                greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, pub = greedy_bundle
    install_bundle(bundle, tmp_path / "root", 0, pub, SITE.sha256)  # the installer alone writes no signing.pub
    proc = run_python(["-m", "tools", "onboard", "--root", str(tmp_path / "root"), "--truck", "0", "--link", "can",
                       "--can-interface", "virtual", "--max-seconds", "1"])
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "signing.pub: no public key to verify the bundle with" in lines[0] and "--pub" in lines[0]


def test_a_root_installed_for_one_truck_is_refused_as_another(tmp_path: Path,
                                                              greedy_bundle: tuple[Path, Path, Path]) -> None:
    bundle, _, pub = greedy_bundle
    root = install_bundle(bundle, tmp_path / "root", 0, pub, SITE.sha256).path.parents[1]
    assert (root / "truck_id").read_text() == "0\n"
    code, lines = _run(root, 1, pub)  # the bundle holds truck 1's actor too: only the root says it is truck 0's
    assert code == 2 and len(lines) == 1, lines
    assert "installed for truck 0" in lines[0] and "not truck 1" in lines[0] and "--truck 0" in lines[0]
    with pytest.raises(BundleError, match=r"installed for truck 0.*--reassign"):  # nor flashed as another by mistake
        install_bundle(bundle, root, 1, pub, SITE.sha256)
    assert (root / "truck_id").read_text() == "0\n"
    install_bundle(bundle, root, 1, pub, SITE.sha256, reassign=True)  # made truck 1's on purpose: its id follows
    assert (root / "truck_id").read_text() == "1\n"


@pytest.mark.parametrize(("extra", "needle"), [
    (["--max-seconds", "-1"], "--max-seconds: must be a finite number > 0, got -1.0"),
    (["--max-seconds", "0"], "--max-seconds: must be a finite number > 0, got 0.0"),
    (["--max-seconds", "nan"], "--max-seconds: must be a finite number > 0, got nan"),
    (["--link", "mavlink", "--port-offset", "-20000"], "--port-offset: must be in -14549..50582"),
    (["--link", "mavlink", "--port-offset", "60000"], "--port-offset: must be in -14549..50582"),
    (["--summary", "MISSING/s.json"], "--summary: no such directory"),
    (["--summary", "ROOT"], "--summary: is a directory"),
    (["--key", "/x/fleet.key"], "--key: only with --link mavlink, not can"),
    (["--port-offset", "7"], "--port-offset: only with --link mavlink, not can"),
    (["--link", "mavlink", "--can-channel", "P2"], "--can-channel: only with --link can, not mavlink"),
    (["--rt-priority", "100"], "--rt-priority: must be 0 (off) or a SCHED_FIFO priority 1..99, got 100"),
])
def test_bad_runtime_options_are_refused_before_starting(tmp_path: Path, extra: list[str], needle: str) -> None:
    extra = [a.replace("MISSING", str(tmp_path / "missing")).replace("ROOT", str(tmp_path)) for a in extra]
    proc = run_python(["-m", "tools", "onboard", "--root", str(tmp_path), "--truck", "0", "--can-interface", "virtual",
                       "--max-seconds", "1", *extra])
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("coophaul onboard: error: ") and needle in lines[0], lines[0]
    assert list(tmp_path.iterdir()) == []  # no summary, no directory


def test_a_good_bundle_starts_and_stops_cleanly(tmp_path: Path, greedy_bundle: tuple[Path, Path, Path]) -> None:
    """The control case: the same command on the good bundle runs (1 s), brakes, and exits 0 with a summary."""
    bundle, _, pub = greedy_bundle
    root = _root_with(bundle, tmp_path / "root", 0, pub)
    summary = tmp_path / "summary.json"
    proc = run_python(["-m", "onboard.runtime", "--root", str(root), "--truck", "0", "--pub", str(pub), "--link", "can",
                       "--can-interface", "virtual", "--max-seconds", "1", "--summary", str(summary)])
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary.read_text())
    assert s["ticks"] > 10 and s["decisions"] == 0  # no firmware answered: nothing armed, nothing decided
    assert "firmware_timeout" in s["startup_vetoes"] and "not_armed" in s["startup_vetoes"]
    assert s["forbidden_modules"] == []
