"""A truck's actor at run time: one exported ONNX model, run by onnxruntime on one core.

The model maps observations ``obs`` float32 ``[batch, obs_dim]`` (:func:`onboard.contract.observation.encode`)
to action probabilities ``probs`` float32 ``[batch, n_actions]``; the truck acts greedily (argmax),
as the study's test task does. The session is pinned to one thread with spinning off: a truck's
computer also runs estimation, links and the safety layer, and a spinning thread pool would burn a
core to save microseconds on a model this small.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import onnxruntime as ort

from onboard.bundle import BundleError, PublicKeyLike, current_bundle, read_manifest, verify_bundle
from onboard.contract.observation import LAYOUT_VERSION
from onboard.errors import CoophaulError


class PolicyError(CoophaulError):
    """A model cannot be loaded or does not fit what the caller expects."""


def session_options() -> ort.SessionOptions:
    """One thread, no spinning, sequential: predictable latency next to the rest of the runtime."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3  # warnings about unused initializers etc. are not the truck's business
    return so


class OnnxActor:
    """One truck's exported actor. ``expect`` maps metadata keys to the values this truck requires."""

    def __init__(self, model_path: str | os.PathLike, expect: Mapping[str, str] | None = None) -> None:
        self.path = Path(model_path)
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=session_options(),
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for missing, corrupt and invalid models
            first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
            raise PolicyError(f"{self.path}: cannot load the model ({first})") from None
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        for key, want in (expect or {}).items():
            got = self.metadata.get(key)
            if got != str(want):
                raise PolicyError(f"{self.path}: metadata {key} is {got!r}, expected {str(want)!r}")
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in inputs] != ["obs"] or [o.name for o in outputs] != ["probs"]:
            raise PolicyError(f"{self.path}: expected one input 'obs' and one output 'probs'")
        dim = inputs[0].shape[-1]
        if not isinstance(dim, int):
            raise PolicyError(f"{self.path}: input 'obs' has no fixed feature size")
        self.obs_dim = dim
        n = outputs[0].shape[-1]
        self.n_actions = n if isinstance(n, int) else len(json.loads(self.metadata.get("action_names", "[]")))
        # The one-observation path binds preallocated buffers once (onnxruntime IOBinding): a decision
        # then costs one run on memory already in place, not the generic feed-dict call.
        self._in = np.zeros((1, dim), dtype=np.float32)
        self._out = np.zeros((1, self.n_actions), dtype=np.float32)
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input("obs", self._in)
        self._binding.bind_output("probs", "cpu", 0, np.float32, self._out.shape, self._out.ctypes.data)
        self.input = self._in[0]
        """The bound input row: an observation built here (e.g. by
        :class:`onboard.contract.observation.TruckObservation`) is acted on without a copy."""

    def probs(self, obs: np.ndarray) -> np.ndarray:
        """Action probabilities: ``(obs_dim,) -> (n_actions,)`` or ``(B, obs_dim) -> (B, n_actions)``."""
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        if single:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise PolicyError(f"obs: shape {tuple(np.shape(obs))}, this model takes (B, {self.obs_dim})")
        (p,) = self.session.run(["probs"], {"obs": np.ascontiguousarray(x)})
        return p[0] if single else p

    def act(self, obs: np.ndarray) -> int:
        """The greedy action for one observation ``(obs_dim,)``, through the bound buffers."""
        if obs is not self.input:
            if np.shape(obs) != (self.obs_dim,):
                raise PolicyError(f"obs: act takes one observation ({self.obs_dim},), got shape {tuple(np.shape(obs))}")
            np.copyto(self.input, obs, casting="same_kind")
        self.session.run_with_iobinding(self._binding)
        return int(self._out.argmax())

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions ``(B,)`` int64 for a batch ``(B, obs_dim)``."""
        return self.probs(obs).argmax(axis=-1).astype(np.int64)


def onnx_policy(
    bundle_dir: str | os.PathLike,
    n_trucks: int,
    public_key: PublicKeyLike | None = None,
    site_sha256: str | None = None,
) -> Callable[[np.ndarray], np.ndarray]:
    """A policy for the whole fleet from a bundle: ``obs (N, B, D) -> actions (N, B)``; truck i runs its own model.

    With ``public_key`` (and ``site_sha256``) the bundle is verified as a truck would; without, only its
    manifest is read (evaluating an export you just made on this machine).
    """
    bundle_dir = Path(bundle_dir)
    if public_key is not None:
        if site_sha256 is None:
            raise PolicyError("site_sha256: needed to verify a bundle")
        manifest = verify_bundle(bundle_dir, public_key, 0, site_sha256, LAYOUT_VERSION).manifest
    else:
        manifest = read_manifest(bundle_dir)
    if manifest["trucks"] != n_trucks:
        raise PolicyError(f"{bundle_dir}: bundle is for {manifest['trucks']} trucks, the environment has {n_trucks}")
    if manifest["layout_version"] != LAYOUT_VERSION:
        raise BundleError(f"{bundle_dir}: bundle uses observation layout {manifest['layout_version']}, "
                          f"this code encodes layout {LAYOUT_VERSION}")
    actors = [
        OnnxActor(bundle_dir / manifest["models"][str(i)],
                  expect={"truck_id": str(i), "site_sha256": manifest["site_sha256"]})
        for i in range(n_trucks)
    ]

    def policy(obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != 3 or obs.shape[0] != n_trucks:
            raise PolicyError(f"obs: shape {obs.shape}, expected ({n_trucks}, B, obs_dim)")
        return np.stack([a.actions(obs[i]) for i, a in enumerate(actors)])

    policy.actors = actors  # type: ignore[attr-defined]  # for inspection (metadata, paths)
    return policy


def installed_actor(root: str | os.PathLike, truck: int, public_key: PublicKeyLike, site_sha256: str) -> OnnxActor:
    """The actor a truck runs: ``root/current``, verified again at start-up (the disk may have changed since)."""
    current = current_bundle(root)
    if current is None:
        raise BundleError(f"{root}: no bundle installed (coophaul flash BUNDLE --target {root} ...)")
    info = verify_bundle(current, public_key, truck, site_sha256, LAYOUT_VERSION)
    return OnnxActor(info.model, expect={"truck_id": str(truck), "site_sha256": site_sha256,
                                         "observation_layout_version": str(LAYOUT_VERSION)})
