"""Export: torch/onnxruntime parity, a clean ONNX graph, its metadata, swarm choice, run-dir refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from onboard.bundle import MODEL_METADATA_KEYS
from onboard.contract.actions import action_names
from onboard.contract.observation import LAYOUT_VERSION, describe, encode, site_obs_dim
from onboard.decider.policy import OnnxActor
from tests.export.conftest import SEEDS, SITE, make_run
from tools.commands.keys import load_signing_key
from trainer.export import ExportError, load_run, pick_swarm, write_bundle

N_OBS = 10_000
SWARM = 1  # what auto picks from conftest.RESULTS


def valid_observations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(N, n, D)``: every truck's observation of ``n`` random fleet states, encoded as onboard does."""
    g = SITE.graph
    t = SITE.n_trucks
    target = SITE.task.target_loads
    return encode(rng.integers(0, g.n_cells, (t, n)), rng.random((t, n)) < 0.5, rng.random((t, n)) < 0.3,
                  rng.integers(0, target + 1, n), target, g.n_cells)


def torch_probs(run_dir: Path, swarm: int, truck: int, obs: np.ndarray) -> np.ndarray:
    """Probabilities as training computes them: the batched actor over all K networks, softmax of logits."""
    run = load_run(run_dir)
    k = run.actor.k
    x = torch.zeros(k, obs.shape[0], obs.shape[1])
    net = swarm * run.trucks + truck
    x[net] = torch.from_numpy(obs)
    with torch.no_grad():
        return torch.softmax(run.actor(x)[net].double(), dim=-1).numpy()


@pytest.mark.parametrize("truck", range(SITE.n_trucks))
def test_onnx_matches_torch_on_10k_valid_and_10k_dense_observations(run_dir: Path, bundle: Path, truck: int) -> None:
    rng = np.random.default_rng(truck)
    valid = valid_observations(N_OBS, rng)[truck]
    dense = rng.normal(0.0, 1.0, (N_OBS, site_obs_dim(SITE))).astype(np.float32)
    actor = OnnxActor(bundle / f"truck_{truck}.onnx")
    for name, obs in (("valid", valid), ("dense", dense)):
        want = torch_probs(run_dir, SWARM, truck, obs)
        got = actor.probs(obs)
        assert got.dtype == np.float32 and got.shape == want.shape
        delta = float(np.abs(got - want).max())
        # a parity test that cannot fail is no test: the two argmaxes must agree on real decisions
        assert len(np.unique(want.argmax(-1))) > 1, f"{name}: the test actor always picks one action"
        mismatches = int((got.argmax(-1) != want.argmax(-1)).sum())
        print(f"truck {truck} {name}: max|dp| = {delta:.2e}, argmax mismatches {mismatches}/{len(obs)}")
        assert mismatches == 0
        assert delta <= 1e-5
        np.testing.assert_allclose(got.sum(-1), 1.0, atol=1e-5)


def test_onnx_graph_is_checker_clean_opset_17_with_dynamic_batch(bundle: Path) -> None:
    for truck in range(SITE.n_trucks):
        model = onnx.load(str(bundle / f"truck_{truck}.onnx"))
        onnx.checker.check_model(model, full_check=True)
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        (inp,), (out,) = model.graph.input, model.graph.output
        assert (inp.name, out.name) == ("obs", "probs")
        assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT == out.type.tensor_type.elem_type
        in_dims = inp.type.tensor_type.shape.dim
        assert in_dims[0].dim_param and not in_dims[0].dim_value  # symbolic batch
        assert in_dims[1].dim_value == site_obs_dim(SITE)
        assert out.type.tensor_type.shape.dim[1].dim_value == len(action_names(SITE))
        assert "Softmax" in {n.op_type for n in model.graph.node}


def test_dynamic_batch_runs_at_several_sizes(bundle: Path) -> None:
    actor = OnnxActor(bundle / "truck_0.onnx")
    obs = valid_observations(1000, np.random.default_rng(5))[0]
    whole = actor.probs(obs)
    for b in (1, 7, 256):
        np.testing.assert_allclose(actor.probs(obs[:b]), whole[:b], atol=1e-6)


def test_metadata_says_what_the_model_is(bundle: Path) -> None:
    for truck in range(SITE.n_trucks):
        meta = {p.key: p.value for p in onnx.load(str(bundle / f"truck_{truck}.onnx")).metadata_props}
        assert set(MODEL_METADATA_KEYS) <= set(meta)
        assert meta["observation_layout_version"] == str(LAYOUT_VERSION)
        assert json.loads(meta["action_names"]) == action_names(SITE)
        assert json.loads(meta["observation_features"]) == describe(SITE)
        assert (meta["site"], meta["site_sha256"]) == (SITE.name, SITE.sha256)
        assert meta["config_digest"] == "0123456789abcdef" and meta["code_version"] == "0.1.0"
        assert meta["truck_id"] == str(truck)
        assert (meta["swarm_index"], meta["swarm_seed"]) == (str(SWARM), str(SEEDS[SWARM]))


def test_auto_picks_the_finished_swarm_with_fewest_test_steps(run_dir: Path) -> None:
    index, reason = pick_swarm(load_run(run_dir), "auto")
    assert index == 1 and "41 steps" in reason


def test_auto_falls_back_to_swarm_0_and_says_so(tmp_path: Path) -> None:
    none_finished = [{"seed": s, "finished": False, "test_steps": None} for s in SEEDS]
    run = load_run(make_run(tmp_path / "a", results=none_finished))
    assert pick_swarm(run, "auto") == (0, "no swarm finished the test task; exporting swarm 0")
    run = load_run(make_run(tmp_path / "b", results=None))
    assert pick_swarm(run, "auto")[0] == 0 and "no results.json" in pick_swarm(run, "auto")[1]


def test_explicit_swarm_and_its_range(run_dir: Path) -> None:
    run = load_run(run_dir)
    assert pick_swarm(run, "2")[0] == 2
    for bad in ("3", "-1", "best"):
        with pytest.raises(ExportError, match="--swarm"):
            pick_swarm(run, bad)


def test_export_refuses_a_run_whose_site_changed(run_dir: Path, tmp_path: Path, keys: tuple[Path, Path]) -> None:
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    meta = json.loads((run / "run.json").read_text())
    meta["site_sha256"] = "0" * 64
    (run / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ExportError, match="site map changed since training"):
        write_bundle(run, tmp_path / "out", load_signing_key(keys[0]))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("damage", ["no run.json", "garbage actors.pt", "wrong hidden size", "missing key"])
def test_export_refuses_a_broken_run_dir_in_one_line(run_dir: Path, tmp_path: Path, keys: tuple[Path, Path],
                                                     damage: str) -> None:
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    meta = json.loads((run / "run.json").read_text())
    if damage == "no run.json":
        (run / "run.json").unlink()
    elif damage == "garbage actors.pt":
        (run / "actors.pt").write_bytes(b"\x00not a torch file")
    elif damage == "wrong hidden size":
        meta["config"]["hidden"] = 16
        (run / "run.json").write_text(json.dumps(meta))
    else:
        del meta["obs_dim"]
        (run / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ExportError) as err:
        write_bundle(run, tmp_path / "out", load_signing_key(keys[0]))
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_export_will_not_overwrite_a_bundle(bundle: Path, run_dir: Path, keys: tuple[Path, Path]) -> None:
    before = (bundle / "manifest.json").read_bytes()
    with pytest.raises(ExportError, match="already exists"):
        write_bundle(run_dir, bundle, load_signing_key(keys[0]))
    assert (bundle / "manifest.json").read_bytes() == before
