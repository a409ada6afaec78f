"""What a sweep is: a base config, the keys it varies, and how Ray Tune runs the trials.

A spec is a YAML (or JSON) mapping; ``SweepSpec`` lists every key. ``base`` holds any
``rode train`` config keys (and ``map``); ``grid`` gives each key a list of values (every
combination runs), ``trials`` a list of trials' own values, each run at every grid combination
(for grids that are no product: a baseline beside its variants, a cell on one map only; a
trial entry that gives a grid key a list runs only at those of its values), and
``search`` a distribution (``{uniform: [a, b]}``, ``{loguniform: [a, b]}`` or
``{choice: [...]}``) sampled ``num_samples`` times per grid point. Every key of the spec and
every trial's config is checked here, before Ray starts, so a typo costs no trial.

With ``run_dirs`` (a local path, kept in git) each trial trains in its own run dir there,
``<run_dirs>/<run>`` (``run`` in a trial entry: a template of the trial's values, e.g.
``benchmark/benchmark-qmix-{map}-s{seed}``), and that dir, not Tune's state, is what carries
it across sessions and machines (``services.sweep.trial``): the same command continues it.

Nothing here imports Ray or torch: ``rode sweep --help`` and spec errors answer at once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import re
import types
from dataclasses import dataclass, field
from importlib.util import find_spec
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

from rode.config import Config, ConfigError, build_config, map_preset, read_file
from rode.envs.registry import UnknownEnvError
from services.commands.train import DEFAULT_MAP, DEFAULT_REGISTRY

TEST_WIN = "test_battle_won_mean"
POINT = "point"  # the Tune parameter holding a trial's grid and trials values
RUN_KEY = "run"  # in a trial entry: its run dir under run_dirs
SEARCH_KINDS = ("uniform", "loguniform", "choice")
CALLBACKS = {"mlflow": "mlflow", "wandb": "wandb"}  # spec name -> the package it needs


class SpecError(ValueError):
    """A sweep spec that cannot run; the message names the key."""


@dataclass(frozen=True)
class SchedulerSpec:
    """Early stopping: ASHA compares trials at ``grace_period`` env steps, then at that times
    ``reduction_factor``, ..., and stops those below the top 1/``reduction_factor``."""

    kind: str
    grace_period: int
    reduction_factor: float = 2.0


@dataclass(frozen=True)
class SweepSpec:
    name: str
    base: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    search: dict[str, dict[str, list[Any]]] = field(default_factory=dict)
    num_samples: int = 1
    steps: int | None = None  # the env-step budget of every trial (else base's, else default)
    metric: str = TEST_WIN
    mode: str = "max"
    scheduler: SchedulerSpec | None = None
    cpus_per_trial: float = 1.0
    max_concurrent: int | None = None  # None: as many as the cluster's CPUs hold
    time_budget_s: float | None = None
    storage: str = "runs/sweeps"  # a local path or a pyarrow.fs URI (s3://, gs://, ...)
    registry: str = DEFAULT_REGISTRY
    artifacts: str | None = None
    callbacks: list[str] = field(default_factory=list)
    max_failures: int = 0  # retries of a failed trial within one run (--resume retries too)
    trials: list[dict[str, Any]] = field(default_factory=list)  # each at every grid combination
    run_dirs: str | None = None  # trials live in run dirs here (see the module docstring)
    keep_resume: bool = False  # a finished trial keeps its run dir's resume/ (it is evaluated)

    @property
    def varied(self) -> list[str]:
        """The keys the trials differ in, in the spec's order."""
        entries = [k for entry in self.trials for k in entry if k != RUN_KEY]
        return list(dict.fromkeys([*self.grid, *entries, *self.search]))

    def points(self) -> list[dict[str, Any]]:
        """Every grid combination with every trial entry that runs there, the first grid key
        slowest: the trials Tune runs, in this order (a partial pass of a seed-major grid has
        seed 0). An entry's list for a grid key narrows it (``seed: [0]``: seed 0 only)."""
        combos = itertools.product(*self.grid.values())
        grid = [dict(zip(self.grid, combo, strict=True)) for combo in combos]
        return [
            {**combo, **entry, **combo}  # the grid keys first, at their values
            for combo in grid
            for entry in self.trials or [{}]
            if all(combo[k] in entry[k] for k in entry if k in combo)
        ]

    @property
    def sweep_dir(self) -> str:
        """Where Tune keeps this sweep: ``storage/name``."""
        return f"{self.storage.rstrip('/')}/{self.name}"

    def config(self, params: dict[str, Any], resumed: dict[str, Any] | None = None) -> Config:
        """A trial's config: the map's preset, ``base``, ``steps``, then the trial's values;
        on a ``resumed`` checkpoint's config instead of the preset, as ``rode train --resume``
        builds it (a default changed since then does not change a run half-way)."""
        values = {k: v for k, v in params.items() if k != RUN_KEY}
        sets = {**self.base, **({"steps": self.steps} if self.steps else {}), **values}
        resumed = resumed or {}
        map_name = str(sets.pop("map", resumed.get("map", DEFAULT_MAP)))
        preset = {**map_preset(map_name), **{k: v for k, v in resumed.items() if k != "map"}}
        return build_config(map_name, preset, sets=sets)

    def run_path(self, params: dict[str, Any]) -> str:
        """A trial's run dir under ``run_dirs``: its ``run`` template filled in, else its name."""
        template = params.get(RUN_KEY)
        return str(template).format(**params) if template else self.trial_name(params)

    def trial_name(self, params: dict[str, Any]) -> str:
        """The registry name of a trial: its run dir's name where its entry names one, else
        ``<sweep>-<map>-<algo>-s<seed>-<hash of its values>``."""
        if params.get(RUN_KEY):
            return Path(self.run_path(params)).name
        config = self.config(params)
        varied = {k: params[k] for k in self.varied if k in params}
        values = json.dumps(varied, sort_keys=True, default=str)
        digest = hashlib.sha1(values.encode()).hexdigest()[:6]
        env = re.sub(r"[^A-Za-z0-9._-]+", "-", config.map)  # toy/rendezvous, rllib:m:Env
        return f"{self.name}-{env}-{config.algo}-s{config.seed}-{digest}"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1) + "\n"


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", str(hint))


def _typed(value: Any, hint: Any, key: str) -> Any:
    """``value`` checked against a field's type hint (what these dataclasses use)."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _typed(value, inner, key)
    if dataclasses.is_dataclass(hint):
        return _from_dict(hint, value, key)
    if origin is dict:
        if not isinstance(value, dict):
            raise SpecError(f"{key}: expected a mapping, got {value!r}")
        return {str(k): _typed(v, args[1], f"{key}.{k}") for k, v in value.items()}
    if origin is list:
        if not isinstance(value, list):
            raise SpecError(f"{key}: expected a list, got {value!r}")
        return [_typed(v, args[0], f"{key}[{i}]") for i, v in enumerate(value)]
    if hint is Any:
        return value
    ok = isinstance(value, hint) and not (isinstance(value, bool) and hint is not bool)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not ok:
        raise SpecError(f"{key}={value!r}: expected {_type_name(hint)}")
    return value


def _from_dict(cls: Any, data: Any, where: str) -> Any:
    """An instance of dataclass ``cls`` from a mapping; unknown and missing keys are errors."""
    if not isinstance(data, dict):
        raise SpecError(f"{where}: expected a mapping of key: value, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise SpecError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(fields)})")
    hints = get_type_hints(cls)
    required = [
        n
        for n, f in fields.items()
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    missing = [n for n in required if n not in data]
    if missing:
        raise SpecError(f"{where}: missing key {missing[0]!r}")
    prefix = "" if where == "spec" else f"{where}."
    return cls(**{k: _typed(v, hints[k], f"{prefix}{k}") for k, v in data.items()})


def _bounds(key: str, kind: str, args: list[Any]) -> list[float]:
    """The two numbers of a uniform or loguniform range (YAML reads ``1e-4`` as text)."""
    try:
        low, high = (float(a) for a in args)
    except (TypeError, ValueError):
        raise SpecError(f"search.{key}: {kind} takes [low, high], got {args!r}") from None
    if not low < high or (kind == "loguniform" and low <= 0):
        raise SpecError(f"search.{key}: {kind} [{low}, {high}] is not a valid range")
    return [low, high]


def _search(key: str, space: dict[str, list[Any]]) -> dict[str, list[Any]]:
    if len(space) != 1 or (kind := next(iter(space))) not in SEARCH_KINDS:
        raise SpecError(f"search.{key}: expected one of {', '.join(SEARCH_KINDS)}, got {space!r}")
    args = space[kind]
    if kind == "choice":
        if not args:
            raise SpecError(f"search.{key}: choice of nothing")
        return {kind: args}
    return {kind: _bounds(key, kind, args)}


def _search_values(space: dict[str, list[Any]]) -> list[Any]:
    """Values that stand for a search space when trial configs are checked: its ends."""
    return list(next(iter(space.values())))


def _check_positive(spec: SweepSpec) -> None:
    for key in ("num_samples", "cpus_per_trial", "max_concurrent", "time_budget_s"):
        value = getattr(spec, key)
        if value is not None and value <= 0:
            raise SpecError(f"{key}={value}: must be positive")
    if spec.max_failures < 0:
        raise SpecError(f"max_failures={spec.max_failures}: must be 0 or more")


def _check_options(spec: SweepSpec) -> None:
    if spec.mode not in ("max", "min"):
        raise SpecError(f"mode={spec.mode!r}: must be max or min")
    _check_positive(spec)
    for key, values in spec.grid.items():
        if not values:
            raise SpecError(f"grid.{key}: no values")
        if key in spec.search:
            raise SpecError(f"{key}: both in grid and in search")
    for i, entry in enumerate(spec.trials):
        if twice := [k for k in entry if k in spec.search]:
            raise SpecError(f"trials[{i}].{twice[0]}: also in search")
        for key in (k for k in entry if k in spec.grid):
            values = entry[key]
            if not isinstance(values, list) or not values:
                raise SpecError(f"trials[{i}].{key}: in grid too, so a list of its values")
            if outside := [v for v in values if v not in spec.grid[key]]:
                raise SpecError(f"trials[{i}].{key}: {outside[0]!r} is not in grid.{key}")
        if RUN_KEY in entry and spec.run_dirs is None:
            raise SpecError(f"trials[{i}].{RUN_KEY}: names a run dir, so the spec needs run_dirs")
    if spec.run_dirs is not None:
        if "://" in f"{spec.run_dirs} {spec.storage}":
            raise SpecError("run_dirs: the run dirs and storage must be local paths")
        if spec.search or spec.num_samples != 1:
            raise SpecError("run_dirs: a run dir per trial needs trials known up front (no search)")
    if spec.scheduler is not None:
        s = spec.scheduler
        if s.kind != "asha":
            raise SpecError(f"scheduler.kind={s.kind!r}: only asha is supported")
        if s.grace_period <= 0 or s.reduction_factor <= 1:
            raise SpecError("scheduler: grace_period must be positive, reduction_factor > 1")
    for name in spec.callbacks:
        if name not in CALLBACKS:
            raise SpecError(f"callbacks: unknown {name!r} (known: {', '.join(CALLBACKS)})")
        if find_spec(CALLBACKS[name]) is None:
            raise SpecError(f"callbacks: {name} is not installed (pip install {CALLBACKS[name]})")


def trial_points(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every point (grid combination and trial entry), each with every representative value
    of each search key (the others at their first): the configs that must build before a
    trial starts."""
    first = {k: _search_values(v)[0] for k, v in spec.search.items()}
    points = []
    for combo in spec.points():
        points.append({**combo, **first})
        for key, space in spec.search.items():
            points.extend({**combo, **first, key: value} for value in _search_values(space)[1:])
    return points


def absolute(where: str, file_url: bool = False) -> str:
    """A local path (or ``file://`` URL) made absolute, so a resumed sweep finds the same
    place from any directory; URIs of other schemes stay as they are."""
    if file_url and where.startswith("file://"):
        return f"file://{Path(where[len('file://') :]).resolve()}"
    return where if "://" in where else str(Path(where).resolve())


def parse_spec(data: Any, default_name: str | None = None) -> SweepSpec:
    """A checked spec from a mapping: SpecError names the first bad key or trial config."""
    if isinstance(data, dict) and "name" not in data and default_name:
        data = {**data, "name": default_name}
    spec: SweepSpec = _from_dict(SweepSpec, data, "spec")
    from services.registry import RegistryError, validate_name  # loads torch: not at import

    try:
        validate_name(spec.name, "sweep name")
    except RegistryError as exc:
        raise SpecError(str(exc)) from None
    spec = dataclasses.replace(
        spec,
        search={k: _search(k, v) for k, v in spec.search.items()},
        storage=absolute(spec.storage),
        registry=absolute(spec.registry, file_url=True),
        artifacts=spec.artifacts and absolute(spec.artifacts),
        run_dirs=spec.run_dirs and absolute(spec.run_dirs),
    )
    _check_options(spec)
    budget, run_paths = [], set()
    for point in trial_points(spec):
        if RUN_KEY in point:
            try:
                spec.run_path(point)
            except (KeyError, IndexError, ValueError) as exc:  # a value the trial has not
                raise SpecError(f"trial {point}: run {point[RUN_KEY]!r}: no {exc}") from None
        try:
            budget.append(spec.config(point).steps)
            run_paths.add(spec.run_path(point))
            validate_name(spec.trial_name(point), "trial name")
        except (ConfigError, UnknownEnvError, RegistryError) as exc:
            raise SpecError(f"trial {point}: {exc}" if point else str(exc)) from None
    if spec.run_dirs is not None and len(run_paths) < len(spec.points()):
        raise SpecError("trials: two trials would share a run dir (let run name their values)")
    if spec.scheduler is not None and spec.scheduler.grace_period >= max(budget):
        raise SpecError(
            f"scheduler.grace_period={spec.scheduler.grace_period}: must be below the step "
            f"budget ({max(budget)})"
        )
    return spec


def load_spec(path: str | Path, overrides: dict[str, Any] | None = None) -> SweepSpec:
    """A spec file (YAML or JSON) with ``overrides`` of its keys (the command line's); its
    name defaults to the file's stem."""
    try:
        data = read_file(path)
    except ConfigError as exc:
        raise SpecError(str(exc).replace("config file", "sweep spec", 1)) from None
    if isinstance(data, dict) and overrides:
        data = {**data, **overrides}
    return parse_spec(data, Path(path).stem)
