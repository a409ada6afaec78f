"""The training configuration: typed dataclasses, the only place defaults are defined.

``AlgoConfig`` is what the algorithm reads (networks, RODE's roles, optimisation, exploration,
replay); ``Config`` adds the run (map, seed, length, env batch, intervals, machine knobs). The
keys stay flat for users: ``--set lr=1e-3``, config files and run.json's ``config`` name fields
of either the same way.

Precedence, lowest first: these defaults, the map's preset (the paper's k and epsilon anneal),
a config file (YAML or JSON, flat keys), then ``--set key=value`` and explicit CLI flags.
Unknown keys and values of the wrong type are errors that name the key. Choices are StrEnums,
decoded once when a config is built, so files, the CLI and run.json keep their strings.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, Self, TypeVar, get_type_hints

import yaml

from rode.envs import registry
from rode.envs.opponents import check_opponent
from rode.envs.skirmish import OBS_OPTIONS


class Algo(StrEnum):
    RODE = "rode"
    QMIX = "qmix"
    VDN = "vdn"
    QPLEX = "qplex"
    ROMA = "roma"
    HSD = "hsd"


class Mixer(StrEnum):
    """How Q_tot is made from the agents' values (rode/mixer.py, rode/qplex.py)."""

    QMIX = "qmix"  # monotonic hypernetwork mixing
    QPLEX = "qplex"  # duplex dueling: sum V + sum lambda A, the full IGM class
    VDN = "vdn"  # the plain sum


# Each baseline's own mixer; RODE's two mixers are the ``mixer`` key.
ALGO_MIXERS: dict[Algo, Mixer] = {
    Algo.QMIX: Mixer.QMIX,
    Algo.VDN: Mixer.VDN,
    Algo.QPLEX: Mixer.QPLEX,
    Algo.ROMA: Mixer.QMIX,
    Algo.HSD: Mixer.QMIX,  # the high level's; the low level learns independently
}


class DecoderFeatures(StrEnum):
    """What HSD's skill decoder reads of each step (rode/hsd.py says why)."""

    STATE_BLOCK = "state_block"  # the agent's own block of the state (EnvSpec.agent_state_dim)
    OBS = "obs"  # the agent's whole observation


class Ablation(StrEnum):
    """The paper's ablations (section 4.2, appendix D); ``ABLATION_FLAGS`` says what each does."""

    NONE = "none"
    FULL_SPACES = "full_spaces"
    RANDOM_SPACES = "random_spaces"
    NO_REPR = "no_repr"
    FULL_NO_REPR = "full_no_repr"
    FC_SELECTOR = "fc_selector"


class RoleReturn(StrEnum):
    """The reward of a c-step role block in the role TD."""

    PAPER = "paper"  # the plain sum, discounted by gamma once per block (Eq. 5 as written)
    SMDP = "smdp"  # discounted within the block, gamma**c across it


class OutlierRule(StrEnum):
    """What becomes of the k-means clusters (rode/role_action_spaces.py says each in full)."""

    AUTHORS = "authors"  # the released code: big clusters can also move, small ones dropped
    PAPER = "paper"  # the paper's text: singletons join every other cluster
    GROW_K = "grow_k"  # the paper's, with singletons not counting toward k


class RoleSpaces(StrEnum):
    """Where the role action spaces come from at t_e."""

    LEARNED = "learned"  # k-means on the action representations
    FULL = "full"  # every role keeps every action
    RANDOM = "random"  # random spaces of the learned spaces' sizes


@dataclass(frozen=True)
class AblationFlags:
    """An ablation as the parts of RODE it keeps or replaces."""

    role_spaces: RoleSpaces
    action_repr: bool  # role selector and policies score by z_rho / z_a; else plain Q-heads
    fc_selector: bool  # RODE-FC: the role encoder sees only the current input, no GRU


ABLATION_FLAGS: dict[Ablation, AblationFlags] = {
    Ablation.NONE: AblationFlags(RoleSpaces.LEARNED, action_repr=True, fc_selector=False),
    Ablation.FULL_SPACES: AblationFlags(RoleSpaces.FULL, action_repr=True, fc_selector=False),
    Ablation.RANDOM_SPACES: AblationFlags(RoleSpaces.RANDOM, action_repr=True, fc_selector=False),
    Ablation.NO_REPR: AblationFlags(RoleSpaces.LEARNED, action_repr=False, fc_selector=False),
    Ablation.FULL_NO_REPR: AblationFlags(RoleSpaces.FULL, action_repr=False, fc_selector=False),
    Ablation.FC_SELECTOR: AblationFlags(RoleSpaces.LEARNED, action_repr=True, fc_selector=True),
}
# The roles allocated with ``n_roles: 0``: the most the silhouette search may pick.
AUTO_MAX_ROLES = 8
# The released code's choices where the paper's text is silent or says otherwise (the README's
# design choices; benchmarks/results/REPORT.md). Skirmish maps start from them (their preset);
# ``--set outlier_rule=paper --set epsilon_reset_at_fit=false`` is the paper's text.
AUTHORS_PRESET: dict[str, Any] = {
    "outlier_rule": OutlierRule.AUTHORS,
    "epsilon_reset_at_fit": True,
    "epsilon_reanneal_steps": 70_000,
}

# How an algorithm's official SMAC runs feed its learner, where that is not RODE's and QMIX's
# one 32-episode batch per episode with the target copied every 200 updates (pymarl counts the
# target's interval in episodes). QPLEX (baselines.md 1.5-1.6): the README's online command's
# num_circle=2, two batches per episode, the target every 100 episodes (200 updates).
QPLEX_PRESET: dict[str, Any] = {"samples_per_insert": 64.0}
# ROMA (baselines.md 2.5): 8 envs in lockstep and one update per 8 episodes (32 sampled per 8
# inserted), the target copied every 200 episodes (25 updates).
ROMA_PRESET: dict[str, Any] = {
    "lockstep_envs": True,
    "num_envs": 8,
    "samples_per_insert": 4.0,
    "target_update_interval": 25,
}
# The official config's role variance floor and entropy weight are its MMM2 values; its README:
# "To test other maps, add parameters h_loss_weight=5e-2 var_floor=1e-4".
ROMA_OFF_MMM2: dict[str, Any] = {"roma_h_loss_weight": 0.05, "roma_var_floor": 1e-4}
# HSD (baselines.md 3.5): the official config.json picks skills every steps_per_assign = 10
# steps, so its decoder reads 4 differenced frames of a segment (2 at RODE's c = 5).
HSD_PRESET: dict[str, Any] = {"role_interval": 10}

Choice = TypeVar("Choice", bound=StrEnum)


class ConfigError(ValueError):
    """A config key or value that cannot be used; the message names the key."""


def decode_choice(kind: type[Choice], key: str, value: str) -> Choice:
    """A choice from its string (a file, the CLI, a request); the error lists the valid ones."""
    try:
        return kind(value)
    except ValueError:
        raise ConfigError(f"{key}={value!r}: must be one of {', '.join(kind)}") from None


def _check_positive(config: AlgoConfig, keys: tuple[str, ...]) -> None:
    for key in keys:
        if getattr(config, key) <= 0:
            raise ConfigError(f"{key}={getattr(config, key)}: must be positive")


@dataclass
class AlgoConfig:
    algo: Algo = Algo.RODE
    ablation: Ablation = Ablation.NONE

    # Networks (paper appendix A).
    hidden_dim: int = 64
    action_repr_dim: int = 20
    mixer_embed_dim: int = 32
    hypernet_hidden_dim: int = 64
    # RODE's action-level and role-level mixers; a baseline mixes as its algo says
    # (ALGO_MIXERS), so only RODE reads this.
    mixer: Mixer = Mixer.QMIX
    # QPLEX's mixer (baselines.md 1.5, the official SMAC config): attention heads of the
    # transform, kernels of the lambda network, the weight of the attention-logit regulariser,
    # the official code's stop-gradient on A' (false: the paper's Eq. 11 with gradients
    # through every term), a learnt weight a head (the config's weighted_head: off there,
    # its comment suggesting it on for MMM2 and 3s5z_vs_3s6z), and keys that read each
    # agent's chosen value beside its state block (nonlinear: off there, on for MMM2).
    qplex_heads: int = 4
    qplex_kernels: int = 4
    qplex_attention_reg: float = 0.001
    qplex_stop_gradient: bool = True
    qplex_weighted_head: bool = False
    qplex_nonlinear: bool = False
    # ROMA (baselines.md 2.5, the official SMAC config; rode/roma.py): the role's size and the
    # hidden size of its small networks, the variance floor, the weights of the entropy and KL
    # halves of the identifiability term and of the specialisation term, whose weight steps on
    # after roma_dis_time env steps (roma_dis_sigmoid: the official ramp centred at 10M
    # instead), and the hidden layers of its QMIX's hypernetworks (the official mixer has 1).
    # The paper's text where the code departs from it: roma_role_from_obs (the role from o_t,
    # not the agent's whole input) and roma_ce_softplus=false (no softplus on that term).
    roma_latent_dim: int = 3
    roma_hidden_dim: int = 16
    roma_var_floor: float = 0.002
    roma_h_loss_weight: float = 0.0001
    roma_kl_loss_weight: float = 0.0001
    roma_dis_loss_weight: float = 0.001
    roma_soft_constraint_weight: float = 1.0
    roma_dis_time: int = 0
    roma_dis_sigmoid: bool = False
    roma_hypernet_layers: int = 1
    roma_role_from_obs: bool = False
    roma_ce_softplus: bool = True
    # HSD (baselines.md 3.5; rode/hsd.py): skills chosen every role_interval steps (10 in
    # HSD_PRESET) by a QMIX over skills, the decoder's input (its features, every
    # hsd_traj_skip-th frame of a segment, their differences) and LSTM size, and the low
    # level's reward alpha r + (1 - alpha) q(z | segment): alpha is 1 until
    # hsd_intrinsic_start env steps, then falls linearly to hsd_alpha_min over
    # hsd_alpha_anneal_steps.
    hsd_skills: int = 8
    hsd_decoder_features: DecoderFeatures = DecoderFeatures.STATE_BLOCK
    hsd_traj_skip: int = 2
    hsd_state_difference: bool = True
    hsd_decoder_hidden: int = 128
    hsd_intrinsic_start: int = 50_000
    hsd_alpha_anneal_steps: int = 200_000
    hsd_alpha_min: float = 0.6
    agent_id_input: bool = True
    last_action_input: bool = True

    # RODE (paper section 2). n_roles = 0 picks k by silhouette.
    n_roles: int = 3
    outlier_rule: OutlierRule = OutlierRule.PAPER
    role_interval: int = 5
    role_return: RoleReturn = RoleReturn.PAPER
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

    # Exploration.
    epsilon_start: float = 1.0
    epsilon_finish: float = 0.05
    epsilon_anneal_steps: int = 50_000
    # The released code sets epsilon back to epsilon_start when the roles are first fitted
    # (t_e) and anneals it again, so the new roles and their selector values start exploring.
    epsilon_reset_at_fit: bool = False
    epsilon_reanneal_steps: int = 70_000

    def __post_init__(self) -> None:
        """Choices given as strings (``Config(algo="qmix")``, a preset) become their enums here,
        so every reader can rely on the enum whichever way the config was built."""
        for key, kind in _CHOICES.items():
            setattr(self, key, decode_choice(kind, key, getattr(self, key)))

    @property
    def uses_roles(self) -> bool:
        return self.algo == Algo.RODE

    @property
    def has_high_level(self) -> bool:
        """A second level picks a choice every ``role_interval`` steps: RODE's roles, HSD's
        skills (same encoder, selector, mixer and role TD)."""
        return self.algo in (Algo.RODE, Algo.HSD)

    @property
    def mixing(self) -> Mixer:
        """The mixer Q_tot comes from: the baseline's own, or RODE's ``mixer``."""
        return ALGO_MIXERS.get(self.algo, self.mixer)

    @property
    def hypernet_layers(self) -> int:
        """Hidden layers of the QMIX mixer's hypernetworks: ROMA's own, else RODE's 2."""
        return self.roma_hypernet_layers if self.algo == Algo.ROMA else 2

    @property
    def ablation_flags(self) -> AblationFlags:
        return ABLATION_FLAGS[self.ablation]

    @property
    def uses_action_repr(self) -> bool:
        """Roles and actions scored through action representations (QMIX/VDN have none)."""
        return self.uses_roles and self.ablation_flags.action_repr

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
        """Role heads allocated up front; with ``n_roles: 0`` the silhouette search's k_max;
        HSD's skills."""
        if self.algo == Algo.HSD:
            return self.hsd_skills
        return self.n_roles or AUTO_MAX_ROLES

    @property
    def role_heads(self) -> int:
        """Role (HSD: skill) heads the networks hold: one where there is no second level."""
        return self.max_roles if self.has_high_level else 1

    def validate(self) -> Self:
        _check_positive(
            self,
            (
                "role_interval",
                "batch_size",
                "buffer_size",
                "epsilon_reanneal_steps",
                "target_update_interval",
            ),
        )
        if self.mixer != Mixer.QMIX and not self.uses_roles:
            raise ConfigError(f"mixer={self.mixer}: only algo=rode takes a mixer; use --algo")
        _check_positive(self, ("qplex_heads", "qplex_kernels"))
        roma_sizes = ("roma_latent_dim", "roma_hidden_dim", "roma_var_floor", "roma_kl_loss_weight")
        _check_positive(self, roma_sizes)
        if self.roma_hypernet_layers not in (1, 2):
            raise ConfigError(f"roma_hypernet_layers={self.roma_hypernet_layers}: must be 1 or 2")
        self._validate_hsd()
        if self.n_roles < 0 or (self.n_roles == 1 and self.uses_roles):
            raise ConfigError(f"n_roles={self.n_roles}: must be 0 (auto) or at least 2")
        if not 0 <= self.td_lambda <= 1:
            raise ConfigError(f"td_lambda={self.td_lambda}: must be in [0, 1]")
        if self.batch_size > self.buffer_size:
            raise ConfigError("batch_size must not exceed buffer_size")
        if self.epsilon_anneal_steps < 0:
            raise ConfigError(
                f"epsilon_anneal_steps={self.epsilon_anneal_steps}: must be 0 (at once) or positive"
            )
        for key in ("epsilon_start", "epsilon_finish"):
            if not 0 <= getattr(self, key) <= 1:
                raise ConfigError(f"{key}={getattr(self, key)}: must be in [0, 1]")
        return self

    def _validate_hsd(self) -> None:
        _check_positive(self, ("hsd_traj_skip", "hsd_decoder_hidden"))
        if self.hsd_skills < 2:
            raise ConfigError(f"hsd_skills={self.hsd_skills}: must be at least 2")
        if not 0 <= self.hsd_alpha_min <= 1:
            raise ConfigError(f"hsd_alpha_min={self.hsd_alpha_min}: must be in [0, 1]")
        if self.algo != Algo.HSD:
            return
        frames = -(-self.role_interval // self.hsd_traj_skip)
        if frames < 1 + self.hsd_state_difference:
            raise ConfigError(
                f"role_interval={self.role_interval}, hsd_traj_skip={self.hsd_traj_skip}: a"
                " skill segment must keep two frames for hsd_state_difference"
            )
        if self.td_lambda != 0:
            raise ConfigError("td_lambda: HSD's independent low level takes the 1-step target")

    def to_dict(self) -> dict[str, Any]:
        """Plain values (choices as their strings), as run.json and checkpoints store them."""
        return {
            k: v.value if isinstance(v, StrEnum) else v for k, v in dataclasses.asdict(self).items()
        }


@dataclass
class Config(AlgoConfig):
    map: str = "toy/rendezvous"
    seed: int = 0
    steps: int = 2_050_000
    num_envs: int = 8
    # Start every env's episodes together and let an env whose episode ended wait on zero
    # inputs until all have ended (rode.actor): ROMA's official runner, whose batch norms see
    # the envs of one step. Otherwise each env starts its next episode at once.
    lockstep_envs: bool = False
    # Fixed-size observations of the nearest N allies / enemies (skirmish maps; paper 4.3's
    # transfer setup). 0 = SMAC's default layout, every unit in its own slot.
    obs_allies: int = 0
    obs_enemies: int = 0
    # Mixed or competitive PettingZoo envs: the agents we train (a regular expression matched
    # at the start of each agent's name, e.g. red_; "" = every agent) and what plays the rest:
    # random, noop (the env's idle action) or a checkpoint directory (rode.envs.opponents).
    team: str = ""
    opponent: str = "random"

    # How the machine runs it; the same algorithm either way.
    replay_float16: bool = True
    # Checkpoints also carry the replay (its episodes, counters and sampling RNG), the rate
    # limiter's counters and the actor's RNG, so a resumed run samples as the killed one would.
    save_replay: bool = False
    publish_interval: int = 4  # learner updates between weight broadcasts (distributed)
    # torch threads for the learner; 0 = all cores. One is the safe default: on a shared or
    # busy machine more threads oversubscribe the cores and can slow an update tenfold.
    learner_threads: int = 1
    # Python threads an update runs on. With 2 the second unrolls the target networks while
    # the first unrolls the online ones, and runs the role level's backward pass beside the
    # action level's (torch ops release the GIL; bitwise the same update), on a core that a
    # learner at samples-per-insert 32 leaves idle: 1.4-1.6x per update on 3m and at T150.
    # 1 runs them in turn: a learner with one core to itself (a sweep trial among others, a
    # data-parallel rank per core).
    learner_unroll_threads: int = 2
    # Learner processes that share each update (distributed only; rode.data_parallel): each
    # computes its share of the batch's episodes and the gradients are summed, so N ranks
    # compute the one-learner update. ROMA and HSD have losses that are not masked means
    # over episodes (batch norms, per-batch means) and keep one.
    learner_ranks: int = 1

    # Evaluation, logging, checkpoints.
    eval_interval: int = 10_000
    eval_episodes: int = 32
    log_interval: int = 10_000
    checkpoint_interval: int = 200_000

    def env_options(self) -> dict[str, Any]:
        """Options for ``make_env``: the observation layout of skirmish maps and, with a team,
        the team and its opponents of a PettingZoo env; {} where every default holds."""
        options: dict[str, Any] = {k: getattr(self, k) for k in OBS_OPTIONS if getattr(self, k)}
        if self.team:
            options |= {k: getattr(self, k) for k in registry.TEAM_OPTIONS}
        return options

    def validate(self) -> Self:
        super().validate()
        intervals = ("eval_interval", "log_interval", "checkpoint_interval")
        _check_positive(self, ("steps", "num_envs", "eval_episodes", "learner_ranks", *intervals))
        if self.learner_ranks > 1 and self.algo in (Algo.ROMA, Algo.HSD):
            raise ConfigError(
                f"learner_ranks={self.learner_ranks}: {self.algo} trains on one learner (its"
                " losses are not means over episodes)"
            )
        if self.learner_unroll_threads not in (1, 2):
            raise ConfigError(
                f"learner_unroll_threads={self.learner_unroll_threads}: must be 1 (in turn) or 2"
                " (a second thread for the target unroll and the role level)"
            )
        if self.learner_ranks > self.batch_size:
            raise ConfigError(
                f"learner_ranks={self.learner_ranks}: more ranks than episodes in a batch"
                f" (batch_size={self.batch_size})"
            )
        if self.seed < 0:
            raise ConfigError(f"seed={self.seed}: must be 0 or positive")
        for key in OBS_OPTIONS:
            if getattr(self, key) < 0:
                raise ConfigError(f"{key}={getattr(self, key)}: must be 0 (all units) or positive")
        try:
            check_opponent(self.opponent)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        return self


_TYPES: dict[str, Any] = get_type_hints(Config)
_CHOICES: dict[str, type[StrEnum]] = {
    key: kind
    for key, kind in get_type_hints(AlgoConfig).items()
    if isinstance(kind, type) and issubclass(kind, StrEnum)
}
# The values a file may give each field type: an int is a fine float, a bool never a number.
_SCALARS: dict[type, tuple[type, ...]] = {
    bool: (bool,),
    int: (int,),
    float: (int, float),
    str: (str,),
}


def _coerce(key: str, value: Any) -> Any:
    """Turn a value from a file or the command line into the field's type."""
    if key not in _TYPES:
        raise ConfigError(f"unknown config key {key!r}")
    kind = _TYPES[key]
    if issubclass(kind, StrEnum):
        return decode_choice(kind, key, value)
    if isinstance(value, str) and kind is not str:
        text = value.strip().lower()
        if kind is bool:
            if text not in ("true", "false", "1", "0", "yes", "no"):
                raise ConfigError(f"{key}={value!r}: expected a boolean")
            return text in ("true", "1", "yes")
        try:
            return int(text.replace("_", "")) if kind is int else float(text)
        except ValueError:
            raise ConfigError(f"{key}={value!r}: expected {kind.__name__}") from None
    ok = isinstance(value, _SCALARS[kind]) and (kind is bool or not isinstance(value, bool))
    if not ok:
        raise ConfigError(f"{key}={value!r}: expected {kind.__name__}")
    return float(value) if kind is float else value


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


def map_preset(name: str) -> dict[str, Any]:
    """Config overrides a map asks for: the env's own numbers (the paper's k and epsilon anneal
    per map) over, on skirmish (which names its action kinds), the released code's choices."""
    own = registry.env_preset(name)
    return {**AUTHORS_PRESET, **own} if registry.skirmish_map_name(name) else own


def algo_preset(algo: Algo, map_name: str) -> dict[str, Any]:
    """Config an algorithm's official code runs with where ours defaults otherwise ({} for
    RODE, QMIX and VDN)."""
    if algo == Algo.QPLEX:
        return QPLEX_PRESET
    if algo == Algo.HSD:
        return HSD_PRESET
    if algo != Algo.ROMA:
        return {}
    bare = registry.skirmish_map_name(map_name) or map_name
    return ROMA_PRESET if bare == "MMM2" else {**ROMA_PRESET, **ROMA_OFF_MMM2}


def keeps_algo_preset(algo: Algo, map_name: str, config: dict[str, Any]) -> bool:
    """Whether a run's stored config holds its algorithm's preset: one that does not is a
    first port (ours before the audits), whose curves and speeds are not the preset's."""
    return all(config.get(key) == value for key, value in algo_preset(algo, map_name).items())


def build_config(
    map_name: str,
    preset: dict[str, Any],
    file: str | Path | None = None,
    sets: dict[str, Any] | None = None,
) -> Config:
    """Layer defaults, the preset of the algorithm the layers choose, the map preset, the file
    and the overrides; validate the result."""
    layers = [preset, read_file(file) if file is not None else {}, sets or {}]
    chosen = Config(map=map_name)
    for layer in layers:
        chosen = apply(chosen, layer)
    config = apply(Config(map=map_name), algo_preset(chosen.algo, map_name))
    for layer in layers:
        config = apply(config, layer)
    return config.validate()
