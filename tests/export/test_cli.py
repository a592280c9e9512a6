"""The commands as a user runs them: `python -m tools keys|export|flash`, exit codes and one-line errors."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.bundle import current_bundle, load_public_key, verify_bundle, write_manifest
from onboard.links.mavlink_keys import load_key
from onboard.runtime.config import RuntimeConfig
from onboard.runtime.loop import load_actor
from tests.export.conftest import SEEDS, SITE
from tools.cli import main
from tools.commands.keys import load_signing_key, new_keypair

REPO = Path(__file__).resolve().parents[2]


def coophaul(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools", *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_keys_new_writes_a_private_0600_key_and_a_public_key(tmp_path: Path) -> None:
    proc = coophaul("keys", "new", "--out", tmp_path / "k", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    priv, pub = Path(out["private"]), Path(out["public"])
    assert (priv.name, pub.name) == ("signing.key", "signing.pub")
    assert stat.S_IMODE(priv.stat().st_mode) == 0o600
    key = load_signing_key(priv)
    assert load_public_key(pub).public_bytes_raw() == key.public_key().public_bytes_raw()
    before = priv.read_bytes()
    one_line_error(coophaul("keys", "new", "--out", tmp_path / "k"), "already exists", "--force")
    assert priv.read_bytes() == before
    assert coophaul("keys", "new", "--out", tmp_path / "k", "--force").returncode == 0
    assert priv.read_bytes() != before


@pytest.mark.parametrize(("out", "needle"), [
    ("FILE", "--out: not a directory"),
    ("FILE/sub", "--out: cannot create directory"),
    ("/proc/coophaul-keys", "--out: cannot create directory"),
    ("KEYS", "signing.pub: exists and is not a regular file"),
])
def test_keys_new_refuses_a_bad_out_before_writing(tmp_path: Path, out: str, needle: str) -> None:
    (tmp_path / "FILE").write_text("x")
    (tmp_path / "KEYS" / "signing.pub").mkdir(parents=True)  # a directory where the public key goes
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    one_line_error(coophaul("keys", "new", "--out", out.replace("FILE", str(tmp_path / "FILE")).replace(
        "KEYS", str(tmp_path / "KEYS")), "--force"), "coophaul keys: error:", needle)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # no signing.key written


def test_export_without_a_key_says_to_run_keys_new(run_dir: Path, tmp_path: Path) -> None:
    one_line_error(coophaul("export", run_dir, "--out", tmp_path / "b"), "coophaul keys new", "--key")
    assert not (tmp_path / "b").exists()
    usage = coophaul("export", "--help").stdout.split("\n\n")[0]
    assert " --key KEYFILE " in usage and "[--key" not in usage  # shown as required, as it is


def test_export_refuses_a_key_others_can_read(run_dir: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    loose = tmp_path / "loose.key"
    loose.write_bytes(keys[0].read_bytes())
    os.chmod(loose, 0o644)
    one_line_error(coophaul("export", run_dir, "--out", tmp_path / "b", "--key", loose), "chmod 600")
    one_line_error(coophaul("export", run_dir, "--out", tmp_path / "b", "--key", tmp_path / "nope.key"),
                   "no such key file", "coophaul keys new")


def test_export_refuses_a_public_key_and_an_unwritable_out(run_dir: Path, keys: tuple[Path, Path],
                                                           tmp_path: Path) -> None:
    pub = tmp_path / "signing.pub"
    pub.write_bytes(keys[1].read_bytes())
    os.chmod(pub, 0o644)
    proc = coophaul("export", run_dir, "--out", tmp_path / "b", "--key", pub)
    one_line_error(proc, "a public key, not the private signing key")
    assert "chmod" not in proc.stderr and not (tmp_path / "b").exists()
    one_line_error(coophaul("export", run_dir, "--out", "/proc/coophaul-b1", "--key", keys[0]),
                   "coophaul export: error: --out: cannot create '/proc/coophaul-b1'")


def test_export_cli_writes_a_bundle_that_verifies(run_dir: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    proc = coophaul("export", run_dir, "--out", tmp_path / "b", "--key", keys[0], "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert (out["swarm"], out["seed"]) == (1, SEEDS[1]) and "fewest" in out["reason"]
    assert out["files"] == ["manifest.json", "manifest.sig", "truck_0.onnx", "truck_1.onnx"]
    for truck in range(SITE.n_trucks):
        verify_bundle(tmp_path / "b", keys[1], truck, SITE.sha256)


def test_export_human_output_and_errors(run_dir: Path, keys: tuple[Path, Path], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """In-process (torch is loaded once): the summary a user reads, and refusals as the CLI prints them."""
    assert main(["export", str(run_dir), "--out", str(tmp_path / "c"), "--key", str(keys[0]), "--swarm", "0"]) == 0
    assert capsys.readouterr().out.startswith("swarm 0 (seed 3): chosen with --swarm\nwrote ")
    assert main(["export", str(run_dir), "--out", str(tmp_path / "b"), "--key", str(keys[0]), "--swarm", "9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--swarm: index 9 out of range" in err
    one_line_error(coophaul("export", tmp_path / "nope", "--out", tmp_path / "b", "--key", keys[0]),
                   "no such run directory")


def test_flash_to_a_local_directory(bundle: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    root = tmp_path / "truck1"
    proc = coophaul("flash", bundle, "--target", root, "--truck", "1", "--pub", keys[1], "--site", "default",
                    "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["previous"] is None
    verify_bundle(current_bundle(root), keys[1], 1, SITE.sha256)
    again = coophaul("flash", bundle, "--target", root, "--truck", "1", "--pub", keys[1], "--site", "default")
    assert again.returncode == 0 and "already current" in again.stdout
    for args, needle in ((["--truck", "4", "--site", "default"], "no model for truck 4"),
                         (["--truck", "1", "--site", "three-trucks"], "bundle is for site")):
        one_line_error(coophaul("flash", bundle, "--target", tmp_path / "other", "--pub", keys[1], *args), needle)
        assert not (tmp_path / "other").exists()  # refused before anything was written


def test_flash_provisions_signing_pub_so_the_runtime_verifies_with_its_default(bundle: Path, other_bundle: Path,
                                                                              keys: tuple[Path, Path],
                                                                              tmp_path: Path) -> None:
    """README's flash -> onboard steps: `onboard --root ROOT` reads ROOT/signing.pub unless told otherwise."""
    root = tmp_path / "t0"
    proc = coophaul("flash", bundle, "--target", root, "--truck", "0", "--pub", keys[1], "--site", "default")
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {root}/signing.pub" in proc.stdout
    config = RuntimeConfig(root=root, truck=0)
    assert config.pub_path == root / "signing.pub" and stat.S_IMODE(config.pub_path.stat().st_mode) == 0o644
    _, bundle_id = load_actor(root, config.pub_path, 0, SITE)
    assert bundle_id == current_bundle(root).name

    _, stranger, _ = new_keypair(tmp_path / "stranger")
    (root / "signing.pub").write_bytes(stranger.read_bytes())  # this truck trusts another key
    before = sorted((str(p.relative_to(root)), p.is_symlink() and os.readlink(p)) for p in root.rglob("*"))
    one_line_error(coophaul("flash", other_bundle, "--target", root, "--truck", "0", "--pub", keys[1], "--site",
                            "default"), "coophaul flash: error:", "trusts another signing key", "--replace-pub")
    assert sorted((str(p.relative_to(root)), p.is_symlink() and os.readlink(p)) for p in root.rglob("*")) == before
    assert (root / "signing.pub").read_bytes() == stranger.read_bytes()

    replaced = coophaul("flash", other_bundle, "--target", root, "--truck", "0", "--pub", keys[1], "--site",
                        "default", "--replace-pub", "--json")
    assert replaced.returncode == 0, replaced.stderr
    assert json.loads(replaced.stdout)["pub_written"] is True
    assert load_actor(root, config.pub_path, 0, SITE)[1] == json.loads(replaced.stdout)["bundle_id"]


def test_keys_fleet_writes_a_0600_mavlink_key_and_refuses_to_overwrite(tmp_path: Path) -> None:
    proc = coophaul("keys", "fleet", "--out", tmp_path / "k")
    assert proc.returncode == 0, proc.stderr
    key_file = tmp_path / "k" / "fleet.key"
    assert len(proc.stdout.splitlines()) == 1
    assert "ROOT/fleet.key" in proc.stdout and f"coophaul monitor --link mavlink --key {key_file}" in proc.stdout
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    before = load_key(key_file)
    assert len(before) == 32
    one_line_error(coophaul("keys", "fleet", "--out", tmp_path / "k"), "coophaul keys: error:", "already exists",
                   "--force")
    assert load_key(key_file) == before
    key_file.chmod(0o644)
    forced = coophaul("keys", "fleet", "--out", tmp_path / "k", "--force", "--json")
    assert forced.returncode == 0 and json.loads(forced.stdout) == {"fleet_key": str(key_file)}
    assert load_key(key_file) != before and stat.S_IMODE(key_file.stat().st_mode) == 0o600


def test_flash_refuses_a_root_installed_for_another_truck_unless_reassigned(bundle: Path, other_bundle: Path,
                                                                          keys: tuple[Path, Path],
                                                                          tmp_path: Path) -> None:
    """A bundle holds every truck's actor, so a wrong --truck verifies: ROOT/truck_id is what refuses it."""
    root = tmp_path / "t0"
    base = ["--target", root, "--pub", keys[1], "--site", "default"]
    assert coophaul("flash", bundle, *base, "--truck", "0").returncode == 0
    before = sorted((str(p.relative_to(root)), p.is_symlink() and os.readlink(p)) for p in root.rglob("*"))
    for src in (bundle, other_bundle):  # the same bundle again, or a new one: the same refusal
        one_line_error(coophaul("flash", src, *base, "--truck", "1"), "coophaul flash: error:",
                       "installed for truck 0", "not truck 1", "--reassign")
        assert sorted((str(p.relative_to(root)), p.is_symlink() and os.readlink(p)) for p in root.rglob("*")) == before
    assert (root / "truck_id").read_text() == "0\n"
    moved = coophaul("flash", other_bundle, *base, "--truck", "1", "--reassign", "--json")
    assert moved.returncode == 0, moved.stderr
    assert (root / "truck_id").read_text() == "1\n" and load_actor(root, root / "signing.pub", 1, SITE)[1] == \
        json.loads(moved.stdout)["bundle_id"]


def test_rollback_refuses_a_bundle_the_runtime_would_not_start(bundle: Path, other_bundle: Path,
                                                               keys: tuple[Path, Path], tmp_path: Path) -> None:
    """After --replace-pub the previous bundle is signed with the old key: rolling back to it would leave a truck
    that refuses to start, so the rollback is refused and current kept; a good previous one rolls back."""
    root = tmp_path / "t0"
    base = ["--target", root, "--truck", "0", "--site", "default"]
    assert coophaul("flash", bundle, *base, "--pub", keys[1]).returncode == 0
    assert coophaul("flash", other_bundle, *base, "--pub", keys[1]).returncode == 0
    ok = subprocess.run([sys.executable, "-m", "onboard.bundle", "rollback", "--root", str(root)], cwd=REPO,
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and current_bundle(root).name == load_actor(root, root / "signing.pub", 0, SITE)[1]

    new_priv, new_pub, _ = new_keypair(tmp_path / "new")
    resigned = tmp_path / "resigned"
    shutil.copytree(other_bundle, resigned)
    manifest = json.loads((resigned / "manifest.json").read_text())
    write_manifest(resigned, {k: v for k, v in manifest.items() if k not in ("files", "key_id")},
                   load_signing_key(new_priv))
    assert coophaul("flash", resigned, *base, "--pub", new_pub, "--replace-pub").returncode == 0
    current = current_bundle(root)
    refused = subprocess.run([sys.executable, "-m", "onboard.bundle", "rollback", "--root", str(root)], cwd=REPO,
                             capture_output=True, text=True, timeout=60)
    one_line_error(refused, "onboard.bundle rollback: error:", "cannot roll back to bundle", "would not start",
                   "signature does not verify", "--replace-pub", "left as it is")
    assert current_bundle(root) == current and load_actor(root, root / "signing.pub", 0, SITE)[1] == current.name


def test_flash_installs_the_fleet_key_the_mavlink_runtime_reads(bundle: Path, other_bundle: Path,
                                                               keys: tuple[Path, Path], tmp_path: Path) -> None:
    """`flash --fleet-key`: ROOT/fleet.key (0600), the runtime's default --key; kept when the same, replaced by
    another (a rotation); a bad key file refused before anything is written."""
    assert coophaul("keys", "fleet", "--out", tmp_path / "k").returncode == 0
    key_file, root = tmp_path / "k" / "fleet.key", tmp_path / "t0"
    base = ["--target", root, "--truck", "0", "--pub", keys[1], "--site", "default"]
    proc = coophaul("flash", bundle, *base, "--fleet-key", key_file)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {root}/fleet.key (the fleet's MAVLink signing key)" in proc.stdout
    config = RuntimeConfig(root=root, truck=0)
    assert config.key_path == root / "fleet.key" and stat.S_IMODE(config.key_path.stat().st_mode) == 0o600
    assert load_key(config.key_path) == load_key(key_file)
    assert not [p for p in root.iterdir() if ".tmp-" in p.name]
    again = coophaul("flash", bundle, *base, "--fleet-key", key_file, "--json")
    assert again.returncode == 0 and json.loads(again.stdout)["fleet_key_written"] is False
    assert "kept" in coophaul("flash", bundle, *base, "--fleet-key", key_file).stdout

    assert coophaul("keys", "fleet", "--out", tmp_path / "k", "--force").returncode == 0  # the fleet's key rotated
    rotated = coophaul("flash", other_bundle, *base, "--fleet-key", key_file, "--json")
    assert rotated.returncode == 0, rotated.stderr
    assert json.loads(rotated.stdout)["fleet_key_written"] is True and load_key(config.key_path) == load_key(key_file)
    assert coophaul("flash", bundle, *base, "--json").returncode == 0  # without --fleet-key: left as it is
    assert load_key(config.key_path) == load_key(key_file)

    (tmp_path / "bad.key").write_text("not a key\n")
    for bad, needle in ((tmp_path / "bad.key", "64 hex digits"), (tmp_path / "missing.key", "cannot read")):
        one_line_error(coophaul("flash", bundle, "--target", tmp_path / "t1", "--truck", "1", "--pub", keys[1],
                                "--site", "default", "--fleet-key", bad), "coophaul flash: error:", str(bad), needle)
        assert not (tmp_path / "t1").exists()  # refused before anything was written


@pytest.mark.parametrize(("out", "needle"), [
    ("FILE", "--out: not a directory"),
    ("FILE/sub", "--out: cannot create directory"),
    ("KEYS", "fleet.key: exists and is not a regular file"),
])
def test_keys_fleet_refuses_a_bad_out_before_writing(tmp_path: Path, out: str, needle: str) -> None:
    (tmp_path / "FILE").write_text("x")
    (tmp_path / "KEYS" / "fleet.key").mkdir(parents=True)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    one_line_error(coophaul("keys", "fleet", "--out", out.replace("FILE", str(tmp_path / "FILE")).replace(
        "KEYS", str(tmp_path / "KEYS")), "--force"), "coophaul keys: error:", needle)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize(("target", "extra", "needle"), [
    ("", [], "--target: empty"),
    ("  ", [], "--target: empty"),
    ("truck1:/opt/coophaul", [], "ssh://truck1/opt/coophaul"),
    ("truck1:rel", [], "ssh://truck1/rel"),
    ("FILE", [], "is not a directory"),
    ("FILE/sub", [], "is not a directory"),
    ("DIR/t", ["--remote-python", "python3"], "--remote-python: only for an ssh://"),
    ("DIR/t", ["--remote-pub", "/x/signing.pub"], "--remote-pub: only for an ssh://"),
    ("DIR/t", ["--ssh-config", "/dev/null"], "--ssh-config: only for an ssh://"),
    ("DIR/t", ["--ssh-option", "Port=22"], "--ssh-option: only for an ssh://"),
])
def test_flash_refuses_a_bad_local_target(bundle: Path, keys: tuple[Path, Path], tmp_path: Path, target: str,
                                          extra: list[str], needle: str) -> None:
    work = tmp_path / "work"
    work.mkdir()
    (work / "FILE").write_text("x")
    target = target.replace("FILE", str(work / "FILE")).replace("DIR", str(work))
    proc = subprocess.run([sys.executable, "-m", "tools", "flash", str(bundle), "--target", target, "--truck", "0",
                           "--pub", str(keys[1]), "--site", "default", *extra], cwd=work,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=120)
    one_line_error(proc, "coophaul flash: error:", needle)
    assert sorted(p.name for p in work.iterdir()) == ["FILE"]  # nothing installed, not even in the cwd


def test_every_command_explains_itself() -> None:
    for cmd in ("export", "keys", "flash"):
        proc = coophaul(cmd, "--help")
        assert proc.returncode == 0 and len(proc.stdout) > 400, cmd
