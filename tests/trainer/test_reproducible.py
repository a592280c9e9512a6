"""A swarm's training depends on its seed and config alone: alone, in a batch of 64, or on Dask, bit for bit."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from trainer.config import load_config
from trainer.train import SwarmTrainer

TINY = str(Path(__file__).with_name("tiny.yaml"))
# short but past learning_starts and through two evaluations and a checkpoint, on both training starts
SMALL = {"site": TINY, "env_steps": 800, "hidden": 16, "batch_size": 16, "learning_starts": 128,
         "eval_every": 400, "checkpoint_every": 400, "eval_random_starts": 2}


def _rows(run: Path) -> dict[int, list[dict[str, str]]]:
    """metrics.csv by seed, without the wall-clock rate and the swarm's position in its run."""
    out: dict[int, list[dict[str, str]]] = {}
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            out.setdefault(int(row["seed"]), []).append(
                {k: v for k, v in row.items() if k not in ("steps_per_s", "swarm")})
    return out


def _actor(run: Path, index: int, n_trucks: int = 2) -> list[torch.Tensor]:
    """The kept actor networks of swarm ``index`` of a run (network k = swarm * N + truck)."""
    state = torch.load(run / "actors.pt", weights_only=False)["actor"]
    return [v[index * n_trucks:(index + 1) * n_trucks] for _, v in sorted(state.items())]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("algo", ["maximum-fee0", "maddpg-central"])
def test_a_swarm_alone_equals_the_same_swarm_in_a_batch_of_64(tmp_path: Path, algo: str) -> None:
    cfg = load_config(algo, **SMALL)
    batch = SwarmTrainer(cfg, list(range(64)), tmp_path / "batch", quiet=True).run()
    alone = SwarmTrainer(cfg, [5], tmp_path / "alone", quiet=True).run()
    assert batch["swarms"][5] == alone["swarms"][0]
    assert _rows(tmp_path / "batch")[5] == _rows(tmp_path / "alone")[5]
    assert _same(_actor(tmp_path / "batch", 5), _actor(tmp_path / "alone", 0))
    # and the swarms do differ from each other: the comparison can fail
    assert not _same(_actor(tmp_path / "batch", 4), _actor(tmp_path / "batch", 5))


def test_dask_groups_equal_the_in_process_run_and_are_labelled_apart(tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed")
    from trainer.distributed import train_on_dask

    cfg = load_config("maximum-fee0", **SMALL)
    local = SwarmTrainer(cfg, [0, 1, 2], tmp_path / "local", quiet=True).run()
    dask = train_on_dask(cfg, [0, 1, 2], tmp_path / "dask", "local", groups=2)  # groups: seeds (0, 2) and (1,)
    by_seed = {s["seed"]: s for s in dask["swarms"]}
    assert [by_seed[s["seed"]] for s in local["swarms"]] == local["swarms"]
    assert _rows(tmp_path / "dask") == _rows(tmp_path / "local")
    with open(tmp_path / "dask" / "metrics.csv") as f:
        labels = {(row["swarm"], row["seed"]) for row in csv.DictReader(f)}
    assert labels == {("0", "0"), ("1", "2"), ("2", "1")}  # the merged run's order: group 0's, then group 1's
    order = [s["seed"] for s in dask["swarms"]]
    for i, seed in enumerate(order):
        assert _same(_actor(tmp_path / "dask", i), _actor(tmp_path / "local", seed))
