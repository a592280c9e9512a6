"""A seeded fuzzer for the bundle loader: damaged bundles, signed and not, thrown at
:func:`onboard.bundle.verify_bundle`.

Tooling, not part of a truck's install: it lives with the benchmarks and tests.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from onboard.bundle import MANIFEST, SIGNATURE, BundleError, verify_bundle, write_manifest
from onboard.contract.observation import LAYOUT_VERSION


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
