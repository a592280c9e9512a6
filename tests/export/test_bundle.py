"""verify_bundle refuses every bad bundle for a named reason; install_bundle is atomic and keeps a rollback."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

import onboard.bundle as ob
import onboard.bundle.install as obi
from onboard.bundle import BundleError, current_bundle, install_bundle, rollback, verify_bundle
from onboard.bundle.format import MAX_MANIFEST_BYTES
from onboard.contract.observation import LAYOUT_VERSION, actor_io
from tests.export.conftest import SITE
from tools.bench import flash_kills
from tools.commands.keys import load_signing_key

REPO = Path(__file__).resolve().parents[2]


def flip_byte(path: Path, at: int | None = None) -> None:
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if at is None else at
    data[i] ^= 0x01
    path.write_bytes(bytes(data))


def resign(bundle: Path, key: Ed25519PrivateKey, data: bytes) -> None:
    (bundle / "manifest.json").write_bytes(data)
    (bundle / "manifest.sig").write_bytes(key.sign(data))


def edit_manifest(bundle: Path, key: Ed25519PrivateKey, change: Callable[[dict], None]) -> None:
    m = json.loads((bundle / "manifest.json").read_bytes())
    change(m)
    resign(bundle, key, ob.manifest_bytes(m))


def test_a_good_bundle_verifies_for_every_truck(bundle: Path, keys: tuple[Path, Path]) -> None:
    for truck in range(SITE.n_trucks):
        info = verify_bundle(bundle, keys[1], truck, SITE.sha256, LAYOUT_VERSION)
        assert info.model == bundle / f"truck_{truck}.onnx" and info.trucks == SITE.n_trucks
        assert info.bundle_id == ob.bundle_id((bundle / "manifest.json").read_bytes())


# (what is done to a copy of the bundle, extra verify kwargs, the reason the refusal must name)
def _stranger_signature(b: Path, _key: Ed25519PrivateKey) -> None:
    (b / "manifest.sig").write_bytes(Ed25519PrivateKey.generate().sign((b / "manifest.json").read_bytes()))


DAMAGE: dict[str, tuple[Callable[[Path, Ed25519PrivateKey], None], dict, str]] = {
    "model byte flipped": (lambda b, k: flip_byte(b / "truck_1.onnx"), {}, "truck_1.onnx: sha256 does not match"),
    "model truncated": (lambda b, k: (b / "truck_0.onnx").write_bytes((b / "truck_0.onnx").read_bytes()[:1000]),
                        {}, "truck_0.onnx: 1000 bytes"),
    "manifest byte flipped": (lambda b, k: flip_byte(b / "manifest.json"), {}, "signature does not verify"),
    "signature from another key": (_stranger_signature, {}, "signature does not verify"),
    "signature truncated": (lambda b, k: (b / "manifest.sig").write_bytes(b"\x00" * 10), {},
                            "signature does not verify"),
    "signature missing": (lambda b, k: (b / "manifest.sig").unlink(), {}, "no manifest.sig (unsigned bundle)"),
    "manifest missing": (lambda b, k: (b / "manifest.json").unlink(), {}, "no manifest.json"),
    "another truck": (lambda b, k: None, {"truck": 7}, "no model for truck 7"),
    "another site": (lambda b, k: None, {"site_sha256": "f" * 64}, "bundle is for site 'borrow-pit-default'"),
    "another observation layout": (lambda b, k: None, {"layout_version": LAYOUT_VERSION + 1},
                                   f"observation layout {LAYOUT_VERSION}, this runtime encodes layout"),
    "garbage manifest, signed": (lambda b, k: resign(b, k, b"\xff\xfe{garbage"), {}, "manifest.json: malformed"),
    "garbage manifest, unsigned": (lambda b, k: (b / "manifest.json").write_bytes(b"{}"), {},
                                   "signature does not verify"),
    "manifest not an object, signed": (lambda b, k: resign(b, k, b"[1, 2]"), {}, "not a JSON object"),
    "duplicate key, signed": (lambda b, k: resign(b, k, (b / "manifest.json").read_bytes().replace(
        b'"trucks": 2', b'"trucks": 2, "trucks": 1')), {}, "duplicate key"),
    "newer format, signed": (lambda b, k: edit_manifest(b, k, lambda m: m.update(format=2)), {},
                             "format 2, this runtime reads format 1"),
    "path in a file name, signed": (lambda b, k: edit_manifest(b, k, lambda m: m["files"].update(
        {"../evil": m["files"]["truck_0.onnx"]})), {}, "is not a plain bundle file name"),
    "model for a truck missing, signed": (lambda b, k: edit_manifest(b, k, lambda m: m["models"].pop("1")), {},
                                          "models must map every truck id"),
    "file missing": (lambda b, k: (b / "truck_1.onnx").unlink(), {}, "missing file truck_1.onnx"),
    "extra file": (lambda b, k: (b / "truck_2.onnx").write_bytes(b"x"), {}, "unexpected file 'truck_2.onnx'"),
    "model is a symlink": (lambda b, k: ((b / "truck_0.onnx").unlink(),
                                         (b / "truck_0.onnx").symlink_to(b / "truck_1.onnx")), {},
                           "truck_0.onnx is not a regular file"),
    "huge manifest": (lambda b, k: (b / "manifest.json").write_bytes(b" " * (MAX_MANIFEST_BYTES + 1)), {},
                      "more than"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_verify_refuses_with_a_one_line_reason(case: str, bundle_copy: Path, keys: tuple[Path, Path]) -> None:
    damage, kwargs, reason = DAMAGE[case]
    damage(bundle_copy, load_signing_key(keys[0]))
    args = {"truck": 0, "site_sha256": SITE.sha256, "layout_version": LAYOUT_VERSION, **kwargs}
    with pytest.raises(BundleError) as err:
        verify_bundle(bundle_copy, keys[1], **args)
    msg = str(err.value)
    assert reason in msg
    assert "\n" not in msg and msg.startswith(str(bundle_copy))


def test_a_signed_manifest_claiming_other_actor_sizes_is_refused(bundle_copy: Path, keys: tuple[Path, Path]) -> None:
    """Found by the manifest fuzz: a validly signed manifest whose obs_dim is not the site's verified."""
    io = actor_io(SITE)
    verify_bundle(bundle_copy, keys[1], 0, SITE.sha256, actor_io=io)
    edit_manifest(bundle_copy, load_signing_key(keys[0]), lambda m: m.update(obs_dim=1))
    with pytest.raises(BundleError, match=f"take 1 observation features .* this site's take {io.obs_dim} and"):
        verify_bundle(bundle_copy, keys[1], 0, SITE.sha256, actor_io=io)


def test_a_signed_manifest_naming_other_actions_is_refused(bundle_copy: Path, keys: tuple[Path, Path]) -> None:
    """Found by the manifest fuzz in CI: ``action_names: ['', '', '', '']`` (right count, wrong names) verified."""
    io = actor_io(SITE)
    edit_manifest(bundle_copy, load_signing_key(keys[0]), lambda m: m.update(action_names=[""] * io.n_actions))
    with pytest.raises(BundleError, match="bundle's action 0 is '', this site's action 0 is 'wait'"):
        verify_bundle(bundle_copy, keys[1], 0, SITE.sha256, actor_io=io)
    swapped = [io.action_names[0], *reversed(io.action_names[1:])]
    edit_manifest(bundle_copy, load_signing_key(keys[0]), lambda m: m.update(action_names=swapped))
    with pytest.raises(BundleError, match="bundle's action 1 is 'exit_"):
        verify_bundle(bundle_copy, keys[1], 0, SITE.sha256, actor_io=io)


def test_a_wrong_public_key_is_refused_and_named(bundle: Path, tmp_path: Path) -> None:
    from tools.commands.keys import new_keypair

    _, pub, kid = new_keypair(tmp_path)
    with pytest.raises(BundleError, match=f"this public key \\({kid}\\).*the manifest names key"):
        verify_bundle(bundle, pub, 0, SITE.sha256)
    (tmp_path / "junk.pub").write_text("not a key")
    with pytest.raises(BundleError, match="not an Ed25519 public key"):
        verify_bundle(bundle, tmp_path / "junk.pub", 0, SITE.sha256)


# --------------------------------------------------------------------------- install


def install(src: Path, root: Path, keys: tuple[Path, Path], truck: int = 0) -> ob.InstallResult:
    return install_bundle(src, root, truck, keys[1], SITE.sha256)


def bid(bundle: Path) -> str:
    return ob.bundle_id((bundle / "manifest.json").read_bytes())


def test_install_switches_current_and_keeps_the_previous(bundle: Path, other_bundle: Path, run_dir: Path,
                                                         keys: tuple[Path, Path], tmp_path: Path) -> None:
    root = tmp_path / "truck"
    first = install(bundle, root, keys)
    assert (first.previous, first.unchanged) == (None, False)
    assert os.readlink(root / "current") == f"bundles/{bid(bundle)}"
    verify_bundle(root / "current", keys[1], 0, SITE.sha256)
    assert install(bundle, root, keys).unchanged  # the same bundle again: nothing to do

    second = install(other_bundle, root, keys)
    assert second.previous == bid(bundle)
    assert current_bundle(root) == root / "bundles" / bid(other_bundle)
    assert os.readlink(root / "previous") == f"bundles/{bid(bundle)}"

    from trainer.export import write_bundle

    third_src = tmp_path / "third"
    write_bundle(run_dir, third_src, load_signing_key(keys[0]), swarm=0)
    install(third_src, root, keys)
    assert sorted(p.name for p in (root / "bundles").iterdir()) == sorted([bid(other_bundle), bid(third_src)])

    assert rollback(root) == bid(other_bundle)
    assert current_bundle(root) == root / "bundles" / bid(other_bundle)
    assert os.readlink(root / "previous") == f"bundles/{bid(third_src)}"


def test_a_refused_install_leaves_current_alone(bundle: Path, bundle_copy: Path, keys: tuple[Path, Path],
                                                tmp_path: Path) -> None:
    root = tmp_path / "truck"
    install(bundle, root, keys)
    flip_byte(bundle_copy / "truck_0.onnx")
    edit_manifest(bundle_copy, load_signing_key(keys[0]), lambda m: m.update(created="later"))  # a new id
    with pytest.raises(BundleError, match="sha256 does not match"):
        install(bundle_copy, root, keys)
    assert current_bundle(root) == root / "bundles" / bid(bundle)
    assert sorted(p.name for p in (root / "bundles").iterdir()) == [bid(bundle)]


def test_an_exception_mid_copy_leaves_the_previous_version(bundle: Path, other_bundle: Path,
                                                           keys: tuple[Path, Path], tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "truck"
    install(bundle, root, keys)
    real_copy, copied = obi._copy_file, []

    def power_cut(src: Path, dst: Path) -> None:
        if copied:
            raise RuntimeError("power cut")
        real_copy(src, dst)
        copied.append(dst)

    monkeypatch.setattr(obi, "_copy_file", power_cut)
    with pytest.raises(RuntimeError, match="power cut"):
        install(other_bundle, root, keys)
    assert current_bundle(root) == root / "bundles" / bid(bundle)
    verify_bundle(root / "current", keys[1], 0, SITE.sha256)
    assert [p.name for p in (root / "bundles").iterdir()] == [bid(bundle)]  # the staging copy is gone
    monkeypatch.setattr(obi, "_copy_file", real_copy)
    assert install(other_bundle, root, keys).previous == bid(bundle)


KILLER = """
import os, signal, sys
import onboard.bundle.install as ob
where, src, root, pub, sha = sys.argv[1:]
real_copy, real_point = ob._copy_file, ob._point
n = []
def copy(a, b):
    if where == "copy" and n:
        os.kill(os.getpid(), signal.SIGKILL)
    real_copy(a, b)
    n.append(b)
def point(root_, name, target):
    if where == "switch" and name == "current" and os.path.lexists(os.path.join(root_, "current")):
        os.kill(os.getpid(), signal.SIGKILL)
    real_point(root_, name, target)
ob._copy_file, ob._point = copy, point
ob.install_bundle(src, root, 0, pub, sha)
"""


@pytest.mark.parametrize("where", ["copy", "switch"])
def test_a_killed_install_leaves_the_previous_version(where: str, bundle: Path, other_bundle: Path,
                                                      keys: tuple[Path, Path], tmp_path: Path) -> None:
    """SIGKILL (no cleanup handlers run) mid-copy, and between the two pointer switches; the next install
    sweeps what it left, and a rollback after it goes back to the version before."""
    root = tmp_path / "truck"
    install(bundle, root, keys)
    proc = subprocess.run([sys.executable, "-c", KILLER, where, str(other_bundle), str(root), str(keys[1]),
                           SITE.sha256], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert current_bundle(root) == root / "bundles" / bid(bundle)
    verify_bundle(root / "current", keys[1], 0, SITE.sha256)
    left = debris(root)
    assert left and all(".staging-" in name or ".tmp-" in name or name in (".switch", f"bundles/{bid(other_bundle)}")
                        for name in left), left
    result = install(other_bundle, root, keys)  # the next install sweeps it and goes through
    assert result.previous == bid(bundle) and current_bundle(root) == root / "bundles" / bid(other_bundle)
    assert sorted(p.name for p in (root / "bundles").iterdir()) == sorted([bid(bundle), bid(other_bundle)])
    assert debris(root) == []
    assert rollback(root) == bid(bundle) and os.readlink(root / "previous") == f"bundles/{bid(other_bundle)}"


def debris(root: Path) -> list[str]:
    return flash_kills.debris(root)


def test_a_rollback_with_previous_equal_to_current_says_there_is_nothing(bundle: Path, keys: tuple[Path, Path],
                                                                          tmp_path: Path) -> None:
    """A root left with previous = current (by an older install killed between its two switches)."""
    root = tmp_path / "truck"
    install(bundle, root, keys)
    os.symlink(f"bundles/{bid(bundle)}", root / "previous")
    proc = subprocess.run([sys.executable, "-m", "onboard.bundle", "rollback", "--root", str(root)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "nothing to roll back to (previous is the current bundle" in proc.stderr
    assert current_bundle(root) == root / "bundles" / bid(bundle)


def test_kills_spread_through_an_install_leave_no_debris_and_an_honest_rollback() -> None:
    """The flash-kills benchmark's check at 24 points (BENCHMARKS.md runs 200)."""
    result = flash_kills.run(24)
    assert result["killed"] == 24 and result["distinct_points"] == 24, result
    assert result["left_debris_before_sweep"] > 0  # the kills did land where an install leaves things behind
    assert (result["bricked"], result["debris_files"], result["dishonest_rollbacks"]) == (0, 0, 0), result


def test_a_root_not_managed_by_coophaul_is_refused(bundle: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    (tmp_path / "current").mkdir()
    with pytest.raises(BundleError, match="current: exists and is not a symlink"):
        install(bundle, tmp_path, keys)


def test_rollback_without_previous_is_refused(bundle: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    install(bundle, tmp_path, keys)
    with pytest.raises(BundleError, match="nothing to roll back to \\(no previous bundle\\)"):
        rollback(tmp_path)


def test_onboard_bundle_cli_install_and_refusal(bundle: Path, bundle_copy: Path, keys: tuple[Path, Path],
                                                tmp_path: Path) -> None:
    root = tmp_path / "truck"
    base = [sys.executable, "-m", "onboard.bundle", "install"]
    ok = subprocess.run([*base, str(bundle), "--root", str(root), "--truck", "1", "--pub", str(keys[1]),
                         "--site-sha256", SITE.sha256, "--json"], cwd=REPO, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["bundle_id"] == bid(bundle)
    shutil.rmtree(bundle_copy)
    bad = subprocess.run([*base, str(bundle), "--root", str(root), "--truck", "5", "--pub", str(keys[1]),
                          "--site-sha256", SITE.sha256], cwd=REPO, capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "no model for truck 5" in bad.stderr


def test_onboard_modules_stay_light() -> None:
    """The truck runtime must not pull torch, onnx or the trainer/tools/firmware_sim packages."""
    code = ("import sys, onboard.bundle, onboard.decider.policy; "
            "bad = sorted({m.split('.')[0] for m in sys.modules} & "
            "{'torch', 'onnx', 'trainer', 'tools', 'firmware_sim'}); print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def onboard_bundle(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "onboard.bundle", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    for n in needles:
        assert n in proc.stderr, proc.stderr


def test_onboard_bundle_cli_refuses_a_missing_or_file_root_in_one_line(bundle: Path, keys: tuple[Path, Path],
                                                                       tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    one_line_error(onboard_bundle("rollback", "--root", tmp_path / "nope"), "onboard.bundle rollback: error:",
                   "no such directory")
    assert not (tmp_path / "nope").exists()  # no lock file, no root made up
    one_line_error(onboard_bundle("rollback", "--root", tmp_path / "afile"), "not a directory")
    for root in (tmp_path / "afile", tmp_path / "afile" / "sub"):
        one_line_error(onboard_bundle("install", bundle, "--root", root, "--truck", "0", "--pub", keys[1],
                                      "--site-sha256", SITE.sha256),
                       "onboard.bundle install: error:", "not a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"] and (tmp_path / "afile").read_text() == "x"


def test_install_provisions_signing_pub_and_never_swaps_another_key(bundle: Path, other_bundle: Path,
                                                                   keys: tuple[Path, Path], tmp_path: Path) -> None:
    """`python -m onboard.bundle install --provision-pub` (what an ssh flash runs): ROOT/signing.pub, 0644."""
    root = tmp_path / "truck"
    base = ["--root", root, "--truck", "0", "--pub", keys[1], "--site-sha256", SITE.sha256, "--json"]
    first = onboard_bundle("install", bundle, *base, "--provision-pub")
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["pub_written"] is True
    pub = root / ob.PUB_NAME
    assert ob.load_public_key(pub).public_bytes_raw() == ob.load_public_key(keys[1]).public_bytes_raw()
    assert pub.stat().st_mode & 0o777 == 0o644
    assert not [p for p in root.iterdir() if ".tmp-" in p.name]
    again = onboard_bundle("install", bundle, *base, "--provision-pub")  # same key: left as it is
    assert again.returncode == 0 and json.loads(again.stdout)["pub_written"] is False

    stranger = tmp_path / "stranger.pub"
    stranger.write_bytes(ob.load_public_key(Ed25519PrivateKey.generate().public_key()).public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    pub.write_bytes(stranger.read_bytes())  # the truck trusts another key
    before = {p.name: os.readlink(p) if p.is_symlink() else None for p in root.iterdir()}
    one_line_error(onboard_bundle("install", other_bundle, *base, "--provision-pub"), "trusts another signing key",
                   "--replace-pub")
    assert pub.read_bytes() == stranger.read_bytes()
    assert {p.name: os.readlink(p) if p.is_symlink() else None for p in root.iterdir()} == before
    assert current_bundle(root).name == bid(bundle)

    replaced = onboard_bundle("install", other_bundle, *base, "--provision-pub", "--replace-pub")
    assert replaced.returncode == 0, replaced.stderr
    assert json.loads(replaced.stdout)["pub_written"] is True and pub.read_bytes() == keys[1].read_bytes()
    assert current_bundle(root).name == bid(other_bundle)
    same = onboard_bundle("install", other_bundle, *base, "--provision-pub", "--replace-pub")
    assert same.returncode == 0 and json.loads(same.stdout)["pub_written"] is False  # already that key
    one_line_error(onboard_bundle("install", bundle, *base, "--replace-pub"), "only with --provision-pub")


def test_install_with_a_fleet_key_writes_it_0600_and_refuses_a_bad_one(bundle: Path, keys: tuple[Path, Path],
                                                                      tmp_path: Path) -> None:
    """`python -m onboard.bundle install --fleet-key` (what an ssh flash with --fleet-key runs)."""
    root, key_file = tmp_path / "truck", tmp_path / "fleet.key"
    key_file.write_text(("ab" * 32) + "\n")
    base = ["--root", root, "--truck", "0", "--pub", keys[1], "--site-sha256", SITE.sha256, "--json"]
    (tmp_path / "short.key").write_bytes(b"\x01" * 31)
    one_line_error(onboard_bundle("install", bundle, *base, "--fleet-key", tmp_path / "short.key"),
                   "onboard.bundle install: error:", "short.key", "32 raw bytes or 64 hex digits")
    assert not root.exists()
    first = onboard_bundle("install", bundle, *base, "--fleet-key", key_file)
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["fleet_key_written"] is True
    held = root / ob.FLEET_KEY_NAME
    assert held.read_text() == "ab" * 32 + "\n" and held.stat().st_mode & 0o777 == 0o600
    (root / ob.FLEET_KEY_NAME).unlink()
    (root / ob.FLEET_KEY_NAME).mkdir()  # not a file: refused, the bundle stays as it was
    one_line_error(onboard_bundle("install", bundle, *base, "--fleet-key", key_file), "not a regular file")
    assert current_bundle(root).name == bid(bundle)


def test_install_without_provision_pub_writes_no_key(bundle: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    install(bundle, tmp_path / "truck", keys)
    assert not (tmp_path / "truck" / ob.PUB_NAME).exists()


def test_a_second_rollback_undoes_the_first(bundle: Path, other_bundle: Path, keys: tuple[Path, Path],
                                            tmp_path: Path) -> None:
    install(bundle, tmp_path, keys)
    install(other_bundle, tmp_path, keys)
    back = onboard_bundle("rollback", "--root", tmp_path)
    assert back.returncode == 0 and bid(bundle) in back.stdout
    assert rollback(tmp_path) == bid(other_bundle)
