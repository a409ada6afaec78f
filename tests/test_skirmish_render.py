"""Episode rendering to PNG frames and a GIF; bench_env output."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from rode.envs.skirmish import make_batched, render_episode
from rode.envs.skirmish.policies import focus_fire
from rode.envs.skirmish.render import draw_frame, snapshot
from services.bench.env import bench_env


def test_render_episode_png_and_gif(tmp_path: Path) -> None:
    env = make_batched("3m", 1, 0)
    sb = env.reset()
    frames = [snapshot(env)]
    for _ in range(4):
        sb = env.step(focus_fire(env, sb.avail))
        frames.append(snapshot(env))
    roles = [np.array([0, 1, 2])] * len(frames)
    out = render_episode(frames, tmp_path / "ep", roles=roles)
    assert len(out["pngs"]) == 5 and all(Path(p).stat().st_size > 0 for p in out["pngs"])
    gif = Image.open(out["gif"])
    assert gif.n_frames == 5
    strip, frame = Image.open(out["filmstrip"]), Image.open(out["pngs"][0])
    assert strip.size == (5 * frame.size[0], frame.size[1])  # 5 frames < STRIP_FRAMES: all


def test_roles_change_ally_colours() -> None:
    env = make_batched("3m", 1, 0)
    env.reset()
    f = snapshot(env)
    plain = draw_frame(f, None)
    a = draw_frame(f, np.array([0, 0, 0]))
    b = draw_frame(f, np.array([1, 1, 1]))
    assert not np.array_equal(a, b) and not np.array_equal(plain, a)


def test_bench_env_reports_rates() -> None:
    r = bench_env("3m", 4, 5, 0)
    assert r["map"] == "3m" and r["batch"] == 4
    assert r["env_steps_per_s"] > 0
    assert abs(r["agent_steps_per_s"] - 3 * r["env_steps_per_s"]) < 1
