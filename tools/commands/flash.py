"""``coophaul flash BUNDLE --target DIR|ssh://host/path --truck ID --pub KEY [--site SITE]``: install on a truck.

The bundle is verified here first (nothing is sent that the truck would refuse), then installed by
:func:`onboard.bundle.install_bundle` — in a local directory directly, or on a remote truck over
ssh/scp (BatchMode: keys only, never a password prompt), where ``python -m onboard.bundle install``
verifies it again after the transfer and switches ``current`` atomically. Either way ``ROOT/signing.pub``
(the key the runtime verifies with) is provisioned from the verifying key where the root has none; one
holding another key is refused, nothing installed, unless ``--replace-pub``. With ``--fleet-key`` the
fleet's MAVLink signing key becomes ``ROOT/fleet.key`` (mode 0600) in the same install.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import secrets
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from onboard.bundle import FLEET_KEY_NAME, PUB_NAME, check_fleet_key, install_bundle, load_public_key, verify_bundle
from onboard.bundle.install import INCOMING_NAME
from onboard.contract.observation import actor_io
from onboard.contract.site import load_site
from onboard.errors import CoophaulError
from onboard.links.mavlink_keys import save_key
from tools.cli import COMMANDS, check_dir_path

SSH_TIMEOUT_S = 300  # one ssh/scp step; a bundle is a few hundred KB
CONNECT_S = 30
_HOST = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*|[0-9A-Fa-f:.]*:[0-9A-Fa-f:.]*")
_USER = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]*")


class FlashError(CoophaulError):
    """A flash target is malformed or unreachable, or the remote install refused the bundle."""


@dataclass(frozen=True)
class SshTarget:
    user: str | None
    host: str
    port: int | None
    path: str

    @property
    def dest(self) -> str:
        return f"{self.user}@{self.host}" if self.user else self.host

    @property
    def scp_dest(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host  # scp's host:path needs IPv6 in brackets
        return f"{self.user}@{host}" if self.user else host

    @classmethod
    def parse(cls, url: str) -> SshTarget:
        parts = urlsplit(url)
        host = parts.hostname or ""
        if not _HOST.fullmatch(host):  # no leading '-': a host name must not read as an ssh option
            raise FlashError(f"--target: {url!r}: expected ssh://[user@]host[:port]/path")
        if parts.username is not None and not _USER.fullmatch(parts.username):
            raise FlashError(f"--target: {url!r}: bad user name")
        try:
            port = parts.port
        except ValueError:
            raise FlashError(f"--target: {url!r}: bad port") from None
        if not parts.path or parts.path == "/":
            raise FlashError(f"--target: {url!r}: give the truck's bundle root, e.g. ssh://truck1/opt/coophaul")
        return cls(parts.username, host, port, parts.path)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "flash",
        help=COMMANDS["flash"],
        description="Verify BUNDLE for one truck and site, then install it under the target root: "
        "ROOT/bundles/<id>/ and an atomically switched ROOT/current symlink (ROOT/previous keeps the "
        "last version for rollback). An interrupted flash leaves the previous version active. "
        "For ssh://[user@]host[:port]/ROOT the bundle is copied with scp and installed by "
        "`python -m onboard.bundle install` on the truck, which verifies it again. ROOT/signing.pub, the key "
        "the runtime verifies with, is written from the verifying key where the root has none; a root that "
        "trusts another key is refused (--replace-pub to replace it). --fleet-key installs the fleet's MAVLink "
        "signing key as ROOT/fleet.key (mode 0600) with it.",
    )
    p.add_argument("bundle", type=Path, metavar="BUNDLE", help="bundle directory from `coophaul export`")
    p.add_argument("--target", required=True, metavar="DIR|ssh://host/path", help="the truck's bundle root")
    p.add_argument("--truck", type=int, required=True, metavar="ID", help="the id of the truck being flashed")
    p.add_argument("--pub", type=Path, required=True, metavar="KEY", help="signing.pub to verify the bundle with")
    p.add_argument("--site", default="default", metavar="SITE",
                   help="the site the truck works on (shipped name or YAML path; default: default); the bundle "
                   "must be for it")
    p.add_argument("--replace-pub", action="store_true",
                   help=f"replace a ROOT/{PUB_NAME} that holds another key (the truck's trust anchor; its "
                   "previous bundle, signed with the old key, stops verifying)")
    p.add_argument("--reassign", action="store_true",
                   help="flash --truck onto a root installed for another truck (ROOT/truck_id): the root becomes "
                   "this truck's; without it such a root is refused, nothing changed")
    p.add_argument("--fleet-key", type=Path, metavar="KEYFILE",
                   help=f"also install this MAVLink signing key (`coophaul keys fleet`) as ROOT/{FLEET_KEY_NAME}, "
                   "mode 0600: the key the runtime signs with over --link mavlink (replaces another key there)")
    p.add_argument("--remote-python", metavar="CMD",
                   help="ssh only: the Python on the truck that has the truck's install, coophaul-onboard "
                   "(tools/setup.sh --onboard-wheel DIR builds its wheel; default python3)")
    p.add_argument("--remote-pub", metavar="PATH",
                   help="ssh only: verify on the truck with this key file already there (default: send --pub "
                   "along with the bundle)")
    p.add_argument("--ssh-config", type=Path, metavar="FILE", help="ssh only: ssh config file (ssh -F)")
    p.add_argument("--ssh-option", action="append", default=[], metavar="KEY=VALUE",
                   help="ssh only: extra ssh/scp -o option, repeatable (e.g. IdentityFile=~/.ssh/truck)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_flash)


def _check_target(args: argparse.Namespace) -> SshTarget | None:
    """Refuse a malformed target, or options that do not apply to it, before anything is read or written."""
    target = args.target
    if target.startswith("ssh://"):
        return SshTarget.parse(target)
    if "://" in target:
        raise FlashError(f"--target: {target!r}: only a directory or ssh://host/path")
    if not target.strip():
        raise FlashError("--target: empty; give the truck's bundle root, a directory or ssh://host/path")
    if re.match(r"[^/]*:", target):  # scp's host:path, which would be taken as a local relative path
        host, _, path = target.partition(":")
        raise FlashError(f"--target: {target!r} looks like scp's host:path; "
                         f"write ssh://{host}/{path.lstrip('/')} (or ./{target} for a local directory)")
    ssh_only = [name for name, given in (("--remote-python", args.remote_python is not None),
                                         ("--remote-pub", args.remote_pub is not None),
                                         ("--ssh-config", args.ssh_config is not None),
                                         ("--ssh-option", bool(args.ssh_option))) if given]
    if ssh_only:
        raise FlashError(f"{ssh_only[0]}: only for an ssh://host/path target, got local directory {target!r}")
    check_dir_path(target, "--target")
    return None


@contextlib.contextmanager
def _status(text: str) -> Iterator[Callable[[str], None]]:
    """A spinner on stderr (rich) where it is installed; on a truck's onboard-only install, plain lines."""
    try:
        from rich.console import Console
    except ModuleNotFoundError:
        def say(msg: str) -> None:
            print(msg, file=sys.stderr, flush=True)

        say(text)
        yield say
        return
    with Console(stderr=True).status(text) as status:
        yield status.update


def cmd_flash(args: argparse.Namespace) -> int:
    ssh_target = _check_target(args)
    site = load_site(args.site)
    pub = load_public_key(args.pub)
    fleet_key = None if args.fleet_key is None else check_fleet_key(args.fleet_key)
    with _status("verifying the bundle...") as update:
        # refuse here, before anything is sent
        info = verify_bundle(args.bundle, pub, args.truck, site.sha256, actor_io=actor_io(site))
        if ssh_target is not None:
            result = flash_ssh(args, ssh_target, site.sha256, update, fleet_key)
        else:
            result = install_bundle(args.bundle, args.target, args.truck, pub, site.sha256, provision_pub=True,
                                    replace_pub=args.replace_pub, fleet_key=fleet_key,
                                    reassign=args.reassign).as_json()
    result = {"target": args.target, "truck": args.truck, **result}
    if args.json:
        print(json.dumps(result))
    elif result.get("unchanged"):
        print(f"truck {args.truck} at {args.target}: bundle {info.bundle_id} already current")
    else:
        print(f"flashed bundle {info.bundle_id} to truck {args.truck} at {args.target} "
              f"(previous: {result.get('previous') or 'none'})")
    if result.get("pub_written") and not args.json:
        print(f"wrote {args.target.rstrip('/')}/{PUB_NAME} (the key the runtime verifies with)")
    if fleet_key is not None and not args.json:
        print(f"{'wrote' if result.get('fleet_key_written') else 'kept'} {args.target.rstrip('/')}/{FLEET_KEY_NAME} "
              "(the fleet's MAVLink signing key)")
    return 0


def _ssh_opts(args: argparse.Namespace) -> list[str]:
    opts = ["-o", "BatchMode=yes", "-o", "ConnectTimeout=10"]
    if args.ssh_config is not None:
        opts = ["-F", str(args.ssh_config), *opts]
    for o in args.ssh_option:
        if "=" not in o or o.startswith("-"):
            raise FlashError(f"--ssh-option: {o!r}: expected KEY=VALUE")
        opts += ["-o", o]
    return opts


def _run(cmd: list[str], what: str) -> str:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=SSH_TIMEOUT_S, stdin=subprocess.DEVNULL)
    except FileNotFoundError:
        raise FlashError(f"{cmd[0]}: not installed (flashing over ssh needs the OpenSSH client)") from None
    except subprocess.TimeoutExpired:
        raise FlashError(f"{what}: no answer within {SSH_TIMEOUT_S} s") from None
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        raise FlashError(f"{what}: {lines[-1] if lines else f'exit code {proc.returncode}'}")
    return proc.stdout


def _install_failed(exc: FlashError, python: str) -> FlashError:
    """The remote install's error, with what to do where the truck's Python lacks (this) coophaul."""
    msg = str(exc)
    if ("No module named" in msg and "onboard" in msg) or msg.endswith("not found"):
        return FlashError(f"{msg} ({python} on the truck has no coophaul runtime: pip install the wheel of "
                          "`tools/setup.sh --onboard-wheel DIR` there, or pass --remote-python CMD, e.g. "
                          "--remote-python /opt/coophaul/venv/bin/python)")
    if "unrecognized arguments" in msg:
        return FlashError(f"{msg} (the truck's coophaul is older than this one; upgrade it there)")
    return exc


@contextlib.contextmanager
def _ssh_master(opts: list[str], port: list[str], target: SshTarget) -> Iterator[list[str]]:
    """One authenticated connection for the whole flash; each ssh/scp call rides it (ssh ControlMaster).

    The master runs in the foreground as our child (not ``-f``), so it is always ours to stop.
    """
    with tempfile.TemporaryDirectory(prefix="coophaul-ssh-") as tmp:
        sock = f"{tmp}/mux"
        mux = ["-o", f"ControlPath={sock}"]
        with open(f"{tmp}/log", "w+b") as log:
            try:
                master = subprocess.Popen(
                    ["ssh", *opts, *mux, "-o", "ControlMaster=yes", "-N", *(["-p", *port] if port else []), "--",
                     target.dest], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log)
            except FileNotFoundError:
                raise FlashError("ssh: not installed (flashing over ssh needs the OpenSSH client)") from None
            try:
                deadline = time.monotonic() + CONNECT_S
                while not os.path.exists(sock):  # ssh creates the socket once it has authenticated
                    if master.poll() is not None:
                        log.seek(0)
                        lines = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
                        raise FlashError(f"ssh {target.dest}: {lines[-1] if lines else 'connection failed'}")
                    if time.monotonic() > deadline:
                        raise FlashError(f"ssh {target.dest}: no connection within {CONNECT_S} s")
                    time.sleep(0.02)
                yield [*mux, "-o", "ControlMaster=no"]
            finally:
                master.terminate()
                try:
                    master.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    master.kill()
                    master.wait()


def flash_ssh(args: argparse.Namespace, target: SshTarget, site_sha256: str, say: Callable[[str], None],
              fleet_key: bytes | None = None) -> dict:
    """Copy the bundle to ROOT/incoming/<random>/ on the truck, install it from there, remove the copy
    (and the fleet key's, which travels in the same directory, mode 0600).

    Three ssh sessions on one connection: mkdir, one recursive scp, install-and-clean-up.
    """
    opts = _ssh_opts(args)
    port = [str(target.port)] if target.port else []
    root = target.path.rstrip("/") or "/"
    token = secrets.token_hex(8)
    incoming = f"{root}/{INCOMING_NAME}/{token}"  # swept by a later install should this flash be killed
    q = shlex.quote
    with tempfile.TemporaryDirectory(prefix="coophaul-flash-") as tmp:
        parcel = Path(tmp) / token  # what lands at ROOT/incoming/<token>: bundle/ and, by default, signing.pub
        shutil.copytree(args.bundle, parcel / "bundle", symlinks=True)  # exactly what verified (symlinks stay links)
        remote_pub = args.remote_pub
        if remote_pub is None:  # verify on the truck with the key the operator named here
            shutil.copyfile(args.pub, parcel / "signing.pub")
            remote_pub = f"{incoming}/signing.pub"
        fleet_arg = ""
        if fleet_key is not None:  # scp creates it with this mode; the parcel's directory is ours alone meanwhile
            save_key(parcel / FLEET_KEY_NAME, fleet_key)
            fleet_arg = f"--fleet-key {q(incoming + '/' + FLEET_KEY_NAME)} "
        say(f"connecting to {target.dest}...")
        with _ssh_master(opts, port, target) as mux:
            ssh = ["ssh", *opts, *mux, *(["-p", *port] if port else []), "--", target.dest]
            scp = ["scp", "-B", "-q", "-r", *opts, *mux, *(["-P", *port] if port else []), "--"]
            made = _run([*ssh, f"[ -d {q(root)} ] || echo root; [ -d {q(root + '/incoming')} ] || echo incoming; "
                               f"mkdir -p -- {q(root + '/incoming')}"], f"ssh {target.dest}").split()
            done = False
            try:
                say(f"copying the bundle to {target.dest}:{incoming}...")
                _run([*scp, str(parcel), f"{target.scp_dest}:{root}/incoming/"], f"scp to {target.dest}")
                say(f"installing on {target.dest}...")
                python = " ".join(q(w) for w in shlex.split(args.remote_python or "python3"))
                install = (f"{python} -m onboard.bundle install {q(incoming + '/bundle')} --root {q(root)} "
                           f"--truck {int(args.truck)} --pub {q(remote_pub)} --site-sha256 {q(site_sha256)} "
                           f"--provision-pub {'--replace-pub ' if args.replace_pub else ''}"
                           f"{'--reassign ' if args.reassign else ''}{fleet_arg}--json")
                try:
                    out = _run([*ssh, f"{install}; rc=$?; rm -rf -- {q(incoming)}; exit $rc"],
                               f"install on {target.dest}")
                except FlashError as exc:
                    raise _install_failed(exc, python) from None
                done = True
            finally:
                if not done:  # best effort: never mask the real error; rmdir removes only what stayed empty
                    undo = [f"rm -rf -- {q(incoming)}"]
                    undo += [f"rmdir -- {q(root + '/incoming')}"] if "incoming" in made else []
                    undo += [f"rmdir -- {q(root)}"] if "root" in made else []
                    with contextlib.suppress(OSError, subprocess.TimeoutExpired):
                        subprocess.run([*ssh, "{ " + "; ".join(undo) + "; } 2>/dev/null"], capture_output=True,
                                       timeout=60, stdin=subprocess.DEVNULL)
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        raise FlashError(f"install on {target.dest}: unexpected answer {out.strip()[:80]!r}") from None
