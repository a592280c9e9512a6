"""MAVLink 2 signing keys and timestamps: load a shared 32-byte key, convert signing time.

A fleet shares one secret key. On disk it is either the 32 raw bytes or 64 hex
digits (whitespace ignored); :func:`key_from_passphrase` gives the key MAVProxy's
``signing setup PASSPHRASE`` derives (SHA-256 of the passphrase), so a stock
ground station can join. Signing timestamps count 10 microsecond units since
2015-01-01 00:00 UTC (the MAVLink spec).
"""

from __future__ import annotations

import hashlib
import os
import secrets
from pathlib import Path

from onboard.links.errors import LinkInitError

KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
SIGNING_UNITS_PER_S = 100_000  # 10 us


def check_key(key: bytes, where: str = "signing key") -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
        n = len(key) if isinstance(key, bytes | bytearray) else type(key).__name__
        raise LinkInitError(f"{where}: a MAVLink signing key is {KEY_BYTES} bytes, got {n}")
    return bytes(key)


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a key file: 32 raw bytes, or 64 hex digits. Errors name the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise LinkInitError(f"{p}: cannot read signing key: {err.strerror or err}") from err
    if len(raw) == KEY_BYTES:
        return raw
    text = raw.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex("".join(text.split()))
    except ValueError as err:
        raise LinkInitError(f"{p}: signing key must be {KEY_BYTES} raw bytes or 64 hex digits") from err
    return check_key(key, str(p))


def save_key(path: str | os.PathLike[str], key: bytes) -> Path:
    """Write ``key`` as hex, readable by its owner only."""
    p = Path(path)
    check_key(key, str(p))
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return p


def generate_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def key_from_passphrase(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` uses: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signing_time(wall_s: float) -> int:
    """Wall-clock seconds (Unix) to a 48-bit MAVLink signing timestamp."""
    return max(0, int((wall_s - SIGNING_EPOCH_UNIX_S) * SIGNING_UNITS_PER_S)) & 0xFFFF_FFFF_FFFF


def signing_time_to_wall(ts: int) -> float:
    return ts / SIGNING_UNITS_PER_S + SIGNING_EPOCH_UNIX_S
