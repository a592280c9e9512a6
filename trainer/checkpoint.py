"""Checkpoints: written atomically, versioned, refused with a one-line reason when they don't fit."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import Any

import torch

from onboard.errors import CoophaulError

FORMAT = 2  # 2: per-swarm random streams
CODE_VERSION = "0.2.0"  # 0.2.0: each swarm's random streams from its own seed; the pairwise critic for N > 2


START_OVER = "pass --force to start the run over (its files are replaced)"


class CheckpointError(CoophaulError):
    """A checkpoint is corrupt or belongs to another run."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write, fsync, then rename: a reader sees the old file or the new one, never half of one."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save(path: Path, header: dict[str, Any], payload: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save({"header": {"format": FORMAT, "code_version": CODE_VERSION, **header}, "payload": payload}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load(path: Path, expect: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Header and payload; refuses a corrupt file or one whose header differs from ``expect``."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError) as exc:
        raise CheckpointError(f"{path}: corrupt checkpoint ({type(exc).__name__}); {START_OVER}") from None
    if not isinstance(blob, dict) or "header" not in blob or "payload" not in blob:
        raise CheckpointError(f"{path}: not a coophaul checkpoint; {START_OVER}")
    header = blob["header"]
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {header.get('format')}, this trainer reads {FORMAT}; "
                              f"{START_OVER}")
    for key, want in (expect or {}).items():
        if header.get(key) != want:
            raise CheckpointError(f"{path}: {key} mismatch (checkpoint {header.get(key)!r}, this run {want!r}); "
                                  f"{START_OVER}")
    return header, blob["payload"]
