"""The onboard actor: single-threaded sessions, shapes, metadata checks, and a whole bundle driving the env."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from onboard.bundle import BundleError, install_bundle
from onboard.contract.observation import site_obs_dim
from onboard.decider.policy import OnnxActor, PolicyError, installed_actor, onnx_policy
from tests.export.conftest import SITE
from trainer.env.task import TaskConfig
from trainer.env.vector import VectorEnv
from trainer.export import load_run

SWARM = 1


def test_session_is_single_threaded_sequential_without_spinning(bundle: Path) -> None:
    so = OnnxActor(bundle / "truck_0.onnx").session.get_session_options()
    assert (so.intra_op_num_threads, so.inter_op_num_threads) == (1, 1)
    assert so.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_probs_act_and_actions_shapes(bundle: Path) -> None:
    actor = OnnxActor(bundle / "truck_1.onnx")
    d = site_obs_dim(SITE)
    assert (actor.obs_dim, actor.n_actions) == (d, 4)
    obs = np.random.default_rng(0).random((5, d)).astype(np.float32)
    p = actor.probs(obs)
    assert p.shape == (5, 4)
    assert actor.probs(obs[0]).shape == (4,)
    assert actor.act(obs[0]) == int(p[0].argmax())
    np.testing.assert_array_equal(actor.actions(obs), p.argmax(-1))
    with pytest.raises(PolicyError, match=f"this model takes \\(B, {d}\\)"):
        actor.probs(np.zeros((2, d + 1)))
    with pytest.raises(PolicyError, match="act takes one observation"):
        actor.act(obs)


def test_bound_one_observation_path_matches_the_generic_run(bundle: Path) -> None:
    """act() runs on IOBinding buffers; it must see every new observation, copied in or built in place."""
    actor = OnnxActor(bundle / "truck_0.onnx")
    d = site_obs_dim(SITE)
    obs = np.random.default_rng(1).random((2000, d)).astype(np.float32)
    obs[::2] = (obs[::2] > 0.9).astype(np.float32)  # one-hot-like rows too, as the encoder writes
    want = actor.probs(obs).argmax(-1)
    assert len(set(want.tolist())) > 1  # the check below could not tell a stuck output from a right one
    assert [actor.act(o) for o in obs] == want.tolist()
    got = []
    for o in obs:
        actor.input[:] = o  # built in the bound row itself: no copy on act
        got.append(actor.act(actor.input))
    assert got == want.tolist()
    assert actor.act(obs[3].astype(np.float64)) == want[3]


def test_actor_checks_metadata_and_refuses_a_broken_model(bundle: Path, tmp_path: Path) -> None:
    OnnxActor(bundle / "truck_1.onnx", expect={"truck_id": "1", "site_sha256": SITE.sha256})
    with pytest.raises(PolicyError, match="metadata truck_id is '1', expected '0'"):
        OnnxActor(bundle / "truck_1.onnx", expect={"truck_id": "0"})
    broken = tmp_path / "broken.onnx"
    broken.write_bytes((bundle / "truck_0.onnx").read_bytes()[:500])
    with pytest.raises(PolicyError, match="cannot load the model"):
        OnnxActor(broken)


def test_bundle_policy_drives_the_env_exactly_like_the_torch_actor(bundle: Path, run_dir: Path,
                                                                    keys: tuple[Path, Path]) -> None:
    """Roll out with the ONNX bundle; at every step the training-side greedy actions must be identical."""
    run = load_run(run_dir)
    n = SITE.n_trucks
    policy = onnx_policy(bundle, n, public_key=keys[1], site_sha256=SITE.sha256)
    env = VectorEnv(TaskConfig(start="random"), 256, autoreset=True, seed=4)
    obs = env.reset(seed=4)
    seen = set()
    for _ in range(40):
        actions = policy(obs)
        assert actions.shape == (n, 256)
        x = torch.zeros(run.actor.k, 256, obs.shape[-1])
        x[SWARM * n: SWARM * n + n] = torch.from_numpy(obs)
        with torch.no_grad():
            want = run.actor(x)[SWARM * n: SWARM * n + n].argmax(-1).numpy()
        np.testing.assert_array_equal(actions, want)
        seen |= set(np.unique(actions).tolist())
        obs, *_ = env.step(actions)
    assert len(seen) > 1


def test_bundle_policy_refuses_a_fleet_of_another_size_or_a_bad_bundle(bundle: Path, bundle_copy: Path,
                                                                       keys: tuple[Path, Path]) -> None:
    with pytest.raises(PolicyError, match="bundle is for 2 trucks"):
        onnx_policy(bundle, 3)
    with pytest.raises(PolicyError, match=r"expected \(2, B, obs_dim\)"):
        onnx_policy(bundle, 2)(np.zeros((3, 1, site_obs_dim(SITE)), dtype=np.float32))
    (bundle_copy / "truck_1.onnx").write_bytes(b"tampered")
    with pytest.raises(BundleError, match=r"truck_1\.onnx"):
        onnx_policy(bundle_copy, 2, public_key=keys[1], site_sha256=SITE.sha256)


def test_installed_actor_is_the_verified_current_bundle(bundle: Path, keys: tuple[Path, Path], tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="no bundle installed"):
        installed_actor(tmp_path, 1, keys[1], SITE.sha256)
    install_bundle(bundle, tmp_path, 1, keys[1], SITE.sha256)
    actor = installed_actor(tmp_path, 1, keys[1], SITE.sha256)
    assert actor.metadata["truck_id"] == "1"
    (tmp_path / "current" / "truck_1.onnx").write_bytes(b"rotted on the sd card")
    with pytest.raises(BundleError, match=r"truck_1\.onnx"):
        installed_actor(tmp_path, 1, keys[1], SITE.sha256)
