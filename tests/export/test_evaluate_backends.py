"""``coophaul evaluate --backend onnx`` scores the exported bundle exactly as the torch actors score."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.policy import onnx_policy
from tests.export.test_cli import coophaul, one_line_error
from tools.commands.keys import load_signing_key, new_keypair
from trainer.config import load_config
from trainer.env.task import TaskConfig
from trainer.evaluate import load_learner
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
