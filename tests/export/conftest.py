"""A tiny run directory, a key pair and an exported bundle, built once per session.

The run is written by hand in the format ``trainer/train.py`` writes (run.json, actors.pt,
results.json) from a randomly initialised :class:`BatchedMLP`, so these tests do not depend
on training. The weights are scaled up so that logits are spread and argmax ties are rare:
parity must then hold on a real decision, not on near-uniform noise.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from onboard.contract.actions import n_actions
from onboard.contract.observation import site_obs_dim
from onboard.contract.site import load_site
from tools.commands.keys import load_signing_key, new_keypair
from trainer.export import write_bundle
from trainer.nets import BatchedMLP

SITE = load_site("default")
SEEDS = [3, 11, 29]
HIDDEN = 32
# swarm 1 finished fastest, swarm 2 finished slower, swarm 0 did not finish: auto must pick 1
RESULTS = [
    {"seed": 3, "finished": False, "test_steps": None, "test_score": None},
    {"seed": 11, "finished": True, "test_steps": 41, "test_score": 159},
    {"seed": 29, "finished": True, "test_steps": 57, "test_score": 143},
]


def make_run(path: Path, seeds: list[int] = SEEDS, results: list[dict] | None = RESULTS, weight_seed: int = 0,
             scale: float = 4.0) -> Path:
    """Write a run directory; returns it."""
    path.mkdir(parents=True, exist_ok=True)
    n, d, a = SITE.n_trucks, site_obs_dim(SITE), n_actions(SITE)
    k = len(seeds) * n
    gens = [torch.Generator().manual_seed(weight_seed * 1000 + i) for i in range(k)]
    net = BatchedMLP(k, [d, HIDDEN, HIDDEN, a], generators=gens)
    with torch.no_grad():
        for w in net.weights:
            w.mul_(scale)
    meta = {
        "config": {"site": "default", "hidden": HIDDEN, "fee": 0.0},
        "seeds": list(seeds),
        "site": SITE.name,
        "site_sha256": SITE.sha256,
        "config_digest": "0123456789abcdef",
        "code_version": "0.1.0",
        "trucks": n,
        "obs_dim": d,
        "n_actions": a,
    }
    (path / "run.json").write_text(json.dumps(meta, indent=2))
    torch.save({"actor": net.state_dict(), "header": {"seeds": list(seeds)}}, path / "actors.pt")
    if results is not None:
        (path / "results.json").write_text(json.dumps({"site": SITE.name, "swarms": results}))
    return path


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_run(tmp_path_factory.mktemp("run") / "run")


@pytest.fixture(scope="session")
def keys(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    priv, pub, _ = new_keypair(tmp_path_factory.mktemp("keys"))
    return priv, pub


@pytest.fixture(scope="session")
def bundle(run_dir: Path, keys: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The exported bundle (auto swarm). Read-only by convention: tests that damage one copy it first."""
    out = tmp_path_factory.mktemp("bundle") / "bundle"
    write_bundle(run_dir, out, load_signing_key(keys[0]))
    return out


@pytest.fixture(scope="session")
def other_bundle(run_dir: Path, keys: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A second valid bundle from the same run (swarm 2), for install/upgrade tests."""
    out = tmp_path_factory.mktemp("bundle2") / "bundle"
    write_bundle(run_dir, out, load_signing_key(keys[0]), swarm=2)
    return out


@pytest.fixture
def bundle_copy(bundle: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "bundle"
    shutil.copytree(bundle, dst)
    return dst
