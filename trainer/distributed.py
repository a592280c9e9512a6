"""Scale-out of swarm training over a Dask distributed cluster (optional extra ``dask``).

The seeds are split into groups; each group is one batched :class:`SwarmTrainer`
run on a worker, writing ``OUT/groups/<k>/``. When all are done the groups are
merged into one ordinary run directory (actors concatenated, metrics
appended), so ``evaluate`` and ``export`` see no difference. ``local`` starts a
``LocalCluster(host="127.0.0.1", dashboard_address=None)``: nothing listens or
sends beyond loopback. (Not Ray: at start-up it queries cloud metadata services.)
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from onboard.errors import CoophaulError
from trainer.config import TrainConfig


def _train_group(cfg_json: str, seeds: list[int], out: str, resume: bool) -> dict:
    from trainer.config import TrainConfig
    from trainer.train import SwarmTrainer

    cfg = TrainConfig.model_validate_json(cfg_json)
    return SwarmTrainer(cfg, seeds, Path(out), quiet=True).run(resume=resume)


def _client(address: str) -> Any:  # a dask.distributed.Client
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise CoophaulError("--dask: needs the dask extra (pip install 'coophaul[dask]')") from None
    if address == "local":
        cluster = LocalCluster(host="127.0.0.1", dashboard_address=None, n_workers=2, threads_per_worker=1,
                               processes=True)
        client = Client(cluster)
        addresses = [client.scheduler.address, *client.scheduler_info()["workers"]]
        if not all(a.startswith("tcp://127.0.0.1:") for a in addresses):  # the loopback-only promise, checked
            client.close()
            cluster.close()
            raise CoophaulError(f"--dask local: a cluster address left loopback: {addresses}")
        return client
    if not address.startswith("tcp://"):
        raise CoophaulError(f"--dask {address!r}: expected tcp://HOST:PORT or 'local'")
    try:
        return Client(address, timeout=10)
    except OSError as exc:
        raise CoophaulError(f"--dask {address}: cannot reach the scheduler ({exc})") from None


def train_on_dask(cfg: TrainConfig, seeds: list[int], out: Path, address: str, groups: int = 2,
                  resume: bool = False) -> dict:
    groups = max(1, min(groups, len(seeds)))
    parts = [seeds[i::groups] for i in range(groups)]
    cfg_json = cfg.model_copy(update={"threads": 1}).model_dump_json()  # one thread per worker process
    client = _client(address)  # refuse an unreachable scheduler before anything is created
    try:
        out.mkdir(parents=True, exist_ok=True)
        futures = [
            client.submit(_train_group, cfg_json, part, str(out / "groups" / str(k)), resume, pure=False)
            for k, part in enumerate(parts)
        ]
        results = client.gather(futures)
    finally:
        cluster = getattr(client, "cluster", None)
        client.close()
        if cluster is not None:
            cluster.close()
    return merge_groups(out, [out / "groups" / str(k) for k in range(groups)], results)


def merge_groups(out: Path, dirs: list[Path], results: list[dict]) -> dict:
    """One run directory from group runs: seeds in the order given, actors concatenated."""
    metas = [json.loads((d / "run.json").read_text()) for d in dirs]
    blobs = [torch.load(d / "actors.pt", map_location="cpu", weights_only=False) for d in dirs]
    actor = {k: torch.cat([b["actor"][k] for b in blobs], dim=0) for k in blobs[0]["actor"]}
    seeds = [s for m in metas for s in m["seeds"]]
    meta = {**metas[0], "seeds": seeds, "groups": [str(d) for d in dirs]}
    (out / "run.json").write_text(json.dumps(meta, indent=2))
    torch.save({"actor": actor, "header": {**blobs[0]["header"], "seeds": seeds}}, out / "actors.pt")
    with open(out / "metrics.csv", "w", newline="") as f:
        writer = None
        for d in dirs:
            with open(d / "metrics.csv") as g:
                for row in csv.DictReader(g):
                    if writer is None:
                        writer = csv.DictWriter(f, fieldnames=list(row))
                        writer.writeheader()
                    writer.writerow(row)
    merged = {**results[0], "swarms": [s for r in results for s in r["swarms"]]}
    merged["finish_rate"] = sum(s["finished"] for s in merged["swarms"]) / len(merged["swarms"])
    (out / "results.json").write_text(json.dumps(merged, indent=2))
    return merged


def dask_runner(address: str) -> Callable[[TrainConfig, list[int], Path], dict]:
    if address != "local":  # an unreachable scheduler is refused now, before any output is written
        _client(address).close()

    def run(cfg: TrainConfig, seeds: list[int], out: Path) -> dict:
        return train_on_dask(cfg, seeds, out, address, resume=True)

    return run
