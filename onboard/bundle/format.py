"""The signed bundle format and its verification.

A bundle is one flat directory::

    manifest.json    what the bundle is for, and the sha256 and size of every other file
    manifest.sig     Ed25519 signature (64 raw bytes) over the exact bytes of manifest.json
    truck_<id>.onnx  one actor per truck (see :mod:`onboard.decider.policy`)

Nothing in a bundle is trusted until the signature over the manifest verifies with the
truck's public key; a model is trusted only when its hash matches the signed manifest, so
the signature covers every byte the truck will run. The signature is checked *before* the
manifest is parsed: garbage from an attacker never reaches the parser.

Part of the onboard runtime: numpy-free, torch-free, stdlib + cryptography.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from onboard.contract.observation import LAYOUT_VERSION, ActorIO
from onboard.errors import CoophaulError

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
    for (truck, site, observation layout and, given ``actor_io`` (:func:`onboard.contract.observation.actor_io`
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
