"""Scale-out on a Dask LocalCluster bound to 127.0.0.1: groups of swarms merge into one run directory."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from trainer.config import load_config

pytest.importorskip("dask.distributed")


def test_train_on_local_dask_cluster(tmp_path: Path) -> None:
    from trainer.distributed import train_on_dask
    from trainer.evaluate import evaluate_run

    tiny = str(Path(__file__).with_name("tiny.yaml"))
    cfg = load_config("maximum-fee0", site=tiny, env_steps=800, hidden=16, batch_size=16, learning_starts=128,
                      eval_every=400, checkpoint_every=400, eval_random_starts=0)
    results = train_on_dask(cfg, [0, 1, 2], tmp_path / "run", "local", groups=2)
    assert [s["seed"] for s in results["swarms"]] == [0, 2, 1]  # group 0 took seeds 0 and 2
    report = evaluate_run(tmp_path / "run", random_starts=0)
    assert len(report["swarms"]) == 3
    assert (tmp_path / "run" / "groups" / "1" / "checkpoint.pt").is_file()


def test_train_dask_local_shows_progress_and_shuts_down_quietly(tmp_path: Path) -> None:
    tiny = str(Path(__file__).with_name("tiny.yaml"))
    fields = {"site": tiny, "env_steps": 400, "hidden": 16, "batch_size": 16, "learning_starts": 128,
              "eval_every": 400, "eval_random_starts": 0}
    sets = [f"--set={k}={v}" for k, v in fields.items()]
    cmd = [sys.executable, "-m", "tools", "train", "--out", str(tmp_path / "run"), "--seeds", "2", "--dask", "local",
           *sets]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0] == "coophaul train: starting a local Dask cluster (worker processes on 127.0.0.1)", lines
    assert sorted(line.split(" done: ")[0] for line in lines if " done: " in line) == [
        "coophaul train: group 1/2 (seeds 0)", "coophaul train: group 2/2 (seeds 1)"], lines
    assert all(line.startswith("coophaul train: ") for line in lines), lines  # no distributed warnings
    quiet = subprocess.run([*cmd, "--resume", "--quiet"], capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr


def test_a_local_cluster_listens_on_loopback_only_and_leaves_8787_free() -> None:
    """The scheduler's HTTP server (health and metrics) comes up whatever the dashboard setting; it must take a
    free loopback port, not 8787, where a second local cluster would clash with the first."""
    from trainer.distributed import _client, _close

    client = _client("local")
    try:
        http = client.cluster.scheduler.http_server
        where = (http.address, http.port)
    finally:
        _close(client)
    assert where[0] == "127.0.0.1" and where[1] not in (0, 8787), where
