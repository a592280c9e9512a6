"""``coophaul keys new --out DIR``: the Ed25519 key pair that signs bundles.

``signing.key`` (PKCS#8 PEM, unencrypted, mode 0600) stays on the workstation that exports;
``signing.pub`` (SubjectPublicKeyInfo PEM) goes onto every truck, which installs only bundles
it verifies.

``coophaul keys fleet --out DIR``: ``fleet.key``, the MAVLink 2 signing key the whole fleet shares
(64 hex digits, mode 0600), for ``--link mavlink``: into every truck's root and to the monitor.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import stat
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from onboard.bundle import FLEET_KEY_NAME, PUB_NAME, key_id
from onboard.errors import CoophaulError
from onboard.links.mavlink_keys import generate_key, save_key
from tools.cli import COMMANDS

PRIVATE = "signing.key"
PUBLIC = PUB_NAME  # the name `coophaul flash --pub` installs it under, the runtime's default
FLEET = FLEET_KEY_NAME


class SigningKeyError(CoophaulError):
    """A signing key is missing, unreadable, too widely readable, or would be overwritten."""


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise SigningKeyError(f"--out: not a directory, got {str(out)!r}")


def _make_out(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SigningKeyError(f"--out: cannot create directory {str(out)!r} ({exc.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise SigningKeyError(f"--out: directory not writable, got {str(out)!r}")


def new_keypair(out: str | os.PathLike, force: bool = False) -> tuple[Path, Path, str]:
    """Write ``signing.key`` and ``signing.pub`` into ``out``; returns their paths and the key id."""
    out = Path(out)
    _check_out(out)
    priv_path, pub_path = out / PRIVATE, out / PUBLIC
    for p in (priv_path, pub_path):  # both checked before either is written: never a half-replaced pair
        if p.exists() and not p.is_file():
            raise SigningKeyError(f"{p}: exists and is not a regular file; remove it first")
        if p.exists() and not force:
            raise SigningKeyError(f"{p}: already exists (a bundle signed with a new key will not verify on trucks "
                            "that hold the old signing.pub); pass --force to replace it")
    _make_out(out)
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    with contextlib.suppress(FileNotFoundError):
        priv_path.unlink()
    fd = os.open(priv_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never readable by others, not even briefly
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write(pem)
    pub_path.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                       serialization.PublicFormat.SubjectPublicKeyInfo))
    return priv_path, pub_path, key_id(key.public_key())


def new_fleet_key(out: str | os.PathLike, force: bool = False) -> Path:
    """Write a fresh MAVLink signing key to ``out/fleet.key`` (hex, mode 0600); returns its path."""
    out = Path(out)
    _check_out(out)
    path = out / FLEET
    if os.path.lexists(path) and not path.is_file():
        raise SigningKeyError(f"{path}: exists and is not a regular file; remove it first")
    if path.exists() and not force:
        raise SigningKeyError(f"{path}: already exists (trucks and the monitor holding it would stop hearing a "
                              "fleet signed with a new one); pass --force to replace it")
    _make_out(out)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # a fresh file: an old one's wider mode must not carry over
    try:
        save_key(path, generate_key())
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot write the key ({exc.strerror})") from None
    return path


def load_signing_key(path: str | os.PathLike) -> Ed25519PrivateKey:
    """The private key at ``path``; refuses one that others may read, as ssh does."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except FileNotFoundError:
        raise SigningKeyError(f"{path}: no such key file (create one with `coophaul keys new --out DIR`)") from None
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read key ({exc.strerror})") from None
    if b"PUBLIC KEY-----" in data:  # checked before the permissions: chmod advice is wrong for a public key
        raise SigningKeyError(f"{path}: a public key, not the private signing key (pass signing.key, not "
                              "signing.pub)")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(f"{path}: permissions {stat.S_IMODE(mode):04o} let others read the signing key; "
                        f"run `chmod 600 {path}`")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        why = "passphrase-protected keys are not supported" if "encrypted" in str(exc).lower() else "not PEM"
        raise SigningKeyError(f"{path}: not an Ed25519 private key ({why})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningKeyError(f"{path}: not an Ed25519 private key (coophaul signs with Ed25519)")
    return key


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "keys",
        help=COMMANDS["keys"],
        description="Bundle signing keys. `keys new` writes signing.key (private, mode 0600: keep it on the "
        "exporting machine) and signing.pub (`coophaul flash --pub` verifies bundles with it and puts it on "
        "the truck as ROOT/signing.pub). `keys fleet` writes fleet.key (mode 0600), the MAVLink 2 signing key "
        "the fleet shares for --link mavlink: `coophaul flash --fleet-key` installs it as every truck's "
        "ROOT/fleet.key; the monitor takes it as --key.",
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    n = actions.add_parser("new", help="generate signing.key and signing.pub in a directory")
    n.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory to write the pair into")
    n.add_argument("--force", action="store_true", help="replace an existing pair (old bundles stop verifying)")
    n.add_argument("--json", action="store_true", help="print the result as JSON")
    n.set_defaults(func=cmd_new)
    f = actions.add_parser("fleet", help=f"generate {FLEET}, the MAVLink signing key the fleet shares")
    f.add_argument("--out", type=Path, required=True, metavar="DIR", help=f"directory to write {FLEET} into")
    f.add_argument("--force", action="store_true", help="replace an existing key (every truck needs the new one)")
    f.add_argument("--json", action="store_true", help="print the result as JSON")
    f.set_defaults(func=cmd_fleet)


def cmd_new(args: argparse.Namespace) -> int:
    priv, pub, kid = new_keypair(args.out, force=args.force)
    if args.json:
        print(json.dumps({"private": str(priv), "public": str(pub), "key_id": kid}))
    else:
        print(f"wrote {priv} (private, 0600) and {pub} (public); key id {kid}")
        print(f"export with: coophaul export RUN_DIR --out BUNDLE --key {priv}")
    return 0


def cmd_fleet(args: argparse.Namespace) -> int:
    path = new_fleet_key(args.out, force=args.force)
    if args.json:
        print(json.dumps({"fleet_key": str(path)}))
    else:
        print(f"wrote {path} (0600); install it on every truck as ROOT/{FLEET} with coophaul flash ... --fleet-key "
              f"{path}, and give it to the monitor: coophaul monitor --link mavlink --key {path}")
    return 0
