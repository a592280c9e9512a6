"""Signed model bundles: the format, its verification, and the atomic install on a truck.

A bundle is one flat directory::

    manifest.json    what the bundle is for, and the sha256 and size of every other file
    manifest.sig     Ed25519 signature (64 raw bytes) over the exact bytes of manifest.json
    truck_<id>.onnx  one actor per truck (see :mod:`onboard.policy`)

Nothing in a bundle is trusted until the signature over the manifest verifies with the
truck's public key; a model is trusted only when its hash matches the signed manifest, so
the signature covers every byte the truck will run. The signature is checked *before* the
manifest is parsed: garbage from an attacker never reaches the parser.

On a truck, under its ``root``::

    root/bundles/<id>/            verified copies; ``id`` = first 16 hex of sha256(manifest.json)
    root/current  -> bundles/<id>  the active bundle: a symlink, switched with os.replace
    root/previous -> bundles/<id>  the one before it, kept for :func:`rollback`
    root/truck_id                  the truck it was installed for (the runtime refuses another ``--truck``)
    root/signing.pub               the key the runtime verifies ``current`` with (written by an install
                                   with ``provision_pub`` when missing; a different one is never replaced
                                   unless asked)
    root/fleet.key                 the fleet's MAVLink signing key, mode 0600 (written by an install given one)

An install copies into a staging directory, verifies the copy (what is installed is what
was verified), renames it into ``bundles/`` and only then switches ``current``. Killed at
any point, it leaves ``current`` on the previous version; the next install sweeps the debris.

This module is part of the onboard runtime: numpy-free, torch-free, stdlib + cryptography.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import os
import random
import re
import shutil
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from onboard.errors import CoophaulError
from onboard.observation import LAYOUT_VERSION, ActorIO

FORMAT = 1
KIND = "coophaul-bundle"
MANIFEST = "manifest.json"
SIGNATURE = "manifest.sig"
SIGNATURE_SIZE = 64  # Ed25519
MAX_MANIFEST_BYTES = 1 << 20  # a real manifest is ~2 KB; refuse to read a huge one into memory
ID_LENGTH = 16
# bounds on what a manifest may claim: the parser's work must not depend on numbers an attacker picks
MAX_TRUCKS = 256
MAX_INT = 2**31 - 1
# metadata_props of every exported ONNX actor (all values are strings); the export writes them, the runtime checks them
MODEL_METADATA_KEYS = (
    "observation_layout_version", "observation_features", "action_names", "site", "site_sha256", "config_digest",
    "code_version", "truck_id", "trucks", "swarm_index", "swarm_seed", "obs_dim", "n_actions",
)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
_HEX64 = re.compile(r"[0-9a-f]{64}")
_KEY_ID = re.compile(r"[0-9a-f]{16}")
PUB_NAME = "signing.pub"  # ROOT/signing.pub: the runtime's default trust anchor (its --pub)
TRUCK_NAME = "truck_id"  # ROOT/truck_id: the truck the root was installed for; the runtime refuses another --truck
FLEET_KEY_NAME = "fleet.key"  # ROOT/fleet.key: the fleet's MAVLink signing key (the runtime's --key)

PublicKeyLike = Ed25519PublicKey | bytes | str | os.PathLike


class BundleError(CoophaulError):
    """A bundle is refused; the one-line message says which file or field and why."""

    def __init__(self, message: str) -> None:
        super().__init__(message.replace("\n", "\\n"))  # untrusted names must not break the one-line rule


@dataclass(frozen=True)
class BundleInfo:
    """A bundle that verified for one truck."""

    path: Path
    bundle_id: str
    truck: int
    model: Path  # this truck's actor
    manifest: dict[str, Any]

    @property
    def site(self) -> str:
        return str(self.manifest["site"])

    @property
    def site_sha256(self) -> str:
        return str(self.manifest["site_sha256"])

    @property
    def trucks(self) -> int:
        return int(self.manifest["trucks"])

    @property
    def obs_dim(self) -> int:
        return int(self.manifest["obs_dim"])

    @property
    def n_actions(self) -> int:
        return int(self.manifest["n_actions"])


@dataclass(frozen=True)
class InstallResult:
    bundle_id: str
    path: Path  # root/bundles/<id>
    previous: str | None  # id of the bundle that was current before, if any
    unchanged: bool  # the bundle was already current
    pub_written: bool = False  # root/signing.pub was written (provisioned or deliberately replaced)
    fleet_key_written: bool = False  # root/fleet.key was written (it held no key, or another one)

    def as_json(self) -> dict[str, Any]:
        return {"bundle_id": self.bundle_id, "path": str(self.path), "previous": self.previous,
                "unchanged": self.unchanged, "pub_written": self.pub_written,
                "fleet_key_written": self.fleet_key_written}


# --------------------------------------------------------------------------- keys and writing


def key_id(public_key: Ed25519PublicKey) -> str:
    """A short fingerprint of a public key, written into manifests so a mismatch can be named."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:ID_LENGTH]


def load_public_key(key: PublicKeyLike) -> Ed25519PublicKey:
    """An Ed25519 public key from a key object, PEM bytes, or a PEM file (``signing.pub``)."""
    if isinstance(key, Ed25519PublicKey):
        return key
    where = "public key"
    if not isinstance(key, bytes):
        where = str(key)
        try:
            key = Path(key).read_bytes()
        except OSError as exc:
            raise BundleError(f"{where}: cannot read public key ({exc.strerror or type(exc).__name__})") from None
    try:
        loaded = serialization.load_pem_public_key(key)
    except (ValueError, TypeError):
        loaded = None
    if not isinstance(loaded, Ed25519PublicKey):
        raise BundleError(f"{where}: not an Ed25519 public key in PEM form (make one with `coophaul keys new`)")
    return loaded


def bundle_id(manifest_data: bytes) -> str:
    """A bundle's name: the start of the sha256 of its exact manifest bytes (so of everything in it)."""
    return hashlib.sha256(manifest_data).hexdigest()[:ID_LENGTH]


def manifest_bytes(manifest: dict[str, Any]) -> bytes:
    """The one serialization of a manifest: the signature covers exactly these bytes."""
    return (json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()


def file_entry(path: Path) -> dict[str, Any]:
    return {"sha256": _sha256_file(path), "size": path.stat().st_size}


def write_manifest(bundle: Path, manifest: dict[str, Any], private_key: Ed25519PrivateKey) -> bytes:
    """Hash every file in ``bundle`` into ``manifest``, write it and its signature; returns the manifest bytes."""
    names = sorted(p.name for p in bundle.iterdir() if p.name not in (MANIFEST, SIGNATURE))
    body = {**manifest, "format": FORMAT, "kind": KIND, "key_id": key_id(private_key.public_key()),
            "files": {n: file_entry(bundle / n) for n in names}}
    data = manifest_bytes(body)
    (bundle / MANIFEST).write_bytes(data)
    (bundle / SIGNATURE).write_bytes(private_key.sign(data))
    return data


# --------------------------------------------------------------------------- verification


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


def _read_small(path: Path, limit: int, what: str, where: str) -> bytes:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise BundleError(f"{where}: no {path.name} ({what})") from None
    if not _regular(st):
        raise BundleError(f"{where}: {path.name} is not a regular file")
    if st.st_size > limit:
        raise BundleError(f"{where}: {path.name} is {st.st_size} bytes, more than {limit} (not a bundle file)")
    return path.read_bytes()


def _regular(st: os.stat_result) -> bool:
    return stat.S_ISREG(st.st_mode)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")  # ambiguous: two parsers could read two manifests
        out[k] = v
    return out


def _int_field(m: dict[str, Any], key: str, minimum: int, maximum: int = MAX_INT) -> int:
    v = m.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not minimum <= v <= maximum:
        raise BundleError(f"{MANIFEST}: {key} must be an integer in {minimum}..{maximum}, got {_short(v)}")
    return v


def _str_field(m: dict[str, Any], key: str) -> str:
    v = m.get(key)
    if not isinstance(v, str) or not v:
        raise BundleError(f"{MANIFEST}: {key} must be a non-empty string, got {_short(v)}")
    return v


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def parse_manifest(data: bytes) -> dict[str, Any]:
    """Parse and check a manifest's structure (not its signature, not the files). Raises BundleError."""
    try:
        m = json.loads(data.decode("utf-8"), object_pairs_hook=_no_duplicates)
    except UnicodeDecodeError:
        raise BundleError(f"{MANIFEST}: malformed (not UTF-8)") from None
    except json.JSONDecodeError as exc:
        raise BundleError(f"{MANIFEST}: malformed ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except ValueError as exc:  # a duplicate key, or an integer too long to convert
        raise BundleError(f"{MANIFEST}: malformed ({str(exc)[:80]})") from None
    except RecursionError:
        raise BundleError(f"{MANIFEST}: malformed (nested too deeply)") from None
    if not isinstance(m, dict):
        raise BundleError(f"{MANIFEST}: malformed (not a JSON object)")
    fmt = m.get("format")
    if fmt != FORMAT or isinstance(fmt, bool):
        raise BundleError(f"{MANIFEST}: format {_short(fmt)}, this runtime reads format {FORMAT}")
    if m.get("kind") != KIND:
        raise BundleError(f"{MANIFEST}: kind must be {KIND!r}, got {_short(m.get('kind'))}")
    _str_field(m, "site")
    _str_field(m, "created")
    if not isinstance(m.get("site_sha256"), str) or not _HEX64.fullmatch(m["site_sha256"]):
        raise BundleError(f"{MANIFEST}: site_sha256 must be 64 lowercase hex digits")
    trucks = _int_field(m, "trucks", 1, MAX_TRUCKS)
    _int_field(m, "layout_version", 1)
    _int_field(m, "obs_dim", 1)
    n_actions = _int_field(m, "n_actions", 1, 4096)
    names = m.get("action_names")
    if not isinstance(names, list) or len(names) != n_actions or not all(isinstance(x, str) for x in names):
        raise BundleError(f"{MANIFEST}: action_names must list {n_actions} strings")
    files = m.get("files")
    if not isinstance(files, dict):
        raise BundleError(f"{MANIFEST}: files must be a mapping of file name to sha256 and size")
    for name, entry in files.items():
        if not _NAME.fullmatch(name) or name in (MANIFEST, SIGNATURE):
            raise BundleError(f"{MANIFEST}: files: {_short(name)} is not a plain bundle file name")
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str) \
                or not _HEX64.fullmatch(entry["sha256"]):
            raise BundleError(f"{MANIFEST}: files.{name}.sha256 must be 64 lowercase hex digits")
        _int_field(entry, "size", 0)
    models = m.get("models")
    want = {str(i) for i in range(trucks)}
    if not isinstance(models, dict) or set(models) != want:
        raise BundleError(f"{MANIFEST}: models must map every truck id 0..{trucks - 1} to a file")
    for tid, name in models.items():
        if not isinstance(name, str) or name not in files:
            raise BundleError(f"{MANIFEST}: models.{tid} names {_short(name)}, which is not in files")
    return m


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """A bundle's manifest, structure-checked but *not* signature-checked (for local evaluation only)."""
    path = Path(path)
    data = _read_small(path / MANIFEST, MAX_MANIFEST_BYTES, "not a bundle", str(path))  # names the path itself
    try:
        return parse_manifest(data)
    except BundleError as exc:
        raise BundleError(f"{path}: {exc}") from None


def verify_bundle(
    path: str | os.PathLike,
    public_key: PublicKeyLike,
    truck: int,
    site_sha256: str,
    layout_version: int = LAYOUT_VERSION,
    *,
    actor_io: ActorIO | None = None,
) -> BundleInfo:
    """Check everything a truck must know before it runs a bundle; any doubt is a :class:`BundleError`.

    Order: signature over the raw manifest bytes, then the manifest's structure, then what it is
    for (truck, site, observation layout and, given ``actor_io`` (:func:`onboard.observation.actor_io`
    of the truck's site), the actors' observation size and action names), then the directory holds
    exactly the listed files with the listed sizes and hashes.
    """
    path = Path(path)
    key = load_public_key(public_key)
    try:
        return _verify(path, key, truck, site_sha256, layout_version, actor_io)
    except BundleError as exc:
        raise BundleError(f"{path}: {exc}") from None
    except OSError as exc:  # a file vanished or turned unreadable under us: still a refusal
        raise BundleError(f"{path}: cannot read bundle ({exc.strerror or type(exc).__name__})") from None


def _verify(path: Path, key: Ed25519PublicKey, truck: int, site_sha256: str, layout_version: int,
            actor_io: ActorIO | None = None) -> BundleInfo:
    if not path.is_dir():
        raise BundleError("not a bundle directory")
    data = _read_small(path / MANIFEST, MAX_MANIFEST_BYTES, "not a bundle", "bundle")
    sig = _read_small(path / SIGNATURE, SIGNATURE_SIZE, "unsigned bundle", "bundle")
    try:
        key.verify(sig, data)
    except InvalidSignature:
        raise BundleError(f"{SIGNATURE}: signature does not verify with this public key "
                          f"({key_id(key)}){_claimed_signer(data)}; the manifest was altered or signed "
                          "by another key") from None
    m = parse_manifest(data)
    if m["layout_version"] != layout_version:
        raise BundleError(f"bundle uses observation layout {m['layout_version']}, "
                          f"this runtime encodes layout {layout_version}")
    if m["site_sha256"] != site_sha256:
        raise BundleError(f"bundle is for site {_short(m['site'])} (sha256 {m['site_sha256'][:12]}), "
                          f"this truck's site has sha256 {str(site_sha256)[:12]}")
    if actor_io is not None and (m["obs_dim"], m["n_actions"]) != (actor_io.obs_dim, actor_io.n_actions):
        raise BundleError(f"bundle's actors take {m['obs_dim']!r} observation features and choose among "
                          f"{m['n_actions']!r} actions; this site's take {actor_io.obs_dim} and {actor_io.n_actions}")
    if actor_io is not None and tuple(m["action_names"]) != actor_io.action_names:
        k = next(i for i, (a, b) in enumerate(zip(m["action_names"], actor_io.action_names, strict=True)) if a != b)
        raise BundleError(f"bundle's action {k} is {_short(m['action_names'][k])}, "
                          f"this site's action {k} is {actor_io.action_names[k]!r}")
    if str(truck) not in m["models"]:
        raise BundleError(f"no model for truck {truck} (the bundle holds trucks 0..{m['trucks'] - 1})")
    _check_files(path, m["files"])
    return BundleInfo(path, bundle_id(data), truck,
                      path / m["models"][str(truck)], m)


def verify_files(path: str | os.PathLike, manifest: dict[str, Any]) -> None:
    """Check that ``path`` holds exactly the files ``manifest`` lists, with their sizes and sha256 — what
    :func:`verify_bundle` checks after the signature, for a manifest read with :func:`read_manifest`."""
    path = Path(path)
    try:
        _check_files(path, manifest["files"])
    except BundleError as exc:
        raise BundleError(f"{path}: {exc}") from None
    except OSError as exc:
        raise BundleError(f"{path}: cannot read bundle ({exc.strerror or type(exc).__name__})") from None


def _claimed_signer(data: bytes) -> str:
    """Best effort, for the message only: the key id an (unverified) manifest names."""
    match = re.search(rb'"key_id": "([0-9a-f]{16})"', data[:MAX_MANIFEST_BYTES])
    return f", the manifest names key {match.group(1).decode()}" if match else ""


def _check_files(path: Path, files: dict[str, Any]) -> None:
    present = {e.name: e for e in os.scandir(path)} if path.is_dir() else {}
    for name in sorted(set(present) - set(files) - {MANIFEST, SIGNATURE}):
        raise BundleError(f"unexpected file {name!r} (not in the manifest)")
    for name, entry in sorted(files.items()):
        if name not in present:
            raise BundleError(f"missing file {name} (listed in the manifest)")
        if not present[name].is_file(follow_symlinks=False):
            raise BundleError(f"{name} is not a regular file")
        size = present[name].stat(follow_symlinks=False).st_size
        if size != entry["size"]:
            raise BundleError(f"{name}: {size} bytes, the manifest says {entry['size']} (file changed or truncated)")
        if _sha256_file(path / name) != entry["sha256"]:
            raise BundleError(f"{name}: sha256 does not match the manifest (file changed or corrupt)")


# --------------------------------------------------------------------------- install


def _copy_file(src: Path, dst: Path) -> None:
    """Copy and fsync one file (a module-level seam: tests interrupt an install here)."""
    shutil.copyfile(src, dst, follow_symlinks=False)
    with open(dst, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _point(root: Path, name: str, target: str) -> None:
    """Atomically make ``root/name`` a symlink to ``target``: write a new link, then rename it over."""
    tmp = root / f".{name}.tmp-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, root / name)
    _fsync_dir(root)


def _link_id(root: Path, name: str) -> str | None:
    try:
        target = os.readlink(root / name)
    except OSError:
        return None
    return Path(target).name


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """One install at a time per root (a second one waits), across processes."""
    try:
        f = open(root / ".install.lock", "a+")  # noqa: SIM115  (closed by the with below)
    except OSError as exc:
        raise BundleError(f"{root}: cannot lock the bundle root ({exc.strerror or type(exc).__name__})") from None
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _check_root(root: Path, must_exist: bool) -> None:
    """Refuse a root that is not a directory (or, with ``must_exist``, is missing) before anything is created."""
    if root.is_dir():
        return
    if os.path.lexists(root):
        raise BundleError(f"{root}: not a directory (give the truck's bundle root)")
    if must_exist:
        raise BundleError(f"{root}: no such directory (not a truck's bundle root)")
    for p in root.parents:
        if p.exists():
            if not p.is_dir():
                raise BundleError(f"{root}: cannot create the bundle root ({p} is not a directory)")
            return


def _pub_needs_writing(root: Path, key: Ed25519PublicKey, replace: bool) -> bool:
    """Whether ``root/signing.pub`` must be written to hold ``key``; a different key there is refused unless
    ``replace`` (it is the truck's trust anchor: never swapped silently)."""
    path = root / PUB_NAME
    if not os.path.lexists(path):
        return True
    if not path.is_file():  # a directory, a FIFO (reading it would block), a dangling link
        raise BundleError(f"{path}: not a regular file, not the truck's public key; remove it first")
    how = "pass --replace-pub to replace it deliberately, or remove the file"
    try:
        held = load_public_key(path)
    except BundleError:
        if replace:
            return True
        raise BundleError(f"{path}: not a readable Ed25519 public key; {how}") from None
    if held.public_bytes_raw() == key.public_bytes_raw():
        return False  # already this key: nothing to write, with or without replace
    if replace:
        return True
    raise BundleError(f"{path}: this truck trusts another signing key (key id {key_id(held)}, not "
                      f"{key_id(key)}); {how}")


def _write_atomic(root: Path, name: str, data: bytes, what: str, mode: int = 0o644) -> None:
    """Write ``root/name`` atomically (a temporary file renamed over it), with ``mode`` from the start."""
    tmp = root / f".{name}.tmp-{os.getpid()}"
    try:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, root / name)
        _fsync_dir(root)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise BundleError(f"{root / name}: cannot write {what} ({exc.strerror or type(exc).__name__})") from None


def _write_pub(root: Path, key: Ed25519PublicKey) -> None:
    """Write ``root/signing.pub`` atomically, mode 0644."""
    pem = key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    _write_atomic(root, PUB_NAME, pem, "the public key")


def check_fleet_key(key: bytes | str | os.PathLike) -> bytes:
    """The fleet's MAVLink signing key from its 32 bytes or a key file (32 raw bytes or 64 hex digits)."""
    from onboard.links.mavlink_keys import check_key, load_key

    try:
        return check_key(key, "fleet key") if isinstance(key, bytes | bytearray) else load_key(key)
    except CoophaulError as exc:
        raise BundleError(str(exc)) from None


def _fleet_key_needs_writing(root: Path, key: bytes) -> bool:
    """Whether ``root/fleet.key`` must be written to hold ``key``: missing, unreadable or another key (the
    operator rotating the fleet's key flashes every truck with the new one)."""
    path = root / FLEET_KEY_NAME
    if not os.path.lexists(path):
        return True
    if not path.is_file():
        raise BundleError(f"{path}: not a regular file, not the fleet's MAVLink key; remove it first")
    try:
        return check_fleet_key(path) != key
    except BundleError:
        return True


def _check_truck(root: Path, truck: int, reassign: bool) -> None:
    """Refuse to install truck ``truck``'s identity over a root recorded as another truck's, unless ``reassign``:
    a bundle holds every truck's actor, so a wrong ``--truck`` would verify and quietly make this truck another."""
    flashed = flashed_truck(root)
    if flashed is not None and flashed != truck and not reassign:
        raise BundleError(f"{root}: installed for truck {flashed} ({root / TRUCK_NAME}), not truck {truck}; flash "
                          f"truck {truck} into its own root, or pass --reassign to make this root truck {truck}'s")


def _provision(root: Path, truck: int, pub: Ed25519PublicKey | None, fleet_key: bytes | None) -> bool:
    """After an install (under its lock): write ``signing.pub`` (when given), ``fleet.key`` where it holds
    another key (when given, mode 0600) and ``truck_id``; returns whether ``fleet.key`` was written."""
    if pub is not None:
        _write_pub(root, pub)
    fleet_written = fleet_key is not None and _fleet_key_needs_writing(root, fleet_key)
    if fleet_written:
        _write_atomic(root, FLEET_KEY_NAME, f"{fleet_key.hex()}\n".encode(), "the fleet key", mode=0o600)
    _write_atomic(root, TRUCK_NAME, f"{truck}\n".encode(), "the truck id")
    return fleet_written


def flashed_truck(root: str | os.PathLike) -> int | None:
    """The truck ``root`` was last installed for (``root/truck_id``), or None for a root from before it was kept."""
    try:
        return int(Path(root, TRUCK_NAME).read_text().strip())
    except (OSError, ValueError):
        return None


def current_bundle(root: str | os.PathLike) -> Path | None:
    """The active bundle directory under ``root``, or None before the first install."""
    bid = _link_id(Path(root), "current")
    return Path(root) / "bundles" / bid if bid else None


def install_bundle(
    src: str | os.PathLike,
    root: str | os.PathLike,
    truck: int,
    public_key: PublicKeyLike,
    site_sha256: str,
    layout_version: int = LAYOUT_VERSION,
    provision_pub: bool = False,
    replace_pub: bool = False,
    fleet_key: bytes | str | os.PathLike | None = None,
    reassign: bool = False,
) -> InstallResult:
    """Verify ``src``, copy it under ``root/bundles/``, verify the copy, then switch ``root/current`` to it.

    Keeps the bundle that was current as ``root/previous`` (for :func:`rollback`) and deletes older ones.
    With ``provision_pub``, also makes ``public_key`` the root's ``signing.pub`` (what the runtime verifies
    with) where it has none; one holding another key is refused before anything changes, unless ``replace_pub``.
    With ``fleet_key`` (32 bytes, or a key file), also makes it the root's ``fleet.key`` (mode 0600), the
    MAVLink signing key the runtime uses over ``--link mavlink``. A root installed for another truck
    (``truck_id``) is refused before anything changes, unless ``reassign``.
    """
    src, root = Path(src), Path(root)
    key = load_public_key(public_key)
    fleet = None if fleet_key is None else check_fleet_key(fleet_key)
    info = verify_bundle(src, key, truck, site_sha256, layout_version)
    _check_root(root, must_exist=False)
    _check_truck(root, truck, reassign)
    write_pub = provision_pub and _pub_needs_writing(root, key, replace_pub)
    bundles = root / "bundles"
    try:
        bundles.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BundleError(f"{root}: cannot create the bundle root ({exc.strerror or type(exc).__name__})") from None
    for name in ("current", "previous"):
        if (root / name).exists() and not (root / name).is_symlink():
            raise BundleError(f"{root / name}: exists and is not a symlink (this root is not managed by coophaul)")
    with _locked(root):
        # again under the lock: a second install with another key or truck may have provisioned it meanwhile
        _check_truck(root, truck, reassign)
        write_pub = provision_pub and _pub_needs_writing(root, key, replace_pub)
        for debris in bundles.glob(".staging-*"):  # left by an install that was killed
            shutil.rmtree(debris, ignore_errors=True)
        old = _link_id(root, "current")
        dest = bundles / info.bundle_id
        if old == info.bundle_id and _verifies(dest, key, truck, site_sha256, layout_version):
            fleet_written = _provision(root, truck, key if write_pub else None, fleet)
            return InstallResult(info.bundle_id, dest, _link_id(root, "previous"), unchanged=True,
                                 pub_written=write_pub, fleet_key_written=fleet_written)
        if not _verifies(dest, key, truck, site_sha256, layout_version):
            _stage(src, bundles, dest, [*info.manifest["files"], MANIFEST, SIGNATURE],
                   lambda p: verify_bundle(p, key, truck, site_sha256, layout_version))
        if old is not None and old != info.bundle_id and (bundles / old).is_dir():
            _point(root, "previous", f"bundles/{old}")
        _point(root, "current", f"bundles/{info.bundle_id}")  # the commit point
        _prune(root)
        fleet_written = _provision(root, truck, key if write_pub else None, fleet)
    return InstallResult(info.bundle_id, dest, old, unchanged=False, pub_written=write_pub,
                         fleet_key_written=fleet_written)


def _stage(src: Path, bundles: Path, dest: Path, names: list[str], check: Callable[[Path], Any]) -> None:
    """Copy ``names`` into a staging directory, check the copy, and rename it to ``dest``."""
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=bundles))
    staging.chmod(0o755)  # mkdtemp's 0700 would hide the models from a runtime running as another user
    try:
        for name in sorted(names):
            _copy_file(src / name, staging / name)
        _fsync_dir(staging)
        check(staging)  # src may have changed since it was verified: install only what verified
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(staging, dest)
        _fsync_dir(bundles)
    except BaseException as exc:
        shutil.rmtree(staging, ignore_errors=True)
        if isinstance(exc, OSError):
            raise BundleError(f"{bundles.parent}: install failed ({exc.strerror or type(exc).__name__}); "
                              "the previous bundle stays current") from None
        raise


def _verifies(path: Path, key: Ed25519PublicKey, truck: int, site_sha256: str, layout_version: int) -> bool:
    if not path.is_dir():
        return False
    try:
        verify_bundle(path, key, truck, site_sha256, layout_version)
    except BundleError:
        return False
    return True


def _prune(root: Path) -> None:
    keep = {_link_id(root, "current"), _link_id(root, "previous")}
    for d in (root / "bundles").iterdir():
        if d.name not in keep and not d.name.startswith("."):
            shutil.rmtree(d, ignore_errors=True)


def rollback(root: str | os.PathLike) -> str:
    """Make ``previous`` current again (and the current one previous); returns the now-current id.

    A second rollback therefore undoes the first. The bundle rolled back to is verified first as the runtime
    will start it (:func:`_check_rollback`); one that would not start is refused, ``current`` left as it is.
    """
    root = Path(root)
    _check_root(root, must_exist=True)
    with _locked(root):
        cur, prev = _link_id(root, "current"), _link_id(root, "previous")
        if prev is None or not (root / "bundles" / prev).is_dir():
            raise BundleError(f"{root}: no previous bundle to roll back to")
        _check_rollback(root, prev, cur)
        if cur is not None:
            _point(root, "previous", f"bundles/{cur}")
        _point(root, "current", f"bundles/{prev}")
    return prev


def _check_rollback(root: Path, prev: str, cur: str | None) -> None:
    """Verify ``bundles/<prev>`` with ``ROOT/signing.pub`` (the runtime's default key), for the truck of
    ``ROOT/truck_id`` and the site and observation layout of the current bundle; with no ``signing.pub``
    there (the runtime is given its key elsewhere), its files against its manifest only."""
    path = root / "bundles" / prev
    why = f"{root}: cannot roll back to bundle {prev}"
    kept = f"; current ({cur}) left as it is" if cur else ""
    try:
        m = read_manifest(path)
        if not (root / PUB_NAME).is_file():
            verify_files(path, m)
            return
        site_sha256 = read_manifest(root / "bundles" / cur)["site_sha256"] if cur else m["site_sha256"]
        truck = flashed_truck(root)
        verify_bundle(path, root / PUB_NAME, int(next(iter(m["models"]))) if truck is None else truck, site_sha256)
    except BundleError as exc:
        hint = (f" (it was signed with another key than {PUB_NAME}'s, e.g. before a --replace-pub: flash a "
                "bundle signed with this key instead)") if "signature does not verify" in str(exc) else ""
        raise BundleError(f"{why}, it would not start: {exc}{hint}{kept}") from None


# --------------------------------------------------------------------------- fuzzing


def _fuzz_fixture(where: Path, key: Ed25519PrivateKey, rng: random.Random) -> Path:
    """A small valid bundle (model bytes are opaque to the loader, so they need not be ONNX)."""
    b = where / "pristine"
    b.mkdir()
    for t in range(2):
        (b / f"truck_{t}.onnx").write_bytes(rng.randbytes(300))
    write_manifest(b, {
        "created": "2000-01-01T00:00:00Z", "site": "fuzz", "site_sha256": "ab" * 32, "trucks": 2,
        "layout_version": LAYOUT_VERSION, "obs_dim": 5, "n_actions": 3, "action_names": ["wait", "exit_0", "exit_1"],
        "models": {"0": "truck_0.onnx", "1": "truck_1.onnx"},
    }, key)
    return b


def _random_json(rng: random.Random, depth: int = 0) -> Any:
    pick = rng.randrange(8 if depth < 3 else 6)  # containers only near the top: bounded depth
    if pick < 6:
        return (None, True, rng.randint(-3, 2**40), rng.random() * 1e6, "x" * rng.randrange(3), "truck_0.onnx")[pick]
    if pick == 6:
        return [_random_json(rng, depth + 1) for _ in range(rng.randrange(3))]
    return {str(rng.randrange(3)): _random_json(rng, depth + 1) for _ in range(rng.randrange(3))}


def _mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    op = rng.randrange(5)
    if op == 0 or not data:
        return rng.randbytes(rng.randrange(200))
    i = rng.randrange(len(data))
    if op == 1:
        return data[:i]
    if op == 2:
        return data[:i] + bytes([data[i] ^ (1 << rng.randrange(8))]) + data[i + 1:]
    if op == 3:
        return data[:i] + rng.randbytes(rng.randrange(1, 8)) + data[i:]
    return data[:i] + data[i + rng.randrange(1, 16):]


def mutate_bundle(bundle: Path, key: Ed25519PrivateKey, rng: random.Random) -> bool:
    """Damage ``bundle`` in one random way; returns True if the result is re-signed with the right key.

    A re-signed mutation gets past the signature and so fuzzes the parser and the file checks; it may
    legitimately verify (e.g. only ``created`` changed). An unsigned one must always be refused.
    """
    kind = rng.randrange(9)
    man, sig = bundle / MANIFEST, bundle / SIGNATURE
    model = bundle / "truck_0.onnx"
    if kind in (0, 1):  # raw bytes of the manifest, signed or not
        data = _mutate_bytes(man.read_bytes(), rng)
        man.write_bytes(data)
        if kind == 1:
            sig.write_bytes(key.sign(data))
        return kind == 1
    if kind == 2:  # a structural change to the manifest, re-signed: type confusion for the parser
        m = json.loads(man.read_bytes())
        target = m if rng.random() < 0.6 else m[rng.choice(["files", "models"])]
        if isinstance(target, dict) and target:
            k = rng.choice(sorted(target))
            if rng.random() < 0.3:
                del target[k]
            else:
                target[k] = _random_json(rng)
        data = json.dumps(m).encode()
        man.write_bytes(data)
        sig.write_bytes(key.sign(data))
        return True
    if kind == 3:
        sig.write_bytes(_mutate_bytes(sig.read_bytes(), rng))
    elif kind == 4:
        model.write_bytes(_mutate_bytes(model.read_bytes(), rng))
    elif kind == 5:
        rng.choice([man, sig, model]).unlink()
    elif kind == 6:
        (bundle / rng.choice(["extra.onnx", "truck_9.onnx", ".hidden"])).write_bytes(b"x")
    elif kind == 7:  # a listed file turned into a symlink or a directory
        model.unlink()
        if rng.random() < 0.5:
            model.symlink_to(bundle / "truck_1.onnx")
        else:
            model.mkdir()
    else:
        sig.write_bytes(Ed25519PrivateKey.generate().sign(man.read_bytes()))  # a stranger's signature
    return False


def scratch_dir() -> str | None:
    """RAM-backed scratch space where there is one: the fuzzer measures the loader, not ext4's flush-on-truncate."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


def fuzz_bundle_loader(cases: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Throw ``cases`` damaged bundles at :func:`verify_bundle`; count refusals, acceptances and crashes.

    ``crashes`` (any exception other than BundleError) and ``accepted_tampered`` (an unsigned change that
    verified) must both be 0. For benchmarks: ``cases/seconds`` is the loader's throughput on hostile input.
    """
    rng = random.Random(seed)
    key = Ed25519PrivateKey.generate()
    pub = key.public_key()
    out: dict[str, Any] = {"cases": cases, "rejected": 0, "accepted": 0, "accepted_tampered": 0, "crashes": 0,
                           "crash_examples": []}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="coophaul-fuzz-", dir=scratch_dir()) as tmp:
        pristine = _fuzz_fixture(Path(tmp), key, rng)
        originals = {p.name: p.read_bytes() for p in pristine.iterdir()}
        case = Path(tmp) / "case"
        shutil.copytree(pristine, case)
        for i in range(cases):
            resigned = mutate_bundle(case, key, rng)
            try:
                verify_bundle(case, pub, rng.randrange(3), "ab" * 32)
            except BundleError:
                out["rejected"] += 1
            except Exception as exc:  # a crash is exactly what the fuzzer is looking for
                out["crashes"] += 1
                if len(out["crash_examples"]) < 5:
                    out["crash_examples"].append(f"case {i}: {type(exc).__name__}: {exc}")
            else:
                out["accepted"] += 1
                if not resigned and _differs(originals, case):
                    out["accepted_tampered"] += 1
            _restore(originals, case)
    out["seconds"] = round(time.perf_counter() - t0, 3)
    return out


def _differs(originals: dict[str, bytes], case: Path) -> bool:
    if sorted(originals) != sorted(p.name for p in case.iterdir()):
        return True
    return any((case / n).is_symlink() or not (case / n).is_file() or (case / n).read_bytes() != data
               for n, data in originals.items())


def _restore(originals: dict[str, bytes], case: Path) -> None:
    """Put the case directory back to the pristine bundle (rewriting is far cheaper than a fresh copy)."""
    for p in case.iterdir():
        if p.name not in originals or p.is_symlink() or not p.is_file():
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    for name, data in originals.items():
        (case / name).write_bytes(data)


# --------------------------------------------------------------------------- command line (runs on the truck)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m onboard.bundle",
        description="Verify and install signed coophaul bundles on a truck (what `coophaul flash` runs remotely). "
        "A bundle is installed only if its signature and hashes verify and it is meant for this truck, site "
        "and observation layout; an interrupted install leaves the previous version active.",
    )
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (("verify", "check a bundle, install nothing"), ("install", "verify, copy and activate")):
        a = sub.add_parser(name, help=text)
        a.add_argument("bundle", type=Path, metavar="BUNDLE", help="bundle directory")
        if name == "install":
            a.add_argument("--root", type=Path, required=True, help="the truck's bundle root (holds current)")
        a.add_argument("--truck", type=int, required=True, help="this truck's id")
        a.add_argument("--pub", type=Path, required=True, help="Ed25519 public key (signing.pub)")
        a.add_argument("--site-sha256", required=True,
                       help="sha256 of this truck's site, as `coophaul site validate SITE` prints it")
        a.add_argument("--layout-version", type=int, default=LAYOUT_VERSION,
                       help=f"observation layout this runtime encodes (default {LAYOUT_VERSION})")
        if name == "install":
            a.add_argument("--provision-pub", action="store_true",
                           help=f"also make --pub ROOT/{PUB_NAME} (the key the runtime verifies with) where the "
                           "root has none; a different one there is refused, nothing installed")
            a.add_argument("--replace-pub", action="store_true",
                           help=f"with --provision-pub: replace a ROOT/{PUB_NAME} that holds another key (the "
                           "previous bundle, signed with it, stops verifying)")
            a.add_argument("--reassign", action="store_true",
                           help=f"install for --truck on a root whose {TRUCK_NAME} names another truck (the root "
                           "becomes that truck's); without it such a root is refused")
            a.add_argument("--fleet-key", type=Path, metavar="KEYFILE",
                           help=f"also make this MAVLink signing key ROOT/{FLEET_KEY_NAME} (mode 0600), the key the "
                           "runtime signs with over --link mavlink")
        a.add_argument("--json", action="store_true", help="print the result as one JSON line")
    r = sub.add_parser("rollback", help="make the previous bundle current again (a second rollback undoes it)")
    r.add_argument("--root", type=Path, required=True, help="the truck's bundle root (holds current)")
    r.add_argument("--json", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.action == "rollback":
            result: dict[str, Any] = {"current": rollback(args.root)}
            text = f"rolled back: current is {result['current']}"
        elif args.action == "verify":
            info = verify_bundle(args.bundle, args.pub, args.truck, args.site_sha256, args.layout_version)
            result = {"bundle_id": info.bundle_id, "model": str(info.model), "site": info.site}
            text = f"{args.bundle}: ok (bundle {info.bundle_id}, truck {args.truck}, site {info.site})"
        else:
            if args.replace_pub and not args.provision_pub:
                raise BundleError("--replace-pub: only with --provision-pub")
            res = install_bundle(args.bundle, args.root, args.truck, args.pub, args.site_sha256, args.layout_version,
                                 provision_pub=args.provision_pub, replace_pub=args.replace_pub,
                                 fleet_key=args.fleet_key, reassign=args.reassign)
            result = res.as_json()
            text = (f"bundle {res.bundle_id} already current at {args.root}" if res.unchanged else
                    f"installed bundle {res.bundle_id} at {args.root}/current (previous: {res.previous or 'none'})")
            if res.pub_written:
                text += f"; wrote {args.root / PUB_NAME}"
            if res.fleet_key_written:
                text += f"; wrote {args.root / FLEET_KEY_NAME}"
    except CoophaulError as exc:
        print(f"onboard.bundle {args.action}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
