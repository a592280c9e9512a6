"""`coophaul flash` over ssh, against a real OpenSSH server on 127.0.0.1 started for these tests.

The server has its own host key, accepts one client key made here, listens on 127.0.0.1 only, and
is stopped at the end. Where no sshd is installed the ssh tests are skipped (saying so); the local
target is tested in test_cli.py either way, and the flash's ssh steps (staging, install, clean-up) also run
against stand-in ``ssh``/``scp`` commands that run the remote side on this machine.
"""

from __future__ import annotations

import getpass
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from onboard.bundle import current_bundle, verify_bundle
from onboard.links.mavlink_keys import generate_key, load_key, save_key
from onboard.runtime.loop import load_actor
from tests.export.conftest import SITE
from tools.commands.keys import new_keypair

REPO = Path(__file__).resolve().parents[2]
SSHD = shutil.which("sshd") or "/usr/sbin/sshd"
# the truck's Python, running this checkout's onboard package (not whichever one the interpreter has installed)
REMOTE_PYTHON = f"env PYTHONPATH={REPO} {sys.executable}"
NO_COOPHAUL = f"{sys.executable} -I -S"  # a Python on the truck without coophaul (no site-packages, no cwd)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Server:
    port: int
    user: str
    client_opts: list[str]  # coophaul flash arguments that make ssh use this server's keys only


@pytest.fixture(scope="module")
def sshd(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    if not os.access(SSHD, os.X_OK) or shutil.which("ssh") is None or shutil.which("ssh-keygen") is None:
        pytest.skip(f"OpenSSH server not available ({SSHD} missing; apt install openssh-server to run this test)")
    if os.geteuid() == 0 and not os.path.isdir("/run/sshd"):
        pytest.skip("sshd run as root needs its privilege-separation directory /run/sshd, which is missing")
    d = tmp_path_factory.mktemp("sshd")
    for name in ("host_key", "client_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / name)], check=True)
    shutil.copy(d / "client_key.pub", d / "authorized_keys")
    port, user = free_port(), getpass.getuser()
    (d / "sshd_config").write_text(
        f"Port {port}\nListenAddress 127.0.0.1\nHostKey {d / 'host_key'}\nPidFile {d / 'sshd.pid'}\n"
        f"AuthorizedKeysFile {d / 'authorized_keys'}\nUsePAM no\nStrictModes no\nPasswordAuthentication no\n"
        f"KbdInteractiveAuthentication no\nPubkeyAuthentication yes\nPermitRootLogin prohibit-password\n"
        f"AllowUsers {user}\nSubsystem sftp internal-sftp\nLogLevel ERROR\n"
    )
    host_pub = (d / "host_key.pub").read_text().split()
    (d / "known_hosts").write_text(f"[127.0.0.1]:{port} {host_pub[0]} {host_pub[1]}\n")
    proc = subprocess.Popen([SSHD, "-f", str(d / "sshd_config"), "-D", "-e"], stdout=subprocess.DEVNULL,
                            stderr=open(d / "sshd.log", "wb"))  # noqa: SIM115  (closed with the process)
    try:
        deadline = time.monotonic() + 10
        while True:
            if proc.poll() is not None:
                pytest.skip(f"sshd did not start: {(d / 'sshd.log').read_text().strip()[:200]}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    pytest.skip("sshd did not listen within 10 s")
                time.sleep(0.05)
        opts = ["--ssh-config", "/dev/null"]
        for o in (f"IdentityFile={d / 'client_key'}", "IdentitiesOnly=yes", f"UserKnownHostsFile={d / 'known_hosts'}",
                  "GlobalKnownHostsFile=/dev/null", "StrictHostKeyChecking=yes"):
            opts += ["--ssh-option", o]
        yield Server(port, user, opts)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def flash(bundle: Path, target: str, *extra: str | Path, env: dict[str, str] | None = None
          ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools", "flash", str(bundle), "--target", target,
                           *map(str, extra)], cwd=REPO, capture_output=True, text=True, timeout=120, env=env)


def test_flash_over_ssh_installs_on_the_remote(sshd: Server, bundle: Path, other_bundle: Path,
                                               keys: tuple[Path, Path], tmp_path: Path) -> None:
    root = tmp_path / "truck root"  # a space: remote paths must be quoted
    target = f"ssh://{sshd.user}@127.0.0.1:{sshd.port}{root}"
    common = ["--truck", "1", "--pub", keys[1], "--remote-python", REMOTE_PYTHON,  # --site: the default one
              *sshd.client_opts, "--json"]
    fleet_key = tmp_path / "fleet.key"
    save_key(fleet_key, generate_key())
    first = flash(bundle, target, *common, "--fleet-key", fleet_key)
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["previous"] is None and json.loads(first.stdout)["pub_written"] is True
    assert json.loads(first.stdout)["fleet_key_written"] is True and load_key(root / "fleet.key") == load_key(fleet_key)
    assert (root / "fleet.key").stat().st_mode & 0o777 == 0o600
    verify_bundle(current_bundle(root), keys[1], 1, SITE.sha256)
    assert load_actor(root, root / "signing.pub", 1, SITE)[1] == current_bundle(root).name  # the runtime's default
    killed = root / "incoming" / "0123456789abcdef"  # the parcel of a flash killed mid-transfer two hours ago
    (killed / "bundle").mkdir(parents=True)
    os.utime(killed, (time.time() - 7200, time.time() - 7200))
    second = flash(other_bundle, target, *common)
    assert second.returncode == 0, second.stderr
    assert current_bundle(root).name == json.loads(second.stdout)["bundle_id"] != json.loads(first.stdout)["bundle_id"]
    assert list((root / "incoming").iterdir()) == []  # the transfer copies were removed, the old parcel swept


def test_the_remote_refuses_with_its_own_key_and_keeps_the_version(sshd: Server, bundle: Path, other_bundle: Path,
                                                                   keys: tuple[Path, Path], tmp_path: Path) -> None:
    """The truck verifies with the key it holds (--remote-pub): a bundle signed by another key is refused there."""
    root = tmp_path / "truck"
    target = f"ssh://{sshd.user}@127.0.0.1:{sshd.port}{root}"
    base = ["--truck", "0", "--pub", keys[1], "--site", "default", "--remote-python", REMOTE_PYTHON,
            *sshd.client_opts]
    assert flash(bundle, target, *base).returncode == 0
    before = current_bundle(root)
    _, stranger_pub, _ = new_keypair(tmp_path / "stranger")
    proc = flash(other_bundle, target, *base, "--remote-pub", stranger_pub)
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and "signature does not verify" in proc.stderr
    assert current_bundle(root) == before


def test_unreachable_host_is_a_one_line_error(bundle: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    if shutil.which("ssh") is None:
        pytest.skip("no ssh client")
    proc = flash(bundle, f"ssh://127.0.0.1:{free_port()}{tmp_path}", "--truck", "0", "--pub", keys[1],
                 "--site", "default", "--ssh-config", "/dev/null")
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and "ssh 127.0.0.1" in proc.stderr


def test_malformed_ssh_targets_are_refused(bundle: Path, keys: tuple[Path, Path]) -> None:
    for target in ("ssh://-oProxyCommand=touch%20x/p", "ssh://host", "ftp://host/x"):
        proc = flash(bundle, target, "--truck", "0", "--pub", keys[1], "--site", "default")
        assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, (target, proc.stderr)
        assert "--target" in proc.stderr


def test_a_truck_without_coophaul_names_remote_python_and_leaves_nothing(sshd: Server, bundle: Path,
                                                                         keys: tuple[Path, Path],
                                                                         tmp_path: Path) -> None:
    root = tmp_path / "fresh"
    proc = flash(bundle, f"ssh://{sshd.user}@127.0.0.1:{sshd.port}{root}", "--truck", "0", "--pub", keys[1],
                 "--site", "default", "--remote-python", NO_COOPHAUL, *sshd.client_opts)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "No module named" in proc.stderr and "--remote-python" in proc.stderr
    assert not root.exists()  # the root and its incoming/ that flash made are gone again


# --------------------------------------------------------------------------- stand-in ssh and scp

FAKE_SSH = """\
import os, subprocess, sys, time
argv = sys.argv[1:]
if "-N" in argv:  # the ControlMaster: 'authenticated' once its socket exists; runs until stopped
    sock = next(o.split("=", 1)[1] for o in argv if o.startswith("ControlPath="))
    open(sock, "w").close()
    while True:
        time.sleep(1)
cmd = argv[argv.index("--") + 2]
sys.exit(subprocess.run(["sh", "-c", cmd]).returncode)
"""
FAKE_SCP = """\
import shutil, sys
src, dest = sys.argv[sys.argv.index("--") + 1:]
path = dest.split(":", 1)[1]
shutil.copytree(src, path.rstrip("/") + "/" + src.rstrip("/").rsplit("/", 1)[-1], symlinks=True)
"""


@pytest.fixture
def fake_ssh(tmp_path: Path) -> dict[str, str]:
    """An environment whose ``ssh`` and ``scp`` run the 'remote' commands here, as sshd would."""
    bin_dir = tmp_path / "fake-bin"
    bin_dir.mkdir()
    for name, code in (("ssh", FAKE_SSH), ("scp", FAKE_SCP)):
        (bin_dir / name).write_text(f"#!{sys.executable}\n{code}")
        (bin_dir / name).chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "PYTHONPATH": str(REPO)}


def test_flash_over_ssh_provisions_signing_pub_and_refuses_another(fake_ssh: dict[str, str], bundle: Path,
                                                                   other_bundle: Path, keys: tuple[Path, Path],
                                                                   tmp_path: Path) -> None:
    root = tmp_path / "truck"
    target = f"ssh://truck{root}"
    base = ["--truck", "0", "--pub", keys[1], "--site", "default", "--remote-python", REMOTE_PYTHON]
    first = flash(bundle, target, *base, env=fake_ssh)
    assert first.returncode == 0, first.stderr
    assert f"wrote {target}/signing.pub" in first.stdout
    assert load_actor(root, root / "signing.pub", 0, SITE)[1] == current_bundle(root).name
    assert list((root / "incoming").iterdir()) == []

    _, stranger, _ = new_keypair(tmp_path / "stranger")
    (root / "signing.pub").write_bytes(stranger.read_bytes())
    before = current_bundle(root)
    proc = flash(other_bundle, target, *base, env=fake_ssh)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "trusts another signing key" in proc.stderr and "--replace-pub" in proc.stderr
    assert current_bundle(root) == before and (root / "signing.pub").read_bytes() == stranger.read_bytes()
    assert list((root / "incoming").iterdir()) == []

    replaced = flash(other_bundle, target, *base, "--replace-pub", "--json", env=fake_ssh)
    assert replaced.returncode == 0, replaced.stderr
    assert load_actor(root, root / "signing.pub", 0, SITE)[1] == json.loads(replaced.stdout)["bundle_id"]


@pytest.mark.parametrize("existing", [False, True])
def test_flash_over_ssh_to_a_truck_without_coophaul(fake_ssh: dict[str, str], bundle: Path, keys: tuple[Path, Path],
                                                    tmp_path: Path, existing: bool) -> None:
    """The error names --remote-python; the incoming/ (and root) that flash made are removed again."""
    root = tmp_path / "truck"
    if existing:
        root.mkdir()
        (root / "keep").write_text("x")
    proc = flash(bundle, f"ssh://truck{root}", "--truck", "0", "--pub", keys[1], "--site", "default",
                 "--remote-python", NO_COOPHAUL, env=fake_ssh)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "No module named" in proc.stderr and "--remote-python" in proc.stderr
    if existing:
        assert sorted(p.name for p in root.iterdir()) == ["keep"]
    else:
        assert not root.exists()
