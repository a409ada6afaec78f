"""``rode plot``: seed aggregation, curve labels, the z_a ARIs, the files it writes, bad input,
and a greedy episode rendered from an (untrained) registry checkpoint."""

from __future__ import annotations

import json
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from rode.analysis import attack_type_ari, curve_labels, moves_attacks_ari, seed_band
from services.cli import main

LABELS_2S3Z = [
    "noop",
    "stop",
    "move_n",
    "move_s",
    "move_e",
    "move_w",
    "attack:stalker",
    "attack:stalker",
    "attack:zealot",
    "attack:zealot",
    "attack:zealot",
]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def separated_repr(labels: list[str], seed: int = 0) -> np.ndarray:
    """z_a with one tight, far-apart blob per effect: moves, each target type."""
    centres: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(seed)
    z = []
    for label in labels:
        kind = label.partition(":")[2] or "move"
        centre = centres.setdefault(kind, 10.0 * np.eye(4)[len(centres)])
        z.append(centre + 0.01 * rng.standard_normal(4))
    return np.array(z)


def run_info(name: str, **over: object) -> dict:
    info = {
        "name": name,
        "map": "2s3z",
        "algo": "rode",
        "ablation": "none",
        "seed": 0,
        "config": {"role_interval": 5, "steps": 3000},
        "spec": {"name": "2s3z", "n_agents": 5, "action_labels": LABELS_2S3Z},
        "checkpoint": None,
    }
    config = over.pop("config", {})
    info.update(over)
    info["config"] = {**info["config"], **config}
    return info


def write_run(
    root: Path, info: dict, steps: list[int], wins: list[float], fits: bool = True
) -> Path:
    """A run directory in the trainers' format (run.json, metrics.jsonl, role_fits.jsonl)."""
    run = root / info["name"]
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps(info))
    rows = []
    for i, (s, w) in enumerate(zip(steps, wins, strict=True)):
        row = {"env_steps": s, "test_battle_won_mean": w, "test_return_mean": 10 * w}
        if info["algo"] == "rode":
            row["role_counts"] = [i + 1, 2, 3]
        rows.append(row)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if fits and info["algo"] == "rode":
        with (run / "role_fits.jsonl").open("w") as f:
            for version, at in ((1, steps[1]), (2, steps[-1])):
                fit = {
                    "env_steps": at,
                    "role_space_version": version,
                    "action_labels": LABELS_2S3Z,
                    "action_repr": separated_repr(LABELS_2S3Z, version).tolist(),
                    "role_action_spaces": [[0, 1, 2, 3, 4, 5], [6, 7], [8, 9, 10]],
                }
                f.write(json.dumps(fit) + "\n")
    return run


def test_seed_band_median_and_quartiles() -> None:
    x = np.array([0.0, 100.0])
    band = seed_band([(x, np.array([0.0, v])) for v in (0.2, 0.5, 0.8)])
    assert band["steps"].tolist() == [0, 100]
    assert band["median"][1] == pytest.approx(0.5)
    assert band["q25"][1] == pytest.approx(0.35)
    assert band["q75"][1] == pytest.approx(0.65)


def test_seed_band_aligns_grids_on_the_common_range() -> None:
    a = (np.array([0.0, 100.0, 200.0]), np.array([0.0, 0.2, 0.4]))
    b = (np.array([0.0, 150.0, 300.0]), np.array([0.0, 0.3, 0.6]))
    c = (np.array([50.0, 250.0]), np.array([0.0, 0.8]))
    band = seed_band([a, b, c])
    # the union of the grids, cut to [50, 200]: the range all three seeds cover
    assert band["steps"].tolist() == [50, 100, 150, 200]
    # at 150 the seeds interpolate to 0.3, 0.3 and 0.4
    assert band["median"][2] == pytest.approx(0.3)
    assert band["q25"][2] == pytest.approx(0.3)
    assert band["q75"][2] == pytest.approx(0.35)


@pytest.fixture
def plots(monkeypatch: pytest.MonkeyPatch) -> Iterator[ModuleType]:
    """rode.plots with its figures kept open after saving, so a test can read them."""
    from rode import plots

    close = plots.plt.close  # still patched during this teardown, so keep the real one
    monkeypatch.setattr(plots.plt, "close", lambda fig: None)
    yield plots
    close("all")


def test_a_label_keeps_its_colour_in_every_panel(tmp_path: Path, plots: ModuleType) -> None:
    curve = {"steps": [0, 1], "median": [0.0, 1.0], "q25": [0.0, 0.5], "q75": [0.0, 1.0]}
    maps = {"2s3z": {"qmix": curve, "rode": curve}, "3s5z": {"rode": curve}}
    plots.plot_seed_curves(maps, tmp_path / "curves.png")
    both, rode_only = plots.plt.gcf().axes
    colours = [
        {ln.get_label(): ln.get_color() for ln in ax.get_lines()} for ax in (both, rode_only)
    ]
    assert colours[0]["rode"] == colours[1]["rode"] != colours[0]["qmix"]


def test_step_tick_labels_do_not_run_together(tmp_path: Path, plots: ModuleType) -> None:
    steps = [10_000 * i for i in range(70)]  # a run part-way, where plain integers collide
    curve = {"steps": steps, "median": [0.0] * 70, "q25": [0.0] * 70, "q75": [0.0] * 70}
    plots.plot_seed_curves({"corridor": {"rode": curve}}, tmp_path / "curves.png")
    fig = plots.plt.gcf()
    fig.canvas.draw()
    (ax,) = fig.axes
    ticks = [t for t in ax.get_xticklabels() if t.get_text() and t.get_visible()]
    boxes = sorted((t.get_window_extent() for t in ticks), key=lambda b: b.x0)
    texts = {t.get_text() for t in ticks}
    assert "200k" in texts
    assert all(left.x1 < right.x0 for left, right in pairwise(boxes))


def test_value_estimates_legend_sits_below_the_panels_for_many_runs(
    tmp_path: Path, plots: ModuleType
) -> None:
    rows = [
        {"run": f"ablation-rode-full_no_repr-3s5z_vs_3s6z-s{i:02d}", "env_steps": s}
        | {"overestimate": 0.1 * i, "battle_won_mean": 0.5}
        for i in range(63)
        for s in (500_000, 1_000_000)
    ]
    plots.plot_value_estimates(rows, tmp_path / "values.png")
    fig = plots.plt.gcf()
    fig.canvas.draw()
    legend = fig.legends[0].get_window_extent()
    panels = [ax.get_tightbbox() for ax in fig.axes]
    heights_in = [ax.get_position().height * fig.get_figheight() for ax in fig.axes]
    assert legend.y0 >= 0
    assert legend.y1 <= min(p.y0 for p in panels)
    assert min(heights_in) >= 2.5  # the panels keep their height however long the legend


def test_curve_labels() -> None:
    lockstep = {"lockstep_envs": True, "samples_per_insert": 4.0, "target_update_interval": 25}
    lockstep |= {"num_envs": 8, "roma_h_loss_weight": 0.05, "roma_var_floor": 1e-4}
    runs = [
        run_info("a", config={"role_interval": 5}),
        run_info("b", config={"role_interval": 10}),
        run_info("c", algo="qmix", config={"role_interval": 7}),
        run_info("d", ablation="full_spaces"),
        run_info("e", map="3m", config={"role_interval": 10}),
        run_info("f", map="3m", algo="vdn"),
        run_info("g", map="3m", config={"role_interval": 5, "outlier_rule": "grow_k"}),
        run_info("h", map="3m", algo="qmix", config={"td_lambda": 0.3}),
        run_info("i", map="3m", config={"role_interval": 5, "td_lambda": 0.0}),
        run_info("j", map="3m", config={"role_interval": 5, "mixer": "qplex"}),
        run_info("k", map="3m", config={"role_interval": 5, "mixer": "qmix"}),
        run_info("l", map="3m", algo="roma", config={"roma_hypernet_layers": 2, **lockstep}),
        run_info("m", map="3m", algo="roma", config={"roma_hypernet_layers": 1, **lockstep}),
        run_info("n", map="3m", algo="roma", config={"roma_hypernet_layers": 1}),
        run_info("o", map="3m", algo="qplex", config={"samples_per_insert": 64.0}),
        run_info("p", map="3m", algo="qplex", config={"samples_per_insert": 32.0}),
        run_info("q", map="3m", algo="hsd", config={"role_interval": 10}),
        run_info("r", map="3m", algo="hsd", config={"role_interval": 5}),
    ]
    assert curve_labels(runs) == [
        "rode c=5",
        "rode c=10",
        "qmix",
        "rode/full_spaces c=5",
        "rode c=10",
        "vdn",
        "rode grow_k c=5",
        "qmix TD(0.3)",
        "rode c=5",
        "rode+qplex c=5",  # not with RODE's QMIX runs
        "rode c=5",
        "roma 2-layer mixer",  # not with ROMA's official one-layer runs
        "roma",
        "roma first port",  # free envs, an update per episode: not with the official runner's
        "qplex",
        "qplex first port",  # one update per episode, not the official two
        "hsd",
        "hsd first port",  # skills every 5 steps, not the official 10
    ]


def test_attack_type_ari() -> None:
    assert attack_type_ari(separated_repr(LABELS_2S3Z), LABELS_2S3Z) == pytest.approx(1.0)
    labels_3m = [*LABELS_2S3Z[:6], "attack:marine", "attack:marine", "attack:marine"]
    assert attack_type_ari(separated_repr(labels_3m), labels_3m) is None
    # attacks that do not separate by type score about zero, not 1
    rng = np.random.default_rng(1)
    mixed = attack_type_ari(rng.standard_normal((len(LABELS_2S3Z), 4)), LABELS_2S3Z)
    assert mixed is not None and mixed < 0.9


def test_moves_attacks_ari() -> None:
    labels_3m = [*LABELS_2S3Z[:6], "attack:marine", "attack:marine", "attack:marine"]
    assert moves_attacks_ari(separated_repr(labels_3m), labels_3m) == pytest.approx(1.0)
    toy = ["move-1", "move+0", "move+1"]
    assert moves_attacks_ari(np.eye(3), toy) is None


def test_plot_writes_figures_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    grids = [[0, 1000, 2000, 3000], [0, 700, 1500, 2500], [100, 1200, 2800]]
    finals = [0.2, 0.5, 0.8]
    dirs = [
        write_run(tmp_path, run_info(f"rode{s}", seed=s), grid, list(np.linspace(0, f, len(grid))))
        for s, (grid, f) in enumerate(zip(grids, finals, strict=True))
    ]
    dirs.append(write_run(tmp_path, run_info("qmix0", algo="qmix"), [0, 1000], [0.0, 0.1]))
    out = tmp_path / "figs"
    assert main(["plot", *map(str, dirs), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    names = [
        "learning_curves.png",
        "learning_curves.json",
        "action_representations.png",
        "action_representations.json",
        "role_usage.png",
        "role_usage.json",
    ]
    assert printed == [str(out / n) for n in names]
    for n in names:
        if n.endswith(".png"):
            assert (out / n).read_bytes()[:8] == PNG_MAGIC

    curves = json.loads((out / "learning_curves.json").read_text())["maps"]["2s3z"]
    assert set(curves) == {"rode", "qmix"}
    rode = curves["rode"]
    assert rode["seeds"] == [0, 1, 2] and rode["runs"] == ["rode0", "rode1", "rode2"]
    assert rode["steps"][0] == 100 and rode["steps"][-1] == 2500
    assert len(rode["steps"]) == len(rode["median"]) == len(rode["q25"]) == len(rode["q75"])
    assert all(
        a <= m <= b for a, m, b in zip(rode["q25"], rode["median"], rode["q75"], strict=True)
    )
    assert rode["final_median"] == pytest.approx(rode["median"][-1])
    assert curves["qmix"]["final_median"] == pytest.approx(0.1)

    reprs = json.loads((out / "action_representations.json").read_text())
    assert reprs["fit"] == "first" and [r["name"] for r in reprs["runs"]] == [
        "rode0",
        "rode1",
        "rode2",
    ]
    first = reprs["runs"][0]
    assert first["env_steps"] == 1000 and first["role_space_version"] == 1
    assert np.array(first["xy"]).shape == (len(LABELS_2S3Z), 2)
    assert first["ari"] == pytest.approx(1.0)
    assert first["moves_attacks_ari"] is not None

    usage = json.loads((out / "role_usage.json").read_text())["runs"]
    assert [u["name"] for u in usage] == ["rode0", "rode1", "rode2"]
    assert np.allclose(np.array(usage[0]["shares"]).sum(1), 1.0)


def test_single_run_defaults_out_to_it_and_fit_last(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = write_run(tmp_path, run_info("solo"), [0, 500, 900], [0.0, 0.4, 0.6])
    assert main(["plot", str(run), "--fit", "last"]) == 0
    assert (run / "learning_curves.png").read_bytes()[:8] == PNG_MAGIC
    reprs = json.loads((run / "action_representations.json").read_text())
    assert reprs["fit"] == "last" and reprs["runs"][0]["env_steps"] == 900
    assert len(capsys.readouterr().out.splitlines()) == 6


def test_label_option_splits_runs_into_their_own_curve(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    new = [write_run(tmp_path / "new", run_info(f"n{s}", seed=s), [0, 10], [0, 1]) for s in (0, 1)]
    old = write_run(tmp_path / "old", run_info("o0"), [0, 10], [0.0, 0.2])
    out = tmp_path / "figs"
    argv = ["plot", *map(str, [*new, old]), "--out", str(out), "--label", f"{old.parent}=old rule"]
    assert main(argv) == 0
    curves = json.loads((out / "learning_curves.json").read_text())["maps"]["2s3z"]
    assert curves["rode"]["runs"] == ["n0", "n1"] and curves["old rule"]["runs"] == ["o0"]
    assert main(["plot", str(old), "--out", str(out), "--label", "no-equals-sign"]) == 2
    assert "--label 'no-equals-sign': expected DIR=NAME" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("make", "why"),
    [
        (lambda p: None, "not a run directory"),
        (lambda p: p.mkdir(), "not a run directory (no run.json)"),
        (
            lambda p: (p.mkdir(), (p / "run.json").write_text(json.dumps(run_info("x")))),
            "not a run directory (no metrics.jsonl)",
        ),
        (
            lambda p: (p.mkdir(), (p / "run.json").write_text("{"), (p / "metrics.jsonl").touch()),
            "run.json",
        ),
    ],
)
def test_bad_run_dir_is_exit_2_with_one_line(
    make, why: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "x"
    make(bad)
    good = write_run(tmp_path, run_info("good"), [0, 10], [0.0, 1.0])
    assert main(["plot", str(good), str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and why in err[0], err
    assert "Traceback" not in err[0]


def test_render_skips_non_skirmish_maps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    info = run_info("toy", map="toy/rendezvous", checkpoint="toy@1")
    run = write_run(tmp_path, info, [0, 10], [0.0, 0.5], fits=False)
    assert main(["plot", str(run), "--render", "--registry", f"file://{tmp_path / 'r'}"]) == 0
    assert "not a skirmish map" in capsys.readouterr().err
    assert not list(run.glob("episode_*"))


def test_render_untrained_checkpoint_writes_gif(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from PIL import Image

    from rode.config import Config, map_preset
    from rode.envs.registry import make_env
    from rode.learner import Learner
    from rode.reporting import run_metadata
    from services.registry import open_registry

    config = Config(**map_preset("3m"), map="3m").validate()
    env = make_env("3m", 1, 0)
    ckpt = Learner(env.spec, config).checkpoint()
    ckpt.metadata = run_metadata("t", config, env.spec, 0, 0, 0, {})
    registry = f"file://{tmp_path / 'reg'}"
    version = open_registry(registry).save("r3m", ckpt)
    info = run_info(
        "r3m",
        map="3m",
        config=config.to_dict(),
        spec=dict(vars(env.spec)),
        checkpoint=f"r3m@{version}",
    )
    run = write_run(tmp_path, info, [0, 10], [0.0, 0.0], fits=False)
    assert main(["plot", str(run), "--render", "--registry", registry]) == 0
    folder = run / "episode_r3m"
    episode = json.loads((folder / "episode.json").read_text())
    gif = Image.open(folder / "episode.gif")
    assert gif.n_frames == episode["length"] + 1 == len(list(folder.glob("frame_*.png")))
    assert len(episode["roles"]) == episode["length"] + 1
    assert str(folder / "episode.gif") in capsys.readouterr().out.splitlines()


def test_learning_curves_of_a_run_without_wins_leave_the_win_rate_out(
    tmp_path: Path, plots: ModuleType
) -> None:
    rows = [{"env_steps": s, "test_return_mean": 1.0, "test_battle_won_mean": 0.0} for s in (1, 2)]
    plots.plot_learning_curves(rows, tmp_path / "with.png")
    with_wins = [ax.get_title() for ax in plots.plt.gcf().axes]
    plots.plot_learning_curves(rows, tmp_path / "without.png", wins=False)
    without = [ax.get_title() for ax in plots.plt.gcf().axes]
    assert "win rate" in with_wins and "win rate" not in without and "return" in without


def test_plot_draws_the_return_where_the_env_reports_no_wins(
    tmp_path: Path, plots: ModuleType, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = {"name": "magent2", "n_agents": 2, "action_labels": [], "reports_wins": False}
    info = run_info("battle", map="magent2/environments/battle_v4", algo="qmix", spec=spec)
    run = write_run(tmp_path, info, [0, 1000, 2000], [0.0, 0.3, 0.6])  # test return 10x that
    assert main(["plot", str(run), "--out", str(tmp_path / "figs")]) == 0
    curves = json.loads((tmp_path / "figs" / "learning_curves.json").read_text())["maps"]
    curve = curves["magent2/environments/battle_v4"]["qmix"]
    assert curve["metric"] == "test_return_mean" and curve["median"] == pytest.approx([0, 3, 6])
    (ax,) = plots.plt.gcf().axes
    assert ax.get_ylabel() == "test return"
    capsys.readouterr()
