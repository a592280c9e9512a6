"""Training configuration: one validated model, a docstring per field, named setups in YAML."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from onboard.contract.site import SHIPPED
from onboard.errors import CoophaulError

CONFIG_DIR = Path(__file__).parent / "configs"  # the named setups


class TrainConfig(BaseModel):
    """How a swarm is trained. Defaults are the study's best setup (maximum belief, no fee)."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True, allow_inf_nan=False)

    algo: Literal["ma-ddpg", "iddpg", "maddpg-central"] = "ma-ddpg"
    """``ma-ddpg``: the study's method (actor, partner-action network, critic Q(o, a_self, a_partner) and a
    belief); ``iddpg``: independent DDPG, no partner network, critic Q(o, a_self); ``maddpg-central``: Lowe et
    al. 2017, a centralised critic over every truck's observation and action, Gumbel-softmax actors."""
    belief: Literal["maximum", "expectation"] = "maximum"
    """How the partner estimate weights the critic (study eq. 6-8): ``expectation`` w = p(a_p);
    ``maximum`` w = delta at argmax p(a_p)."""
    critic: Literal["auto", "joint", "pairwise"] = "auto"
    """Form of the ``ma-ddpg`` critic (:mod:`trainer.maddpg`): ``joint``, the study's Q(o, a_self, a_partners)
    with A^N outputs; ``pairwise``, a sum over partners of Q_p(o, a_self, a_p), (N-1) A^2 outputs, each term
    weighted by that partner's belief; ``auto``, joint for two trucks (the study's form) and pairwise beyond."""
    fee: float = Field(0.0, ge=0.0, le=1.0)
    """Cooperation fee delta (study eq. 11): each other truck receives fee x every direct reward."""
    actor_loss: Literal["cross-entropy", "soft-cross-entropy"] = "cross-entropy"
    """``cross-entropy`` toward the belief-weighted argmax action (the study's form); ``soft-cross-entropy``
    toward a softmax of the belief-weighted Q values (temperature ``actor_temperature``)."""
    actor_temperature: float = Field(0.05, gt=0.0)
    """Temperature of the soft cross-entropy target (only for ``actor_loss: soft-cross-entropy``)."""

    site: str = "default"
    """Site to train on: a shipped site name or a YAML path (kept absolute, so that the run's ``evaluate`` and
    ``export`` find it from any directory; its sha256, in run.json, tells a changed file)."""
    start: Literal["fixed", "random", "mixed"] = "mixed"
    """Training episodes' start: ``mixed`` runs half the environments from random starts, which explores the
    whole site; tests always start fixed."""
    step_cost: float = Field(0.01, ge=0.0)
    """Time cost each truck pays per step."""

    env_steps: int = Field(32_000, ge=1)
    """Environment steps per swarm (summed over its parallel environments): the training budget."""
    budget_scale: Literal["trucks", "none"] = "trucks"
    """How ``env_steps`` and ``buffer_size`` grow with the site: ``trucks`` multiplies both by (N/2)^2 for N > 2
    trucks (1 at N <= 2, the study's two trucks: 2.25x at three trucks, 4x at four, 16x at eight), as each truck
    has more partners to learn to predict and to yield to; ``none`` takes them as given."""
    envs_per_swarm: int = Field(8, ge=1)
    """Parallel environments each swarm collects experience from."""
    buffer_size: int = Field(32_000, ge=100)
    """Replay capacity per swarm, in transitions."""
    batch_size: int = Field(64, ge=1)
    """Transitions per gradient step, per truck."""
    learning_starts: int = Field(2_000, ge=0)
    """Environment steps per swarm collected before the first gradient step."""
    updates_per_step: float = Field(1.0, gt=0.0)
    """Gradient steps per vectorised environment step (one step of all ``envs_per_swarm``)."""
    gamma: float = Field(0.97, gt=0.0, le=1.0)
    """Discount factor."""
    n_step: int = Field(3, ge=1)
    """n-step returns for the critic target (1 = the plain Bellman target of eq. 6)."""
    hidden: int = Field(64, ge=4)
    """Width of the two hidden layers of every network."""
    lr_actor: float = Field(1e-3, gt=0.0)
    """Adam learning rate of the self-action network."""
    lr_critic: float = Field(1e-3, gt=0.0)
    """Adam learning rate of the critic."""
    lr_partner: float = Field(1e-3, gt=0.0)
    """Adam learning rate of the partner-action estimation network."""
    tau: float = Field(0.01, gt=0.0, le=1.0)
    """Soft update rate of the target networks."""
    grad_clip: float = Field(10.0, gt=0.0)
    """Global gradient-norm clip per network."""
    eps_start: float = Field(1.0, ge=0.0, le=1.0)
    """Exploration: probability of a uniformly random action at the start."""
    eps_end: float = Field(0.4, ge=0.0, le=1.0)
    """Exploration floor of the most exploring environment (the ladder takes the others far lower, Ape-X style)."""
    eps_decay: float = Field(0.3, gt=0.0, le=1.0)
    """Fraction of the budget over which exploration decays linearly to ``eps_end``."""
    eps_ladder: float = Field(7.0, ge=0.0)
    """Per-environment exploration ladder (Ape-X): environment e of E explores with eps ** (1 + ladder * e /
    (E - 1)), so some environments always act almost greedily — the way the test runs — and a policy that
    deadlocks without noise meets its deadlock in training. 0 turns it off."""
    lr_final: float = Field(0.1, gt=0.0, le=1.0)
    """Learning rates decay linearly to this fraction of their start over the budget."""
    eval_every: int = Field(4_000, ge=1)
    """Environment steps per swarm between test evaluations."""
    eval_random_starts: int = Field(16, ge=0)
    """Validation episodes from seeded random starts (never the test's fixed start), run at every evaluation:
    they pick the actors kept (``keep``) and give the robustness figure."""
    keep: Literal["best-validation", "last"] = "best-validation"
    """Which actors a swarm ends with: ``best-validation``, those of the evaluation with the best validation
    result (finish rate over the random starts, then fewest steps; later wins ties) — early stopping on a
    validation set that excludes the test start; ``last``, the actors at the end of the budget."""
    threads: int = Field(1, ge=1)
    """torch intra-op threads (fixed so that runs are bit-for-bit repeatable). One is fastest for these small
    networks, and immune to the slow-down that OpenMP threads suffer on a shared machine."""
    checkpoint_every: int = Field(8_000, ge=1)
    """Environment steps per swarm between checkpoints."""

    @field_validator("site")
    @classmethod
    def _site_path_absolute(cls, site: str) -> str:
        path = Path(site)
        if site in SHIPPED or path.is_absolute() or not path.is_file():  # a missing file: load_site says so
            return site
        return str(path.resolve())

    @model_validator(mode="after")
    def _replay_can_sample(self) -> TrainConfig:
        # learning starts once the replay holds max(learning_starts, batch_size) transitions, envs_per_swarm a
        # step; sampling needs n_step steps stored, so that count must exceed (n_step - 1) * envs_per_swarm
        floor = (self.n_step - 1) * self.envs_per_swarm + 1
        if max(self.learning_starts, self.batch_size) < floor:
            raise ValueError(f"learning_starts: must be >= {floor} ((n_step - 1) * envs_per_swarm + 1, so that "
                             f"the replay holds n_step steps before the first sample) when batch_size is smaller, "
                             f"got learning_starts={self.learning_starts}, batch_size={self.batch_size}")
        return self

    def budget_factor(self, n_trucks: int) -> float:
        """The factor ``budget_scale`` puts on ``env_steps`` and ``buffer_size`` for a site of ``n_trucks``."""
        return max(1.0, n_trucks / 2) ** 2 if self.budget_scale == "trucks" else 1.0

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.model_dump(), sort_keys=True).encode()).hexdigest()[:16]


def named_configs() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def _format(exc: ValidationError, where: str, overrides: dict[str, Any] | None = None) -> str:
    """One line for the first error; a field given in ``overrides`` (``--set``) is blamed on --set, not ``where``."""
    err = exc.errors()[0]
    if not err["loc"]:  # a check across fields: its message names them
        return f"{where}: {err['msg'].removeprefix('Value error, ')}"
    field = ".".join(str(p) for p in err["loc"])
    if overrides is not None and err["loc"][0] in overrides:
        if err["type"] == "extra_forbidden":
            return f"--set {field}={overrides[err['loc'][0]]}: no such config field"
        return f"--set {field}: {err['msg']}"
    return f"{where}: {field}: {err['msg']}"


def load_config(name_or_path: str | Path, **overrides: Any) -> TrainConfig:
    """A named setup (``maximum-fee0``) or a YAML file, with overrides; one-line error on bad input."""
    text = str(name_or_path)
    if text in named_configs():
        path = CONFIG_DIR / f"{text}.yaml"
    else:
        path = Path(text)
        if path.is_dir():
            raise CoophaulError(f"{text}: is a directory, not a config file (a YAML file or a named config: "
                                f"{', '.join(named_configs())})")
        if not path.is_file():
            raise CoophaulError(f"{text}: no such config file or named config (named: {', '.join(named_configs())})")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError:
        raise CoophaulError(f"{path}: not a config file (not UTF-8 text; a config is a YAML file)") from None
    except OSError as exc:
        raise CoophaulError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    except yaml.YAMLError:
        raise CoophaulError(f"{path}: not valid YAML") from None
    if not isinstance(data, dict):
        raise CoophaulError(f"{path}: must be a mapping of config fields")
    data.update(overrides)
    try:
        return TrainConfig(**data)
    except ValidationError as exc:
        raise CoophaulError(_format(exc, str(path), overrides)) from None


def config_from_dict(data: dict[str, Any], where: str = "config") -> TrainConfig:
    try:
        return TrainConfig(**data)
    except ValidationError as exc:
        raise CoophaulError(_format(exc, where)) from None
