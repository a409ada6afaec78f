"""The training configuration: one typed dataclass, the only place defaults are defined.

Precedence, lowest first: these defaults, the map's preset (the paper's k and epsilon anneal),
a config file (YAML or JSON, flat keys), then ``--set key=value`` and explicit CLI flags.
Unknown keys and values of the wrong type are errors that name the key.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, fields
from enum import StrEnum
from pathlib import Path
from typing import Any

import yaml

ALGOS = ("rode", "qmix", "vdn")
ABLATIONS = ("none", "full_spaces", "random_spaces", "no_repr", "full_no_repr", "fc_selector")
ROLE_RETURNS = ("paper", "smdp")


class OutlierRule(StrEnum):
    """What becomes of the k-means clusters (rode/role_action_spaces.py says each in full)."""

    AUTHORS = "authors"  # the released code: big clusters can also move, small ones dropped
    PAPER = "paper"  # the paper's text: singletons join every other cluster
    GROW_K = "grow_k"  # the paper's, with singletons not counting toward k


OUTLIER_RULES = tuple(OutlierRule)
# The roles allocated with ``n_roles: 0``: the most the silhouette search may pick.
AUTO_MAX_ROLES = 8
# The released code's choices where the paper's text is silent or says otherwise (DESIGN.md,
# ../shared/reference/authors-code-facts.md). Skirmish maps start from them (their preset);
# ``--set outlier_rule=paper --set epsilon_reset_at_fit=false`` is the paper's text.
AUTHORS_PRESET: dict[str, Any] = {
    "outlier_rule": OutlierRule.AUTHORS.value,
    "epsilon_reset_at_fit": True,
    "epsilon_reanneal_steps": 70_000,
}
CHOICES = {
    "algo": ALGOS,
    "ablation": ABLATIONS,
    "role_return": ROLE_RETURNS,
    "outlier_rule": OUTLIER_RULES,
}
# Config keys passed to ``make_env``; only skirmish maps understand them.
ENV_OPTION_KEYS = ("obs_allies", "obs_enemies")


class ConfigError(ValueError):
    """A config key or value that cannot be used; the message names the key."""


@dataclass
class Config:
    map: str = "toy/rendezvous"
    algo: str = "rode"
    ablation: str = "none"
    seed: int = 0
    steps: int = 2_050_000
    num_envs: int = 8

    # Networks (paper appendix A).
    hidden_dim: int = 64
    action_repr_dim: int = 20
    mixer_embed_dim: int = 32
    hypernet_hidden_dim: int = 64
    agent_id_input: bool = True
    last_action_input: bool = True
    # Fixed-size observations of the nearest N allies / enemies (skirmish maps; paper 4.3's
    # transfer setup). 0 = SMAC's default layout, every unit in its own slot.
    obs_allies: int = 0
    obs_enemies: int = 0

    # RODE (paper section 2). n_roles = 0 picks k by silhouette.
    n_roles: int = 3
    outlier_rule: str = OutlierRule.PAPER.value
    role_interval: int = 5
    role_return: str = "paper"
    clustering_start_steps: int = 50_000
    refit_interval: int = 0
    forward_model_reward_weight: float = 10.0
    forward_model_lr: float = 5e-4

    # Optimisation.
    lr: float = 5e-4
    rms_alpha: float = 0.99
    rms_eps: float = 1e-5
    grad_clip: float = 10.0
    gamma: float = 0.99
    # TD(lambda) for the action TD (Eq. 6); 0 is the paper's 1-step target. The role TD stays
    # 1-step over its c-step blocks.
    td_lambda: float = 0.0
    target_update_interval: int = 200
    batch_size: int = 32
    buffer_size: int = 5000
    samples_per_insert: float = 32.0
    replay_float16: bool = True
    publish_interval: int = 4  # learner updates between weight broadcasts (distributed)
    # torch threads for the learner; 0 = all cores. One is the safe default: on a shared or
    # busy machine more threads oversubscribe the cores and can slow an update tenfold.
    learner_threads: int = 1

    # Exploration.
    epsilon_start: float = 1.0
    epsilon_finish: float = 0.05
    epsilon_anneal_steps: int = 50_000
    # The released code sets epsilon back to epsilon_start when the roles are first fitted
    # (t_e) and anneals it again, so the new roles and their selector values start exploring.
    epsilon_reset_at_fit: bool = False
    epsilon_reanneal_steps: int = 70_000

    # Evaluation, logging, checkpoints.
    eval_interval: int = 10_000
    eval_episodes: int = 32
    log_interval: int = 10_000
    checkpoint_interval: int = 200_000

    @property
    def uses_roles(self) -> bool:
        return self.algo == "rode"

    def epsilon_at(self, env_steps: int) -> float:
        """Linear anneal from epsilon_start to epsilon_finish, then constant (paper app. A);
        with ``epsilon_reset_at_fit`` the same again from t_e over the re-anneal length."""
        start, length = 0, self.epsilon_anneal_steps
        if (
            self.epsilon_reset_at_fit
            and self.uses_roles
            and env_steps >= self.clustering_start_steps
        ):
            start, length = self.clustering_start_steps, self.epsilon_reanneal_steps
        frac = min(1.0, (env_steps - start) / max(1, length))
        return self.epsilon_start + frac * (self.epsilon_finish - self.epsilon_start)

    @property
    def max_roles(self) -> int:
        """Role heads allocated up front; with ``n_roles: 0`` the silhouette search's k_max."""
        return self.n_roles or AUTO_MAX_ROLES

    def env_options(self) -> dict[str, int]:
        """Options for ``make_env`` that shape the observation; {} for SMAC's default layout."""
        return {k: getattr(self, k) for k in ENV_OPTION_KEYS if getattr(self, k)}

    def validate(self) -> Config:
        for key, choices in CHOICES.items():
            if getattr(self, key) not in choices:
                raise ConfigError(f"{key}={getattr(self, key)!r}: must be one of {choices}")
        positive = (
            "steps",
            "num_envs",
            "role_interval",
            "batch_size",
            "buffer_size",
            "epsilon_reanneal_steps",
        )
        for key in positive:
            if getattr(self, key) <= 0:
                raise ConfigError(f"{key}={getattr(self, key)}: must be positive")
        for key in ENV_OPTION_KEYS:
            if getattr(self, key) < 0:
                raise ConfigError(f"{key}={getattr(self, key)}: must be 0 (all units) or positive")
        if self.n_roles < 0 or (self.n_roles == 1 and self.uses_roles):
            raise ConfigError(f"n_roles={self.n_roles}: must be 0 (auto) or at least 2")
        if not 0 <= self.td_lambda <= 1:
            raise ConfigError(f"td_lambda={self.td_lambda}: must be in [0, 1]")
        if self.batch_size > self.buffer_size:
            raise ConfigError("batch_size must not exceed buffer_size")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_FIELDS = {f.name: f for f in fields(Config)}


def _coerce(key: str, value: Any) -> Any:
    """Turn a value from a file or the command line into the field's type."""
    if key not in _FIELDS:
        raise ConfigError(f"unknown config key {key!r}")
    kind = _FIELDS[key].type
    if isinstance(value, str) and kind != "str":
        text = value.strip().lower()
        if kind == "bool":
            if text not in ("true", "false", "1", "0", "yes", "no"):
                raise ConfigError(f"{key}={value!r}: expected a boolean")
            return text in ("true", "1", "yes")
        try:
            return int(text.replace("_", "")) if kind == "int" else float(text)
        except ValueError:
            raise ConfigError(f"{key}={value!r}: expected {kind}") from None
    ok = {
        "bool": isinstance(value, bool),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": isinstance(value, int | float) and not isinstance(value, bool),
        "str": isinstance(value, str),
    }[kind]
    if not ok:
        raise ConfigError(f"{key}={value!r}: expected {kind}")
    return float(value) if kind == "float" else value


def apply(config: Config, overrides: dict[str, Any]) -> Config:
    return dataclasses.replace(config, **{k: _coerce(k, v) for k, v in overrides.items()})


def parse_sets(items: list[str]) -> dict[str, str]:
    """``["lr=1e-3", "n_roles=5"]`` to a dict; the values stay strings until ``apply``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key=value")
        out[key.strip()] = value
    return out


def read_file(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"config file {path}: {exc.strerror}") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        detail = " ".join(str(exc).split())  # YAML errors span lines; the CLI prints one
        raise ConfigError(f"config file {path}: not valid YAML/JSON ({detail})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping of key: value")
    return data


def build_config(
    map_name: str,
    map_preset: dict[str, Any],
    file: str | Path | None = None,
    sets: dict[str, Any] | None = None,
) -> Config:
    """Layer defaults, the map preset, the file and the overrides; validate the result."""
    config = apply(Config(map=map_name), map_preset)
    if file is not None:
        config = apply(config, read_file(file))
    return apply(config, sets or {}).validate()
