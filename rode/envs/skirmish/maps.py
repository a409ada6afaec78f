"""The skirmish map table: SMAC's unit lists, episode limits, difficulty classes and layouts.

Spawn centres, attack points and terrain follow SMAClite's records of SMAC's maps; maps it does
not cover (3m, 8m, 5m_vs_6m, 1c3s5z, 6h_vs_8z, the corridor transfer maps) reuse the layout of
their closest relative. Units of a group stand on a grid around the group centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from rode.envs.skirmish.terrain import walkable_grid
from rode.envs.skirmish.units import UNITS, UnitType

N_MOVE_ACTIONS = 6  # no-op, stop, north, south, east, west
SIGHT_RANGE = 9.0
SHOOT_RANGE = 6.0
MOVE_AMOUNT = 2.0


@dataclass(frozen=True)
class Group:
    """Units that spawn together around (x, y); ``cols`` fixes the grid width."""

    x: float
    y: float
    units: tuple[tuple[str, int], ...]
    cols: int | None = None


@dataclass(frozen=True)
class MapDef:
    """One map. Sizes are SMAC's with default settings (no last action in obs)."""

    name: str
    allies: tuple[Group, ...]
    enemies: tuple[Group, ...]
    episode_limit: int
    difficulty: str  # "easy" | "hard" | "super_hard"
    terrain: str = "simple"
    attack_point: tuple[float, float] | None = None  # defaults to the first ally group centre
    typed: bool = False  # SMAC's unit_type_bits > 0 (one-hot over the map's unit types)
    notes: str = field(default="", compare=False)

    # -- unit lists --------------------------------------------------------------------------
    @cached_property
    def _layout(self) -> tuple[list[str], np.ndarray, list[str], np.ndarray]:
        grid = walkable_grid(self.terrain)
        a_types, a_pos = _place(self.allies, grid, self.name)
        e_types, e_pos = _place(self.enemies, grid, self.name)
        return a_types, a_pos, e_types, e_pos

    @property
    def ally_types(self) -> list[str]:
        """Ally unit types in agent-id order (sorted by type, then x, then y)."""
        return self._layout[0]

    @property
    def enemy_types(self) -> list[str]:
        """Enemy unit types in enemy-id order (sorted like allies, so ids never move)."""
        return self._layout[2]

    @property
    def ally_spawn(self) -> np.ndarray:
        return self._layout[1]

    @property
    def enemy_spawn(self) -> np.ndarray:
        return self._layout[3]

    @property
    def target_point(self) -> tuple[float, float]:
        """Where the enemy attack-moves to: the allies' spawn."""
        if self.attack_point is not None:
            return self.attack_point
        return (self.allies[0].x, self.allies[0].y)

    # -- sizes -------------------------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return len(self.ally_types)

    @property
    def n_enemies(self) -> int:
        return len(self.enemy_types)

    @property
    def n_actions(self) -> int:
        return N_MOVE_ACTIONS + self.n_enemies

    @cached_property
    def type_names(self) -> tuple[str, ...]:
        """Unit types of the one-hot (empty when SMAC uses no type bits on this map)."""
        if not self.typed:
            return ()
        return tuple(sorted(set(self.ally_types) | set(self.enemy_types)))

    @property
    def type_bits(self) -> int:
        return len(self.type_names)

    @property
    def ally_shields(self) -> bool:
        return any(UNITS[t].shield > 0 for t in self.ally_types)

    @property
    def enemy_shields(self) -> bool:
        return any(UNITS[t].shield > 0 for t in self.enemy_types)

    def ally_feat_size(self, last_action: bool = False) -> int:
        """Per-ally block in obs: visible, dist, dx, dy, hp, [shield], type[, last action]."""
        size = 5 + int(self.ally_shields) + self.type_bits
        return size + (self.n_actions if last_action else 0)

    def enemy_feat_size(self) -> int:
        """Per-enemy block in obs: attackable, dist, dx, dy, hp, [shield], type."""
        return 5 + int(self.enemy_shields) + self.type_bits

    def own_feat_size(self) -> int:
        return 1 + int(self.ally_shields) + self.type_bits

    @property
    def obs_dim(self) -> int:
        return (
            4
            + self.n_enemies * self.enemy_feat_size()
            + (self.n_agents - 1) * self.ally_feat_size()
            + self.own_feat_size()
        )

    @property
    def state_dim(self) -> int:
        ally = 4 + int(self.ally_shields) + self.type_bits
        enemy = 3 + int(self.enemy_shields) + self.type_bits
        return self.n_agents * ally + self.n_enemies * enemy + self.n_agents * self.n_actions

    @property
    def enemy_kinds(self) -> int:
        return len(set(self.enemy_types))

    @property
    def unit_types(self) -> list[UnitType]:
        return [UNITS[t] for t in self.ally_types + self.enemy_types]


def _place(groups: tuple[Group, ...], grid: np.ndarray, name: str) -> tuple[list[str], np.ndarray]:
    """Grid formations around each group centre, then SMAC's id order (type, x, y)."""
    types: list[str] = []
    pos: list[tuple[float, float]] = []
    for g in groups:
        names = [t for t, n in sorted(g.units) for _ in range(n)]
        spacing = 2 * max(UNITS[t].radius for t in names) + 0.15
        cols = g.cols or math.ceil(math.sqrt(len(names)))
        rows = math.ceil(len(names) / cols)
        for k, t in enumerate(names):
            r, c = divmod(k, cols)
            x = g.x + (c - (cols - 1) / 2) * spacing
            y = g.y + ((rows - 1) / 2 - r) * spacing
            if not grid[int(y), int(x)]:
                raise ValueError(f"map {name}: spawn ({x:.2f}, {y:.2f}) is not walkable")
            types.append(t)
            pos.append((x, y))
    order = sorted(range(len(types)), key=lambda i: (types[i], pos[i][0], pos[i][1]))
    return [types[i] for i in order], np.array([pos[i] for i in order], dtype=np.float32)


def _line(x: float, y: float, *units: tuple[str, int], cols: int | None = None) -> Group:
    return Group(x, y, tuple(units), cols)


_W, _E = (9.0, 16.0), (23.0, 16.0)  # SMAClite's standard west / east spawn centres


def _duel(
    name: str,
    allies: tuple[tuple[str, int], ...],
    enemies: tuple[tuple[str, int], ...],
    limit: int,
    difficulty: str,
    typed: bool = False,
    terrain: str = "simple",
) -> MapDef:
    return MapDef(
        name,
        (_line(*_W, *allies),),
        (_line(*_E, *enemies),),
        limit,
        difficulty,
        terrain=terrain,
        typed=typed,
    )


def _corridor(name: str, zealots: int, zerglings: int) -> MapDef:
    cols = 3 if zealots <= 6 else 4
    return MapDef(
        name,
        (_line(19.0, 19.0, ("zealot", zealots), cols=cols),),
        (_line(25.5, 26.5, ("zergling", zerglings), cols=8 if zerglings <= 24 else 12),),
        400,
        "super_hard",
        terrain="corridor",
        attack_point=(4.47, 4.33),
    )


_ALL: tuple[MapDef, ...] = (
    _duel("3m", (("marine", 3),), (("marine", 3),), 60, "easy"),
    _duel("8m", (("marine", 8),), (("marine", 8),), 120, "easy"),
    _duel(
        "2s3z",
        (("stalker", 2), ("zealot", 3)),
        (("stalker", 2), ("zealot", 3)),
        120,
        "easy",
        typed=True,
    ),
    _duel(
        "3s5z",
        (("stalker", 3), ("zealot", 5)),
        (("stalker", 3), ("zealot", 5)),
        150,
        "easy",
        typed=True,
    ),
    _duel(
        "1c3s5z",
        (("colossus", 1), ("stalker", 3), ("zealot", 5)),
        (("colossus", 1), ("stalker", 3), ("zealot", 5)),
        180,
        "easy",
        typed=True,
    ),
    _duel("10m_vs_11m", (("marine", 10),), (("marine", 11),), 150, "easy"),
    MapDef(
        "2s_vs_1sc",
        (_line(11.12, 10.34, ("stalker", 1)), _line(16.98, 10.37, ("stalker", 1))),
        (_line(13.92, 20.04, ("spine_crawler", 1)),),
        300,
        "easy",
        terrain="pentagon",
        attack_point=(14.0, 10.35),
    ),
    _duel("3s_vs_5z", (("stalker", 3),), (("zealot", 5),), 250, "hard", terrain="all_green"),
    _duel("5m_vs_6m", (("marine", 5),), (("marine", 6),), 70, "hard"),
    MapDef(
        "bane_vs_bane",
        (_line(16.0, 11.0, ("zergling", 20), cols=7), _line(16.0, 8.0, ("baneling", 4))),
        (_line(16.0, 24.0, ("baneling", 4)), _line(16.0, 21.0, ("zergling", 20), cols=7)),
        200,
        "hard",
        terrain="octagon",
        attack_point=(16.0, 8.0),
        typed=True,
    ),
    MapDef(
        "2c_vs_64zg",
        (_line(16.0, 16.0, ("colossus", 2)),),
        (_line(16.0, 9.0, ("zergling", 64), cols=16),),
        400,
        "hard",
        terrain="ravine",
    ),
    _duel(
        "MMM2",
        (("marauder", 2), ("marine", 7), ("medivac", 1)),
        (("marauder", 3), ("marine", 8), ("medivac", 1)),
        180,
        "super_hard",
        typed=True,
    ),
    _duel("27m_vs_30m", (("marine", 27),), (("marine", 30),), 180, "super_hard"),
    _duel(
        "3s5z_vs_3s6z",
        (("stalker", 3), ("zealot", 5)),
        (("stalker", 3), ("zealot", 6)),
        170,
        "super_hard",
        typed=True,
    ),
    _duel("6h_vs_8z", (("hydralisk", 6),), (("zealot", 8),), 150, "super_hard"),
    _corridor("corridor", 6, 24),
    _corridor("corridor_2x", 12, 48),
    _corridor("corridor_3x", 18, 72),
)

MAPS: dict[str, MapDef] = {m.name: m for m in _ALL}

# Maps on which the paper anneals epsilon over 500K steps instead of 50K.
_SLOW_ANNEAL = frozenset({"3s5z_vs_3s6z", "6h_vs_8z", "27m_vs_30m"})


def get_map(name: str) -> MapDef:
    """The map called ``name``; a ValueError listing the valid names otherwise."""
    try:
        return MAPS[name]
    except KeyError:
        raise ValueError(f"unknown map {name!r}; valid maps: {', '.join(MAPS)}") from None


def map_preset(map_name: str) -> dict[str, int]:
    """RODE's per-map settings: k = 2 vs a single enemy, 3 vs one enemy type, 5 vs several;
    epsilon anneals over 500K on the paper's slow maps, and so re-anneals after the fit."""
    m = get_map(map_name)
    if m.n_enemies == 1:
        k = 2
    elif m.enemy_kinds == 1:
        k = 3
    else:
        k = 5
    anneal = 500_000 if m.name in _SLOW_ANNEAL else 50_000
    preset = {"n_roles": k, "epsilon_anneal_steps": anneal}
    if m.name in _SLOW_ANNEAL:
        preset["epsilon_reanneal_steps"] = anneal
    return preset


def _plural(unit: str, n: int) -> str:
    if n == 1:
        return unit
    return "colossi" if unit == "colossus" else unit + "s"


def _describe(groups: list[str]) -> str:
    counts: dict[str, int] = {}
    for t in groups:
        counts[t] = counts.get(t, 0) + 1
    return " + ".join(f"{n} {_plural(t, n)}" for t, n in counts.items())


def map_table() -> list[dict[str, object]]:
    """One row per map for ``rode maps``."""
    return [
        {
            "name": m.name,
            "allies": _describe(m.ally_types),
            "enemies": _describe(m.enemy_types),
            "n_agents": m.n_agents,
            "n_actions": m.n_actions,
            "obs_dim": m.obs_dim,
            "state_dim": m.state_dim,
            "episode_limit": m.episode_limit,
            "class": m.difficulty,
        }
        for m in MAPS.values()
    ]
