"""Skirmish: a SMAC-compatible, batched micromanagement simulator in numpy.

``make_batched`` gives the ``BatchedEnv`` actors use; ``parallel_env`` a PettingZoo
``ParallelEnv`` (registered as ``skirmish/<map>-v0``); ``MAPS``/``map_table``/``map_preset``
describe the maps; ``OBS_OPTIONS`` names the options that fix the observation size;
``render_episode`` draws an episode.
"""

from __future__ import annotations

from typing import Any

from rode.envs.skirmish.batched import SkirmishBatchedEnv, make_batched
from rode.envs.skirmish.maps import MAPS, MapDef, get_map, map_preset, map_table

ENV_IDS: dict[str, str] = {f"skirmish/{name}-v0": name for name in MAPS}
# The options that fix how many allies / enemies an observation shows (the transfer setup);
# training configs carry them under the same names.
OBS_OPTIONS = ("obs_allies", "obs_enemies")


def parallel_env(map_name: str, **options: Any) -> Any:
    """A PettingZoo ``ParallelEnv`` for ``map_name`` (imports PettingZoo lazily)."""
    from rode.envs.skirmish.pettingzoo_env import SkirmishParallelEnv

    return SkirmishParallelEnv(map_name, **options)


def render_episode(*args: Any, **kwargs: Any) -> Any:
    """See ``rode.envs.skirmish.render.render_episode`` (imports matplotlib lazily)."""
    from rode.envs.skirmish.render import render_episode as _render

    return _render(*args, **kwargs)


def register_pettingzoo() -> None:
    """Register every map as ``skirmish/<map>-v0`` in PettingZoo's parallel registry."""
    import pettingzoo

    for env_id, name in ENV_IDS.items():
        if env_id not in pettingzoo.parallel_registry:
            pettingzoo.register(
                "parallel",
                env_id,
                entry_point="rode.envs.skirmish.pettingzoo_env:SkirmishParallelEnv",
                kwargs={"map_name": name},
            )


__all__ = [
    "ENV_IDS",
    "MAPS",
    "OBS_OPTIONS",
    "MapDef",
    "SkirmishBatchedEnv",
    "get_map",
    "make_batched",
    "map_preset",
    "map_table",
    "parallel_env",
    "register_pettingzoo",
    "render_episode",
]
