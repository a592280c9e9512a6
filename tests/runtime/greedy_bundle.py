"""A signed bundle whose ONNX actors reproduce the greedy dispatcher, for SIL tests that must finish the task.

Trained quality cannot be relied on in a test, so nothing is trained by MA-DDPG here: a tiny
:class:`~trainer.nets.BatchedMLP` (one network per truck, as a run holds them) is fitted in a few
seconds to imitate :func:`trainer.baselines.dispatch.greedy_policy` on *every* observation the
site can produce (all cells and loads of all trucks, with random in-service flags and loads
remaining), checked to agree on all of them, written as a run directory in the format
``coophaul train`` writes, and exported with the real export tool (``trainer.export.write_bundle``).

    python -m tests.runtime.greedy_bundle --out DIR     # DIR/bundle, DIR/keys/signing.{key,pub}
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch

from onboard.contract.actions import n_actions
from onboard.contract.observation import encode, site_obs_dim
from onboard.contract.site import Site, load_site
from tools.commands.keys import load_signing_key, new_keypair
from trainer.baselines.dispatch import greedy_policy
from trainer.export import write_bundle
from trainer.nets import BatchedMLP

HIDDEN = 64


def all_observations(site: Site, rng: np.random.Generator, copies: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Every (cell, loaded) combination of every truck, ``copies`` times with random service flags and
    loads remaining; returns obs ``(N, B, D)`` and the greedy actions ``(N, B)``."""
    n, c = site.n_trucks, site.graph.n_cells
    combos = np.array(list(itertools.product(range(c), repeat=n)), dtype=np.int64).T  # (N, C^N)
    loads = np.array(list(itertools.product((False, True), repeat=n)), dtype=bool).T  # (N, 2^N)
    cells = np.repeat(combos, loads.shape[1], axis=1)
    loaded = np.tile(loads, combos.shape[1])
    cells, loaded = np.tile(cells, copies), np.tile(loaded, copies)
    b = cells.shape[1]
    service = rng.random((n, b)) < 0.3
    remaining = rng.integers(1, site.task.target_loads + 1, size=b)
    obs = encode(cells, loaded, service, remaining, site.task.target_loads, c)
    return obs, greedy_policy(site)(obs)


def ignored_features(site: Site) -> list[int]:
    """Observation features the greedy dispatcher does not read: every truck's in-service flag, loads remaining."""
    c = site.graph.n_cells
    width = c + 2
    return [j * width + c + 1 for j in range(site.n_trucks)] + [site_obs_dim(site) - 1]


def fit_greedy(site: Site, seed: int = 0, max_epochs: int = 3000) -> BatchedMLP:
    """Fit one MLP per truck until it agrees with the greedy dispatcher on every observation.

    The first layer's weights on the features greedy ignores are held at zero, so the network is
    exactly invariant to them and agreeing on every (cell, loaded) combination is agreeing everywhere.
    """
    torch.set_num_threads(1)  # a thread pool on a busy 2-core machine is 20x slower for this size
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    obs, act = all_observations(site, rng, copies=1)
    x, y = torch.from_numpy(obs), torch.from_numpy(act)
    check_obs, check_act = all_observations(site, rng, copies=1)
    n = site.n_trucks
    net = BatchedMLP(n, [site_obs_dim(site), HIDDEN, HIDDEN, n_actions(site)])
    ignored = ignored_features(site)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for epoch in range(max_epochs):
        with torch.no_grad():
            net.weights[0][:, ignored, :] = 0.0
        logits = net(x)
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), y.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if epoch % 25 == 24:
            with torch.no_grad():
                net.weights[0][:, ignored, :] = 0.0
                agree = (net(torch.from_numpy(check_obs)).argmax(-1).numpy() == check_act).mean()
                if agree == 1.0 and bool((net(x).argmax(-1) == y).all()):
                    print(f"greedy imitation: agrees on every observation after {epoch + 1} epochs", file=sys.stderr)
                    return net.eval()
    raise RuntimeError(f"the imitation did not reach 100 % agreement in {max_epochs} epochs (loss {loss.item():.4f})")


def write_run(path: Path, site_name: str = "default", seed: int = 0) -> Path:
    """A run directory (run.json, actors.pt, results.json) holding one swarm: the fitted greedy imitation."""
    site = load_site(site_name)
    net = fit_greedy(site, seed)
    path.mkdir(parents=True, exist_ok=True)
    meta = {
        "config": {"site": site_name, "hidden": HIDDEN, "fee": 0.0, "belief": "greedy-imitation"},
        "seeds": [seed],
        "site": site.name,
        "site_sha256": site.sha256,
        "config_digest": "greedy-imitation",
        "code_version": "0.1.0",
        "trucks": site.n_trucks,
        "obs_dim": site_obs_dim(site),
        "n_actions": n_actions(site),
    }
    (path / "run.json").write_text(json.dumps(meta, indent=2))
    torch.save({"actor": net.state_dict(), "header": {"seeds": [seed]}}, path / "actors.pt")
    (path / "results.json").write_text(json.dumps({"site": site.name, "swarms": [
        {"seed": seed, "finished": True, "test_steps": None, "test_score": None}]}))
    return path


def make_bundle(out: Path, site_name: str = "default") -> tuple[Path, Path, Path]:
    """Fit, write the run, make a key pair and export; returns (bundle, signing.key, signing.pub)."""
    run = write_run(out / "run", site_name)
    priv, pub, _ = new_keypair(out / "keys")
    bundle = out / "bundle"
    write_bundle(run, bundle, load_signing_key(priv), swarm=0)
    return bundle, priv, pub


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m tests.runtime.greedy_bundle", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="directory for run/, keys/ and bundle/")
    ap.add_argument("--site", default="default")
    args = ap.parse_args()
    bundle, priv, pub = make_bundle(args.out, args.site)
    print(json.dumps({"bundle": str(bundle), "key": str(priv), "pub": str(pub)}))


if __name__ == "__main__":
    main()
