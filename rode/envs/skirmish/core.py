"""Batched battle dynamics: B independent battles of one map, stepped together in numpy.

Every array is [B, N] (or [B, N, 2]) over all N units of a battle, allies first (agent ids),
then enemies (enemy ids). One ``step`` runs 8 sub-steps of 1/16 s; each sub-step resolves
attacks, splash, heals and regeneration, then moves units, pushes overlapping ground units
apart and keeps everyone on walkable cells. There is no Python loop over units or battles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rode.envs.skirmish.maps import MOVE_AMOUNT, MapDef
from rode.envs.skirmish.nav import nav_grid
from rode.envs.skirmish.terrain import MAP_SIZE, Walkability, walkable_grid
from rode.envs.skirmish.units import (
    ENERGY_REGEN_RATE,
    HP_PER_ENERGY,
    SHIELD_REGEN_DELAY,
    SHIELD_REGEN_RATE,
)

SUBSTEPS = 8
DT = 1.0 / 16.0
MAX_PUSH = 0.3  # map units per sub-step; with moves (<= 0.26) below one cell
SPAWN_JITTER = 0.3  # map units; breaks ties between episodes without moving formations

# Order kinds.
IDLE, MOVE, ATTACK, HEAL = 0, 1, 2, 3

# Unit vectors of the move actions 2..5 (north, south, east, west); y grows northward.
MOVE_DIRS = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])


@dataclass
class _Orders:
    """Per-step lookups derived from the orders (fixed during the 8 sub-steps)."""

    flat: np.ndarray  # [B*N] flat index (env, target)
    attack: np.ndarray  # [B, N] attack order on a unit it can hit
    heal: np.ndarray
    walking: np.ndarray
    reach: np.ndarray  # centre distance at which the order's weapon/heal reaches
    raw: np.ndarray  # damage per attack on the target (all hits, before armor/shields)
    hits: np.ndarray  # number of hits per attack
    t_hp_max: np.ndarray
    reload: np.ndarray  # cooldown after firing (weapon cooldown + noise)


class Battles:
    """State and dynamics of ``num_envs`` battles on ``map_def``."""

    def __init__(self, map_def: MapDef, num_envs: int, rng: np.random.Generator) -> None:
        self.map = map_def
        self.B = num_envs
        self.A = map_def.n_agents
        self.E = map_def.n_enemies
        self.N = self.A + self.E
        self.rng = rng
        self.grid = walkable_grid(map_def.terrain)
        self.walkable = Walkability(map_def.terrain)
        nav = nav_grid(map_def.terrain)
        self.nav = nav if nav.needed else None
        self._init_static()
        B, N = self.B, self.N
        self.pos = np.zeros((B, N, 2))
        self.hp = np.zeros((B, N))
        self.shield = np.zeros((B, N))
        self.cooldown = np.zeros((B, N))
        self.energy = np.zeros((B, N))
        self.quiet = np.zeros((B, N))  # seconds since last damage (shield regen)
        self.alive = np.zeros((B, N), dtype=bool)
        self.kind = np.zeros((B, N), dtype=np.int64)
        self.target = np.tile(np.arange(N), (B, 1))  # own index when there is no target
        self.goal = np.zeros((B, N, 2))
        self.t = np.zeros(B, dtype=np.int64)
        self._bi = np.arange(B)[:, None]
        self._ni = np.arange(N)[None, :]
        self.reset(np.arange(B))

    # -- static tables --------------------------------------------------------------------
    def _init_static(self) -> None:
        m = self.map
        types = m.unit_types
        A, N = self.A, self.N
        f = np.array
        self.team = f([0] * A + [1] * self.E)
        self.hp_max = f([u.hp for u in types], dtype=float)
        self.shield_max = f([u.shield for u in types], dtype=float)
        self.armor = f([u.armor for u in types], dtype=float)
        self.speed = f([u.speed for u in types], dtype=float)
        self.radius = f([u.radius for u in types], dtype=float)
        self.weapon_cd = f([u.cooldown for u in types], dtype=float)
        self.hits = f([u.hits for u in types], dtype=float)
        self.regen = f([u.hp_regen for u in types], dtype=float)
        self.scan = f([u.scan_range for u in types], dtype=float)
        self.heal_rate = f([u.heal_rate for u in types], dtype=float)
        self.energy_max = f([u.energy for u in types], dtype=float)
        self.start_energy = f([u.start_energy for u in types], dtype=float)
        self.is_medivac = self.heal_rate > 0
        self.is_air = f([u.is_air for u in types])
        self.is_bio = f(["bio" in u.attributes for u in types])
        self.is_kamikaze = f([u.splash == "kamikaze" for u in types])
        self.mobile = self.speed > 0
        self.collides = ~self.is_air
        opposite = self.team[:, None] != self.team[None, :]
        can = f([[a.can_target(b) for b in types] for a in types]) & opposite
        self.can_hit = can
        dmg = f([[a.damage_vs(b) for b in types] for a in types], dtype=float)
        self.damage = np.where(can & ~self.is_kamikaze[:, None], dmg, 0.0)
        self.splash_damage = np.where(can, dmg, 0.0)
        reach = f([u.attack_range for u in types])[:, None] + self.radius[:, None]
        self.reach = reach + self.radius[None, :]
        self.pair_i, self.pair_j = np.triu_indices(N, 1)
        self.pair_sep = (self.radius[:, None] + self.radius[None, :])[self.pair_i, self.pair_j]
        self.pair_sep2 = self.pair_sep**2
        self.line_idx = np.flatnonzero([u.splash == "line" for u in types])
        self.line_half_len = f([types[i].splash_radius for i in self.line_idx], dtype=float)
        self.line_half_width = f([types[i].splash_width / 2 for i in self.line_idx], dtype=float)
        self.bane_idx = np.flatnonzero(self.is_kamikaze)
        self.bane_radius = f([types[i].splash_radius for i in self.bane_idx], dtype=float)
        self.spawn = np.concatenate([m.ally_spawn, m.enemy_spawn]).astype(float)
        self.target_point = np.array(m.target_point, dtype=float)
        # Enemies attack-move in formation: each heads for the attack point plus its spawn
        # offset (where that is walkable), so the army arrives spread as it spawned.
        e_spawn = self.spawn[A:]
        goals = self.target_point[None] + (e_spawn - e_spawn.mean(axis=0))
        ok = self.walkable(goals[:, 0], goals[:, 1])
        self.enemy_goal = np.where(ok[:, None], goals, self.target_point[None])
        self.total_enemy_hp = float((self.hp_max + self.shield_max)[A:].sum())
        self._fighter = ~self.is_medivac
        self.has_medivac = bool(self.is_medivac.any())
        self.has_air = bool(self.is_air.any())
        self.has_regen = bool((self.regen > 0).any())
        self.has_shields = bool((self.shield_max > 0).any())

    # -- episode control ------------------------------------------------------------------
    def reset(self, idx: np.ndarray) -> None:
        """Start new battles in envs ``idx`` (spawn formations with a small jitter)."""
        if idx.size == 0:
            return
        k = idx.size
        jitter = self.rng.uniform(-SPAWN_JITTER, SPAWN_JITTER, size=(k, self.N, 2))
        pos = self.spawn[None] + jitter
        ok = self.walkable(pos[..., 0], pos[..., 1])
        self.pos[idx] = np.where(ok[..., None], pos, self.spawn[None])
        self.hp[idx] = self.hp_max
        self.shield[idx] = self.shield_max
        self.cooldown[idx] = 0.0
        self.energy[idx] = self.start_energy
        self.quiet[idx] = 0.0
        self.alive[idx] = True
        self.kind[idx] = IDLE
        self.target[idx] = np.arange(self.N)
        self.goal[idx] = self.pos[idx]
        self.t[idx] = 0

    # -- orders ---------------------------------------------------------------------------
    def set_ally_orders(self, actions: np.ndarray) -> None:
        """Turn SMAC actions [B, A] into orders (0 no-op, 1 stop, 2-5 move, 6+j target j)."""
        A = self.A
        alive = self.alive[:, :A]
        is_move = (actions >= 2) & (actions <= 5) & alive
        is_tgt = (actions >= 6) & alive
        med = self.is_medivac[:A][None, :]
        kind = np.where(is_move, MOVE, IDLE)
        kind = np.where(is_tgt, np.where(med, HEAL, ATTACK), kind)
        j = np.maximum(actions - 6, 0)
        tgt = np.where(med, j, j + A)  # medivac actions name allies, others enemies
        tgt = np.where(is_tgt, tgt, np.arange(A)[None, :])
        dirs = MOVE_DIRS[np.clip(actions - 2, 0, 3)]
        self.kind[:, :A] = kind
        self.target[:, :A] = tgt
        self.goal[:, :A] = self.pos[:, :A] + MOVE_AMOUNT * dirs

    # -- dynamics -------------------------------------------------------------------------
    def advance(self) -> None:
        """One environment step: 8 sub-steps of 1/16 s with the current orders.

        Orders and targets stay fixed for the whole step, so everything that depends only
        on them (flat target indices, reach, per-hit damage) is looked up once here.
        """
        noise = self.rng.uniform(-DT, 2 * DT, size=(self.B, self.N))
        tgt, kind = self.target, self.kind
        ni = self._ni
        o = _Orders(
            flat=(self._bi * self.N + tgt).ravel(),
            attack=(kind == ATTACK) & self.can_hit[ni, tgt],
            heal=kind == HEAL,
            walking=kind == MOVE,
            reach=self.reach[ni, tgt],
            raw=self.damage[ni, tgt] * self.hits,
            hits=self.hits * (self.damage[ni, tgt] > 0),
            t_hp_max=self.hp_max[tgt],
            reload=self.weapon_cd + noise,
        )
        for _ in range(SUBSTEPS):
            self._substep(o)
        self.t += 1

    def _substep(self, o: _Orders) -> None:
        B, N = self.B, self.N
        size = B * N
        pos, alive = self.pos, self.alive
        hp, shield = self.hp, self.shield

        # Orders against a target: attack (chase into range, fire off cooldown) or heal.
        tpos = pos.reshape(size, 2)[o.flat].reshape(B, N, 2)
        t_alive = alive.ravel()[o.flat].reshape(B, N)
        live_t = alive & t_alive
        attack = o.attack & live_t
        delta = tpos - pos
        dist = np.sqrt(delta[..., 0] ** 2 + delta[..., 1] ** 2)
        in_reach = dist <= o.reach
        fire = attack & in_reach & (self.cooldown <= 0)
        if self.has_medivac:
            t_hp = hp.ravel()[o.flat].reshape(B, N)
            heal = o.heal & live_t & (t_hp < o.t_hp_max)
            engaged = attack | heal
        else:
            engaged = attack

        exploded = None
        if self.bane_idx.size:  # banelings burst on contact and die
            exploded = attack[:, self.bane_idx] & in_reach[:, self.bane_idx]
            if not exploded.any():
                exploded = None
        if fire.any() or exploded is not None:
            # Direct hits, summed per target with one bincount over (env, target).
            raw_in = np.bincount(o.flat, (o.raw * fire).ravel(), size).reshape(B, N)
            hits_in = np.bincount(o.flat, (o.hits * fire).ravel(), size).reshape(B, N)
            if self.line_idx.size:  # colossus beam: a short line across the target
                self._line_splash(fire, tpos, delta, dist, raw_in, hits_in)
            if exploded is not None:
                self._burst(exploded, raw_in, hits_in)
            # Shields absorb first; armor then reduces each hit that reached hp (min 0.5).
            absorbed = np.minimum(shield, raw_in)
            shield -= absorbed
            rest = raw_in - absorbed
            hit = raw_in > 0
            through = np.divide(rest * hits_in, raw_in, out=np.zeros_like(rest), where=hit)
            hp -= np.where(rest > 0, np.maximum(rest - self.armor * through, 0.5), 0.0)
            self.quiet = np.where(hit, 0.0, self.quiet + DT)
            self.cooldown = np.where(fire, o.reload, self.cooldown - DT)
        else:
            self.quiet += DT
            self.cooldown -= DT

        if self.has_medivac:  # 9 hp/s for 1 energy per 3 hp
            healing = heal & in_reach & (self.energy > 0)
            t_hp = hp.ravel()[o.flat].reshape(B, N)
            amount = np.minimum(self.heal_rate * DT, self.energy * HP_PER_ENERGY)
            amount = np.minimum(amount, o.t_hp_max - t_hp) * healing
            hp += np.bincount(o.flat, amount.ravel(), size).reshape(B, N)
            np.minimum(hp, self.hp_max, out=hp)
            self.energy = np.minimum(
                self.energy - amount / HP_PER_ENERGY + ENERGY_REGEN_RATE * DT, self.energy_max
            )

        # Deaths, then regeneration for the living.
        dead = alive & (hp <= 0)
        if exploded is not None:
            dead[:, self.bane_idx] |= exploded
        if dead.any():
            alive &= ~dead
            hp[dead] = 0.0
            shield[dead] = 0.0
        if self.has_regen:
            hp[:] = np.where(alive, np.minimum(hp + self.regen * DT, self.hp_max), hp)
        if self.has_shields:
            recharge = alive & (self.quiet >= SHIELD_REGEN_DELAY)
            if recharge.any():
                full = np.minimum(shield + SHIELD_REGEN_RATE * DT, self.shield_max)
                shield[:] = np.where(recharge, full, shield)

        # Movement toward the goal (move orders) or into reach of the target (chase).
        chase = engaged & ~in_reach
        walking = o.walking & alive
        goal = np.where(walking[..., None], self.goal, tpos)
        gdelta = np.where(walking[..., None], self.goal - pos, delta)
        gdist = np.sqrt(gdelta[..., 0] ** 2 + gdelta[..., 1] ** 2)
        remaining = np.where(walking, gdist, dist - o.reach + 0.02)
        step = np.minimum(self.speed * DT, np.maximum(remaining, 0.0)) * (walking | chase)
        if self.nav is not None:  # head for the next cell on a path around walls
            gdelta = self.nav.waypoint(pos, goal) - pos
            gdist = np.sqrt(gdelta[..., 0] ** 2 + gdelta[..., 1] ** 2)
        scale = step / np.maximum(gdist, 1e-9)
        new = pos + gdelta * scale[..., None]
        new += self._push_apart(alive)
        self._settle(new, alive)

    def _line_splash(
        self,
        fire: np.ndarray,
        tpos: np.ndarray,
        delta: np.ndarray,
        dist: np.ndarray,
        raw_in: np.ndarray,
        hits_in: np.ndarray,
    ) -> None:
        """Beams: also hit units (other than the target) on a short line across the target."""
        c = self.line_idx
        fired = fire[:, c]  # [B, C]
        if not fired.any():
            return
        direction = delta[:, c] / np.maximum(dist[:, c], 1e-9)[..., None]  # [B, C, 2]
        rel = self.pos[:, None, :, :] - tpos[:, c][:, :, None, :]  # [B, C, N, 2]
        dx, dy = direction[..., 0, None], direction[..., 1, None]
        across = np.abs(rel[..., 0] * dy - rel[..., 1] * dx)
        along = np.abs(rel[..., 0] * dx + rel[..., 1] * dy)
        r = self.radius[None, None, :]
        hit = (across <= self.line_half_len[None, :, None] + r) & (
            along <= self.line_half_width[None, :, None] + r
        )
        primary = self.target[:, c][:, :, None] == self._ni[:, None, :]
        hit &= fired[..., None] & self.alive[:, None, :] & ~primary
        hit &= (self.splash_damage[c] > 0)[None]
        raw_in += (hit * (self.splash_damage[c] * self.hits[c][:, None])[None]).sum(axis=1)
        hits_in += (hit * self.hits[c][None, :, None]).sum(axis=1)

    def _burst(self, exploded: np.ndarray, raw_in: np.ndarray, hits_in: np.ndarray) -> None:
        """Exploding banelings hit every enemy ground unit within the burst radius."""
        k = self.bane_idx
        centre = self.pos[:, k]  # [B, K, 2]
        rel = self.pos[:, None, :, :] - centre[:, :, None, :]
        d = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2) - self.radius[None, None, :]
        hit = (d <= self.bane_radius[None, :, None]) & exploded[..., None] & self.alive[:, None, :]
        hit &= (self.splash_damage[k] > 0)[None]
        raw_in += (self.splash_damage[k][None] * hit).sum(axis=1)
        hits_in += hit.sum(axis=1)

    def _push_apart(self, alive: np.ndarray) -> np.ndarray:
        """Displacement that separates overlapping ground units (each takes half).

        Only the few overlapping pairs are resolved, gathered from the upper-triangle pair
        list; dead and air units are parked far away so they never overlap anything.
        """
        solid = alive & self.collides
        far = 1e4 + 10.0 * self._ni
        x = np.where(solid, self.pos[..., 0], far)
        y = np.where(solid, self.pos[..., 1], far)
        iu, ju = self.pair_i, self.pair_j
        dx = x[:, iu] - x[:, ju]
        dy = y[:, iu] - y[:, ju]
        d2 = dx * dx + dy * dy
        b, p = np.nonzero(d2 < self.pair_sep2)
        flat = np.zeros((self.B * self.N, 2))
        if b.size:
            dxp, dyp = dx[b, p], dy[b, p]
            d = np.sqrt(d2[b, p]) + 1e-9
            f = 0.5 * (self.pair_sep[p] - d) / d
            fx, fy = f * dxp, f * dyp
            gi, gj = b * self.N + iu[p], b * self.N + ju[p]
            size = self.B * self.N
            flat[:, 0] = np.bincount(gi, fx, size) - np.bincount(gj, fx, size)
            flat[:, 1] = np.bincount(gi, fy, size) - np.bincount(gj, fy, size)
        push = flat.reshape(self.B, self.N, 2)
        # Cap the shove so a crowd can never pop a unit across a one-cell wall.
        norm = np.sqrt(push[..., 0] ** 2 + push[..., 1] ** 2)
        scale = np.minimum(1.0, MAX_PUSH / np.maximum(norm, 1e-9)) * self.mobile[None, :]
        return push * scale[..., None]

    def _settle(self, new: np.ndarray, alive: np.ndarray) -> None:
        """Accept moves onto walkable cells; slide along walls; air units ignore terrain.

        Dead units never move (no step, no push), so only the living need checking.
        """
        nx, ny = new[..., 0], new[..., 1]
        air = self.is_air[None, :]
        ok = self.walkable(nx, ny) | air | ~alive
        if not ok.all():
            old = self.pos
            ox, oy = old[..., 0], old[..., 1]
            ok_x = self.walkable(nx, oy) | air
            ok_y = self.walkable(ox, ny) | air
            take_x = ok | ok_x
            take_y = ok | (~ok_x & ok_y)
            new = np.stack([np.where(take_x, nx, ox), np.where(take_y, ny, oy)], axis=-1)
        if self.has_air:  # walkable cells are on the map; fliers are clamped to it
            np.clip(new, 0.0, MAP_SIZE - 1e-3, out=new)
        self.pos = new

    # -- summaries ------------------------------------------------------------------------
    def enemy_health(self) -> np.ndarray:
        """Sum of enemy hp + shield per env [B] (for SMAC's damage reward)."""
        return (self.hp[:, self.A :] + self.shield[:, self.A :]).sum(axis=1)

    def fighters_alive(self) -> tuple[np.ndarray, np.ndarray]:
        """Living non-medivac units per side, [B] each (SMAC ends MMM when only medivacs live)."""
        live = self.alive & self._fighter
        return live[:, : self.A].sum(axis=1), live[:, self.A :].sum(axis=1)
