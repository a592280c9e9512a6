"""Export one trained swarm as a signed bundle: one ONNX actor per truck, a manifest, its signature.

Network ``k = swarm * N + truck`` of a run's :class:`~trainer.nets.BatchedMLP` outputs logits for
``encode(...)[truck]``; the exported model puts the softmax inside the graph so that the onboard
runtime and any third-party ONNX tool see probabilities, and greedy action = argmax either way.

The bundle format (manifest fields, file hashing, signing) belongs to :mod:`onboard.bundle`,
which both writes and checks it; this module only adds what needs torch and the run directory.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import onnx
import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from torch import nn

from onboard.bundle import MODEL_METADATA_KEYS, bundle_id, write_manifest
from onboard.contract.actions import action_names
from onboard.contract.observation import LAYOUT_VERSION, describe, site_obs_dim
from onboard.contract.site import Site, load_site
from onboard.errors import CoophaulError
from trainer.nets import BatchedMLP

OPSET = 17
RUN_KEYS = ("config", "seeds", "site", "site_sha256", "config_digest", "code_version", "trucks", "obs_dim",
            "n_actions")


class ExportError(CoophaulError):
    """A run directory cannot be exported; the message names the file or field."""


@dataclass(frozen=True)
class Run:
    """What export needs from a run directory."""

    path: Path
    meta: dict[str, Any]  # run.json
    actor: BatchedMLP
    results: dict[str, Any] | None  # results.json, None if training did not finish
    site: Site

    @property
    def trucks(self) -> int:
        return int(self.meta["trucks"])


@dataclass(frozen=True)
class ExportResult:
    out: Path
    swarm: int
    seed: int
    reason: str  # why this swarm was picked
    bundle_id: str
    files: list[str]

    def as_json(self) -> dict[str, Any]:
        return {"bundle": str(self.out), "swarm": self.swarm, "seed": self.seed, "reason": self.reason,
                "bundle_id": self.bundle_id, "files": self.files}


class ProbsActor(nn.Module):
    """An actor's logits network with the softmax appended: the graph the truck runs."""

    def __init__(self, logits: nn.Module) -> None:
        super().__init__()
        self.logits = logits

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(obs), dim=-1)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{path}: missing (not a finished run directory?)") from None
    except (ValueError, OSError) as exc:
        raise ExportError(f"{path}: not readable JSON ({type(exc).__name__})") from None


def load_run(run_dir: str | os.PathLike) -> Run:
    """Read and cross-check a run directory; refuses one whose site changed since training."""
    path = Path(run_dir)
    if not path.is_dir():
        raise ExportError(f"{path}: no such run directory")
    meta = _read_json(path / "run.json")
    if not isinstance(meta, dict):
        raise ExportError(f"{path / 'run.json'}: not a JSON object")
    for key in RUN_KEYS:
        if key not in meta:
            raise ExportError(f"{path / 'run.json'}: {key}: missing")
    cfg = meta["config"]
    if not isinstance(cfg, dict) or "site" not in cfg or "hidden" not in cfg:
        raise ExportError(f"{path / 'run.json'}: config must hold site and hidden")
    site = load_site(cfg["site"])
    if site.sha256 != meta["site_sha256"]:
        raise ExportError(f"{path / 'run.json'}: site_sha256 {meta['site_sha256'][:12]} differs from site "
                          f"{cfg['site']!r} as it is now ({site.sha256[:12]}): the site map changed since training")
    if (site.n_trucks, site_obs_dim(site), len(action_names(site))) != (meta["trucks"], meta["obs_dim"],
                                                                      meta["n_actions"]):
        raise ExportError(f"{path / 'run.json'}: trucks/obs_dim/n_actions do not match site {cfg['site']!r}")
    results_path = path / "results.json"
    results = _read_json(results_path) if results_path.exists() else None
    return Run(path, meta, _load_actor(path / "actors.pt", meta), results, site)


def _load_actor(path: Path, meta: dict[str, Any]) -> BatchedMLP:
    if not path.is_file():
        raise ExportError(f"{path}: missing (training writes it when it finishes)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        state = blob["actor"]
    except Exception as exc:  # torch.load's errors vary by how the file is broken
        raise ExportError(f"{path}: not a readable actors file ({type(exc).__name__})") from None
    k = len(meta["seeds"]) * int(meta["trucks"])
    hidden = int(meta["config"]["hidden"])
    net = BatchedMLP(k, [int(meta["obs_dim"]), hidden, hidden, int(meta["n_actions"])])
    try:
        net.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0][:160]
        raise ExportError(f"{path}: does not fit run.json ({k} actors of {net.sizes}): {first}") from None
    return net.eval()


def pick_swarm(run: Run, choice: str | int = "auto") -> tuple[int, str]:
    """The swarm to export and why: ``auto`` = the finished swarm with the fewest test steps, else swarm 0."""
    n = len(run.meta["seeds"])
    if choice != "auto":
        try:
            index = int(choice)
        except ValueError:
            raise ExportError(f"--swarm: must be auto or an index 0..{n - 1}, got {choice!r}") from None
        if not 0 <= index < n:
            raise ExportError(f"--swarm: index {index} out of range (the run has swarms 0..{n - 1})")
        return index, "chosen with --swarm"
    swarms = (run.results or {}).get("swarms") or []
    finished = [(int(s["test_steps"]), i) for i, s in enumerate(swarms[:n])
                if isinstance(s, dict) and s.get("finished") and isinstance(s.get("test_steps"), int)]
    if finished:
        steps, index = min(finished)
        return index, f"finished the test task in {steps} steps, the fewest of {len(finished)} finished swarm(s)"
    why = "no results.json" if run.results is None else "no swarm finished the test task"
    return 0, f"{why}; exporting swarm 0"


def truck_module(run: Run, swarm: int, truck: int) -> ProbsActor:
    """Truck ``truck`` of swarm ``swarm`` as a plain torch module that outputs probabilities."""
    return ProbsActor(run.actor.single(swarm * run.trucks + truck)).eval()


def export_onnx(module: nn.Module, path: Path, obs_dim: int, metadata: dict[str, str]) -> None:
    """One actor to ONNX: input ``obs`` [batch, obs_dim] float32, output ``probs``; metadata, then checked."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter: no onnxscript needed
        torch.onnx.export(
            module, (torch.zeros(1, obs_dim),), str(path), input_names=["obs"], output_names=["probs"],
            dynamic_axes={"obs": {0: "batch"}, "probs": {0: "batch"}}, opset_version=OPSET, dynamo=False,
        )
    model = onnx.load(str(path))
    model.doc_string = "coophaul truck actor: obs (onboard.contract.observation layout) -> action probabilities"
    del model.metadata_props[:]
    for key in MODEL_METADATA_KEYS:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, metadata[key]
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def write_bundle(
    run_dir: str | os.PathLike,
    out: str | os.PathLike,
    signing_key: Ed25519PrivateKey,
    swarm: str | int = "auto",
    progress: Callable[[str], None] | None = None,
) -> ExportResult:
    """Export a swarm of ``run_dir`` into the bundle directory ``out`` (new, or empty).

    The bundle is built in a hidden sibling directory and renamed into place, so ``out`` never
    holds half a bundle.
    """
    say = progress or (lambda _msg: None)
    run = load_run(run_dir)
    index, reason = pick_swarm(run, swarm)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out}: already exists and is not an empty directory (choose a new --out)")
    seed = int(run.meta["seeds"][index])
    site = run.site
    common = {
        "observation_layout_version": str(LAYOUT_VERSION),
        "observation_features": json.dumps(describe(site)),
        "action_names": json.dumps(action_names(site)),
        "site": site.name,
        "site_sha256": site.sha256,
        "config_digest": str(run.meta["config_digest"]),
        "code_version": str(run.meta["code_version"]),
        "trucks": str(run.trucks),
        "swarm_index": str(index),
        "swarm_seed": str(seed),
        "obs_dim": str(run.meta["obs_dim"]),
        "n_actions": str(run.meta["n_actions"]),
    }
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    except OSError as exc:
        raise ExportError(f"--out: cannot create {str(out)!r} ({exc.strerror or type(exc).__name__})") from None
    staging.chmod(0o755)  # mkdtemp's 0700 would make the bundle unreadable to the service that installs it
    try:
        models = {}
        for truck in range(run.trucks):
            say(f"exporting truck {truck} of swarm {index} (seed {seed})")
            name = f"truck_{truck}.onnx"
            export_onnx(truck_module(run, index, truck), staging / name, int(run.meta["obs_dim"]),
                        {**common, "truck_id": str(truck)})
            models[str(truck)] = name
        say("signing the manifest")
        data = write_manifest(staging, {
            "created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "site": site.name,
            "site_sha256": site.sha256,
            "trucks": run.trucks,
            "layout_version": LAYOUT_VERSION,
            "obs_dim": int(run.meta["obs_dim"]),
            "n_actions": int(run.meta["n_actions"]),
            "action_names": action_names(site),
            "config_digest": str(run.meta["config_digest"]),
            "code_version": str(run.meta["code_version"]),
            "swarm": {"index": index, "seed": seed, "reason": reason},
            "models": models,
        }, signing_key)
        if out.exists():
            out.rmdir()
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return ExportResult(out, index, seed, reason, bundle_id(data), sorted(p.name for p in out.iterdir()))
