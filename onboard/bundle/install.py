"""Installing a verified bundle on a truck, and rolling back.

On a truck, under its ``root``::

    root/bundles/<id>/            verified copies; ``id`` = first 16 hex of sha256(manifest.json)
    root/current  -> bundles/<id>  the active bundle: a symlink, switched with os.replace
    root/previous -> bundles/<id>  the one before it, kept for :func:`rollback`
    root/truck_id                  the truck it was installed for (the runtime refuses another ``--truck``)
    root/signing.pub               the key the runtime verifies ``current`` with (written by an install
                                   with ``provision_pub`` when missing; a different one is never replaced
                                   unless asked)
    root/fleet.key                 the fleet's MAVLink signing key, mode 0600 (written by an install given one)
    root/.install.lock             the lock an install or a rollback holds (kept: it is the lock, not debris)

An install copies into a staging directory, verifies the copy (what is installed is what
was verified), renames it into ``bundles/`` and only then switches the pointers. The two
pointers move as one: the install first writes its intent (``root/.switch``: what ``current``
and ``previous`` are to name), then switches ``previous``, then ``current``, then drops the
intent, so a kill between the two switches is finished by whoever takes the lock next.

Everything an install or a rollback writes on its way is named to be swept: ``root/.<name>.tmp-<pid>``
for a file or link about to be renamed into place, ``root/bundles/.staging-*`` for a copy being checked,
``root/incoming/<token>/`` for the parcel an ssh flash installs from (its own step removes it; one older
than :data:`INCOMING_STALE_S` was left by a flash killed on the way).
The next install or rollback, holding the lock, first completes a recorded switch, then removes those
and every bundle neither pointer names. Killed at any point, an install leaves ``current`` on a verified
bundle (the previous version, or once the switch is recorded the new one) and ``previous`` on another
real bundle, or on none (then :func:`rollback` says there is nothing to roll back to).

Part of the onboard runtime: numpy-free, torch-free, stdlib + cryptography.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from onboard.bundle.format import (
    MANIFEST,
    SIGNATURE,
    BundleError,
    PublicKeyLike,
    key_id,
    load_public_key,
    read_manifest,
    verify_bundle,
    verify_files,
)
from onboard.contract.observation import LAYOUT_VERSION
from onboard.errors import CoophaulError

PUB_NAME = "signing.pub"  # ROOT/signing.pub: the runtime's default trust anchor (its --pub)
TRUCK_NAME = "truck_id"  # ROOT/truck_id: the truck the root was installed for; the runtime refuses another --truck
FLEET_KEY_NAME = "fleet.key"  # ROOT/fleet.key: the fleet's MAVLink signing key (the runtime's --key)
LOCK_NAME = ".install.lock"
SWITCH_NAME = ".switch"  # ROOT/.switch: a pointer switch under way, {"current": id, "previous": id | null}
STAGING_PREFIX = ".staging-"
TMP_MARK = ".tmp-"  # ROOT/.<name>.tmp-<pid>: written, then renamed over ROOT/<name>
INCOMING_NAME = "incoming"  # ROOT/incoming/<token>/: where an ssh flash puts the bundle it installs from
INCOMING_STALE_S = 3600.0  # a parcel this old belongs to no flash still running (each ssh step is bounded)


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


def _tmp(root: Path, name: str) -> Path:
    """Where ``root/name`` is written before it is renamed into place (a name :func:`_sweep` removes)."""
    return root / f".{name}{TMP_MARK}{os.getpid()}"


def _point(root: Path, name: str, target: str) -> None:
    """Atomically make ``root/name`` a symlink to ``target``: write a new link, then rename it over."""
    tmp = _tmp(root, name)
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(target, tmp)
    os.replace(tmp, root / name)
    _fsync_dir(root)


def _switch(root: Path, current: str, previous: str | None) -> None:
    """Point ``current`` and ``previous`` at these bundles as one step: record the intent, switch, drop it.

    Killed part way, the recorded intent is what :func:`_sweep` completes; without ``previous`` the
    ``previous`` link is removed (a rollback then says there is nothing to roll back to)."""
    intent = json.dumps({"current": current, "previous": previous}).encode()
    _write_atomic(root, SWITCH_NAME, intent, "the pointer switch")
    _apply_switch(root, current, previous)


def _apply_switch(root: Path, current: str, previous: str | None) -> None:
    if previous is None:
        with contextlib.suppress(FileNotFoundError):
            (root / "previous").unlink()
    else:
        _point(root, "previous", f"bundles/{previous}")
    _point(root, "current", f"bundles/{current}")  # the commit point
    (root / SWITCH_NAME).unlink()
    _fsync_dir(root)


def _recorded_switch(root: Path) -> tuple[str, str | None] | None:
    """The switch ``root/.switch`` records, if it names bundles that are there (else it is debris)."""
    try:
        intent = json.loads((root / SWITCH_NAME).read_bytes())
        current, previous = intent["current"], intent["previous"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    bundles = root / "bundles"
    if not isinstance(current, str) or not current or not (bundles / current).is_dir():
        return None
    if not isinstance(previous, str) or previous == current or not (bundles / previous).is_dir():
        previous = None
    return current, previous


def _sweep(root: Path) -> None:
    """Under the lock: finish a pointer switch a killed install or rollback recorded, then remove what
    killed ones left (``.<name>.tmp-<pid>``, ``bundles/.staging-*``, a stale ``.switch``, a parcel an ssh
    flash left in ``incoming/`` longer ago than any flash takes) and every bundle neither pointer names."""
    switch = _recorded_switch(root)
    if switch is not None:
        _apply_switch(root, *switch)
    for debris in [*root.glob(f".*{TMP_MARK}*"), root / SWITCH_NAME]:
        with contextlib.suppress(FileNotFoundError):
            debris.unlink()
    with contextlib.suppress(OSError):
        for parcel in (root / INCOMING_NAME).iterdir():
            if time.time() - parcel.lstat().st_mtime > INCOMING_STALE_S:
                shutil.rmtree(parcel, ignore_errors=True)
    bundles = root / "bundles"
    if bundles.is_dir():
        for debris in bundles.glob(f"{STAGING_PREFIX}*"):
            shutil.rmtree(debris, ignore_errors=True)
        _prune(root)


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
        f = open(root / LOCK_NAME, "a+")  # noqa: SIM115  (closed by the with below)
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
    tmp = _tmp(root, name)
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
        _sweep(root)
        old = _link_id(root, "current")
        dest = bundles / info.bundle_id
        if old == info.bundle_id and _verifies(dest, key, truck, site_sha256, layout_version):
            fleet_written = _provision(root, truck, key if write_pub else None, fleet)
            return InstallResult(info.bundle_id, dest, _link_id(root, "previous"), unchanged=True,
                                 pub_written=write_pub, fleet_key_written=fleet_written)
        if not _verifies(dest, key, truck, site_sha256, layout_version):
            _stage(src, bundles, dest, [*info.manifest["files"], MANIFEST, SIGNATURE],
                   lambda p: verify_bundle(p, key, truck, site_sha256, layout_version))
        prev = old if old is not None and old != info.bundle_id else _link_id(root, "previous")
        if prev == info.bundle_id or (prev is not None and not (bundles / prev).is_dir()):
            prev = None
        _switch(root, info.bundle_id, prev)
        _prune(root)
        fleet_written = _provision(root, truck, key if write_pub else None, fleet)
    return InstallResult(info.bundle_id, dest, old, unchanged=False, pub_written=write_pub,
                         fleet_key_written=fleet_written)


def _stage(src: Path, bundles: Path, dest: Path, names: list[str], check: Callable[[Path], Any]) -> None:
    """Copy ``names`` into a staging directory, check the copy, and rename it to ``dest``."""
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=bundles))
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
        _sweep(root)
        cur, prev = _link_id(root, "current"), _link_id(root, "previous")
        if prev is None or not (root / "bundles" / prev).is_dir():
            raise BundleError(f"{root}: nothing to roll back to (no previous bundle)")
        if prev == cur:
            raise BundleError(f"{root}: nothing to roll back to (previous is the current bundle, {cur})")
        _check_rollback(root, prev, cur)
        _switch(root, prev, cur if cur is not None and (root / "bundles" / cur).is_dir() else None)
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
