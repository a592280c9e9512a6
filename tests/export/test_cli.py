"""The commands as a user runs them: `python -m tools keys|export|flash`, exit codes and one-line errors."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.bundle import current_bundle, load_public_key, verify_bundle
from tests.export.conftest import SEEDS, SITE
from tools.cli import main
from tools.commands.keys import load_signing_key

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


def test_export_without_a_key_says_to_run_keys_new(run_dir: Path, tmp_path: Path) -> None:
    one_line_error(coophaul("export", run_dir, "--out", tmp_path / "b"), "coophaul keys new", "--key")
    assert not (tmp_path / "b").exists()


def test_export_refuses_a_key_others_can_read(run_dir: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    loose = tmp_path / "loose.key"
    loose.write_bytes(keys[0].read_bytes())
    os.chmod(loose, 0o644)
    one_line_error(coophaul("export", run_dir, "--out", tmp_path / "b", "--key", loose), "chmod 600")
    one_line_error(coophaul("export", run_dir, "--out", tmp_path / "b", "--key", tmp_path / "nope.key"),
                   "no such key file", "coophaul keys new")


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


def test_every_command_explains_itself() -> None:
    for cmd in ("export", "keys", "flash"):
        proc = coophaul(cmd, "--help")
        assert proc.returncode == 0 and len(proc.stdout) > 400, cmd
