"""``coophaul evaluate --backend onnx`` scores the exported bundle exactly as the torch actors score."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from onboard.decider.policy import onnx_policy
from tests.export.conftest import SEEDS, make_run
from tests.export.test_cli import coophaul, one_line_error
from tools.commands.keys import load_signing_key, new_keypair
from trainer.config import load_config
from trainer.env.task import TaskConfig
from trainer.evaluate import evaluate_run, load_learner
from trainer.export import write_bundle
from trainer.rollout import run_episodes
from trainer.train import SwarmTrainer


def test_onnx_backend_matches_torch(tmp_path: Path) -> None:
    cfg = load_config("maximum-fee0", env_steps=8_000, eval_every=4_000, checkpoint_every=8_000)
    SwarmTrainer(cfg, [5], tmp_path / "run", quiet=True).run()
    new_keypair(tmp_path / "keys")
    write_bundle(tmp_path / "run", tmp_path / "bundle", load_signing_key(tmp_path / "keys" / "signing.key"))
    _, learner = load_learner(tmp_path / "run")
    onnx = onnx_policy(tmp_path / "bundle", 2)

    def torch_policy(obs: np.ndarray) -> np.ndarray:
        return learner.act(obs, 0.0, np.random.default_rng(0), greedy=True)

    # the same 64 episodes from random starts, step for step, through both backends
    task = TaskConfig(start="random")
    np.testing.assert_array_equal(run_episodes(task, torch_policy, 64, seed=1), run_episodes(task, onnx, 64, seed=1))

    def cli(*extra: str) -> dict:
        proc = subprocess.run([sys.executable, "-m", "tools", "evaluate", str(tmp_path / "run"), "--json", *extra],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    by_torch = cli()
    by_onnx = cli("--backend", "onnx", "--bundle", str(tmp_path / "bundle"))
    assert by_onnx["swarms"][0]["test_steps"] == by_torch["swarms"][0]["test_steps"]
    assert by_onnx["optimal_steps"] == by_torch["optimal_steps"] == 69


@pytest.mark.parametrize(("extra", "message"), [
    (["--random-starts", "-4"], "--random-starts: must be >= 0, got -4"),
    (["--bundle", "BUNDLE"], "--bundle: only with --backend onnx"),
    (["--backend", "torch", "--bundle", "BUNDLE"], "--bundle: only with --backend onnx"),
])
def test_evaluate_refuses_bad_options_in_one_line(run_dir: Path, bundle: Path, extra: list[str], message: str) -> None:
    before = sorted(run_dir.iterdir())
    one_line_error(coophaul("evaluate", run_dir, *[str(bundle) if a == "BUNDLE" else a for a in extra]),
                   "coophaul evaluate: error: ", message)
    assert sorted(run_dir.iterdir()) == before


@pytest.mark.parametrize("extra", [[], ["--pub", "PUB"]])
def test_evaluate_onnx_scores_only_an_intact_bundle_of_this_run(run_dir: Path, bundle: Path, keys: tuple[Path, Path],
                                                                tmp_path: Path, extra: list[str]) -> None:
    extra = [str(keys[1]) if a == "PUB" else a for a in extra]

    def evaluate(b: Path, run: Path = run_dir) -> subprocess.CompletedProcess:
        return coophaul("evaluate", run, "--backend", "onnx", "--bundle", b, "--random-starts", "2", *extra)

    ok = evaluate(bundle)
    assert ok.returncode == 0 and f"seed {SEEDS[1]}: " in ok.stdout, ok.stderr
    assert "None" not in ok.stdout  # no "median None steps" when no swarm finished
    tampered = tmp_path / "tampered"
    shutil.copytree(bundle, tampered)
    model = tampered / "truck_0.onnx"
    data = bytearray(model.read_bytes())
    data[-1] ^= 1  # same size, other bytes: what `coophaul flash` refuses
    model.write_bytes(bytes(data))
    one_line_error(evaluate(tampered), "coophaul evaluate: error: ", "truck_0.onnx: sha256 does not match the manifest")
    # a bundle of another run (other seeds), and of a run with another config
    other = make_run(tmp_path / "other", seeds=[4, 12, 30])
    write_bundle(other, tmp_path / "other-bundle", load_signing_key(keys[0]))
    one_line_error(evaluate(tmp_path / "other-bundle"), "exported from another run", f"seed {SEEDS[1]}")
    meta = json.loads((other / "run.json").read_text())
    (other / "run.json").write_text(json.dumps({**meta, "seeds": SEEDS, "config_digest": "fedcba9876543210"}))
    one_line_error(evaluate(bundle, other), "exported from another run", "config digest 0123456789abcdef")


def test_evaluate_pub_verifies_the_signature(run_dir: Path, bundle: Path, tmp_path: Path) -> None:
    _, stranger, _ = new_keypair(tmp_path / "keys")
    one_line_error(coophaul("evaluate", run_dir, "--backend", "onnx", "--bundle", bundle, "--pub", stranger),
                   "manifest.sig: signature does not verify")
    one_line_error(coophaul("evaluate", run_dir, "--pub", stranger), "--pub: only with --backend onnx")


def test_evaluate_human_output_shows_the_random_starts(run_dir: Path) -> None:
    proc = coophaul("evaluate", run_dir, "--random-starts", "4")
    assert proc.returncode == 0, proc.stderr
    swarm_lines = proc.stdout.splitlines()[1:]
    assert len(swarm_lines) == len(SEEDS) and all("/4 random starts finished" in line for line in swarm_lines)
    assert "random starts" not in coophaul("evaluate", run_dir, "--random-starts", "0").stdout


def test_evaluate_says_what_it_is_doing_on_the_way(run_dir: Path) -> None:
    """The 8-11 s of an evaluation: its steps are reported (the CLI shows them in a spinner on a terminal)."""
    said: list[str] = []
    report = evaluate_run(run_dir, random_starts=2, progress=said.append)
    assert [m.split()[0] for m in said] == ["loading", "solving", "scoring"], said
    assert f"scoring {len(SEEDS)} swarm(s) through torch on the test task and 2 random starts" == said[-1]
    assert report["random_starts"] == 2 and len(report["swarms"]) == len(SEEDS)


def test_random_starts_are_the_same_for_every_swarm_swarm_count_and_backend(tmp_path: Path) -> None:
    from tests.trainer.test_training import FAST

    cfg = load_config("maximum-fee0", env_steps=4_000, **FAST)  # tiny site: swarm 0 finishes some random starts
    SwarmTrainer(cfg, [0, 1], tmp_path / "two", quiet=True).run()
    meta = json.loads((tmp_path / "two" / "run.json").read_text())
    blob = torch.load(tmp_path / "two" / "actors.pt", weights_only=True)
    n = meta["trucks"]

    def rerun(name: str, seeds: list[int], nets: list[int]) -> Path:  # the same actors, other swarms beside them
        (tmp_path / name).mkdir()
        (tmp_path / name / "run.json").write_text(json.dumps({**meta, "seeds": seeds}))
        actor = {k: v[nets] for k, v in blob["actor"].items()}
        torch.save({"actor": actor, "header": {**blob["header"], "seeds": seeds}}, tmp_path / name / "actors.pt")
        return tmp_path / name

    one = rerun("one", [0], list(range(n)))  # swarm 0 alone
    swapped = rerun("swapped", [1, 0], [*range(n, 2 * n), *range(n)])  # swarm 0 second
    new_keypair(tmp_path / "keys")
    write_bundle(tmp_path / "two", tmp_path / "bundle", load_signing_key(tmp_path / "keys" / "signing.key"), swarm=0)

    def rates(run: Path, *extra: str | Path) -> list[float]:
        proc = coophaul("evaluate", run, "--random-starts", "64", "--json", *extra)
        assert proc.returncode == 0, proc.stderr
        return [s["random_start_finish_rate"] for s in json.loads(proc.stdout)["swarms"]]

    two = rates(tmp_path / "two")
    assert 0 < two[0] < 1, two  # a result that can tell different starts apart
    assert rates(one) == [two[0]]
    assert rates(swapped) == [two[1], two[0]]
    assert rates(tmp_path / "two", "--backend", "onnx", "--bundle", tmp_path / "bundle") == [two[0]]
