"""Scale-out of swarm training over a Dask distributed cluster (optional extra ``dask``).

The seeds are split into groups; each group is one batched :class:`SwarmTrainer`
run on a worker, writing ``OUT/groups/<k>/``. When all are done the groups are
merged into one ordinary run directory (actors concatenated, metrics
appended), so ``evaluate`` and ``export`` see no difference. ``local`` starts a
``LocalCluster`` on 127.0.0.1 with no dashboard: nothing listens or sends beyond
loopback. (Not Ray: at start-up it queries cloud metadata services.) Its scheduler
serves HTTP (health and metrics routes) whatever the dashboard setting, on 8787
unless told otherwise; it is given a free loopback port, so that two local
clusters do not contend for 8787.
"""

from __future__ import annotations

import csv
import json
import logging
import time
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
        cluster = LocalCluster(host="127.0.0.1", dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                               n_workers=2, threads_per_worker=1, processes=True)
        client = Client(cluster)
        addresses = [client.scheduler.address, *client.scheduler_info()["workers"]]
        if not all(a.startswith("tcp://127.0.0.1:") for a in addresses):  # the loopback-only promise, checked
            client.shutdown()
            raise CoophaulError(f"--dask local: a cluster address left loopback: {addresses}")
        return client
    if not address.startswith("tcp://"):
        raise CoophaulError(f"--dask {address!r}: expected tcp://HOST:PORT or 'local'")
    try:
        return Client(address, timeout=10)
    except OSError as exc:
        raise CoophaulError(f"--dask {address}: cannot reach the scheduler ({exc})") from None


def _close(client: Any) -> None:
    """Close the client; a ``local`` cluster is shut down with it, a remote one is left running for its other
    users. A local worker that has trained torch networks can take more than the nanny's 4 s to exit; it is then
    killed, its work being done and gathered, so that warning is kept off a normal shutdown."""
    if getattr(client, "cluster", None) is None:
        client.close()
        return
    nanny = logging.getLogger("distributed.nanny")
    level = nanny.level
    nanny.setLevel(logging.ERROR)
    try:
        client.shutdown()
    finally:
        nanny.setLevel(level)


def train_on_dask(cfg: TrainConfig, seeds: list[int], out: Path, address: str, groups: int = 2,
                  resume: bool = False, say: Callable[[str], None] | None = None) -> dict:
    """Train ``seeds`` in ``groups`` groups on the cluster at ``address``; ``say`` gets a line of progress as the
    cluster is up and as each group finishes (the workers' own displays are off: they are other processes)."""
    if groups < 1:
        raise CoophaulError(f"--workers: must be >= 1, got {groups}")
    say = say or (lambda _line: None)
    groups = min(groups, len(seeds))
    parts = [seeds[i::groups] for i in range(groups)]
    cfg_json = cfg.model_copy(update={"threads": 1}).model_dump_json()  # one thread per worker process
    started = time.perf_counter()
    where = "the local Dask cluster (127.0.0.1)" if address == "local" else f"the Dask cluster at {address}"
    if address == "local":
        say("starting a local Dask cluster (worker processes on 127.0.0.1)")
    client = _client(address)  # refuse an unreachable scheduler before anything is created
    futures: dict[Any, int] = {}
    try:
        from dask.distributed import as_completed

        out.mkdir(parents=True, exist_ok=True)
        futures = {
            client.submit(_train_group, cfg_json, part, str(out / "groups" / str(k)), resume, pure=False): k
            for k, part in enumerate(parts)
        }
        say(f"{len(parts)} group(s) of swarms sent to {where}; a line as each one finishes")
        results: list[dict] = [{} for _ in parts]
        for future in as_completed(futures):
            k = futures[future]
            results[k] = future.result()
            done = sum(s["finished"] for s in results[k]["swarms"])
            say(f"group {k + 1}/{len(parts)} (seeds {', '.join(map(str, parts[k]))}) done: {done}/{len(parts[k])} "
                f"swarms finished the test task ({time.perf_counter() - started:.0f} s)")
    finally:
        for future in futures:  # released before the shutdown: it must not look like losing them
            future.release()
        futures.clear()
        _close(client)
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
        offset = 0  # a group's swarm i is the merged run's swarm offset + i, as in actors.pt and results.json
        for d, m in zip(dirs, metas, strict=True):
            with open(d / "metrics.csv") as g:
                for row in csv.DictReader(g):
                    if writer is None:
                        writer = csv.DictWriter(f, fieldnames=list(row))
                        writer.writeheader()
                    writer.writerow({**row, "swarm": str(offset + int(row["swarm"]))})
            offset += len(m["seeds"])
    merged = {**results[0], "swarms": [s for r in results for s in r["swarms"]]}
    merged["finish_rate"] = sum(s["finished"] for s in merged["swarms"]) / len(merged["swarms"])
    (out / "results.json").write_text(json.dumps(merged, indent=2))
    return merged


Runner = Callable[[TrainConfig, list[int], Path], dict]


def dask_runner(address: str, say: Callable[[str], None] | None = None) -> Runner:
    if address != "local":  # an unreachable scheduler is refused now, before any output is written
        _client(address).close()

    def run(cfg: TrainConfig, seeds: list[int], out: Path) -> dict:
        return train_on_dask(cfg, seeds, out, address, resume=True, say=say)

    return run
