"""``rode bench learner``: the fused, padded and loop updates agree; bad input is a usage error."""

from __future__ import annotations

import json

import pytest

from rode.config import Config
from services.cli import main

SMALL = ["bench", "learner", "--agents", "3", "--actions", "7", "--obs", "10", "--state", "12"]
SMALL += ["--roles", "2", "--batch", "4", "--threads", "1", "--repeats", "1"]


def test_bench_learner_reports_the_three_variants_on_one_loss(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main([*SMALL, "--T", "20", "--lengths", "5,20"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["T"] == 20 and result["filled"] == pytest.approx(25 / 40)
    assert result["loss_abs_diff"] < 1e-5
    assert min(result["fused_ms"], result["padded_ms"], result["loop_ms"]) > 0
    assert result["device"] == "cpu" and result["aten_calls_per_update"] > 0
    assert result["gru"] == "fused"  # the CPU op, which this machine builds


@pytest.mark.parametrize("algo", ["qmix", "vdn", "qplex", "roma", "hsd"])
def test_bench_learner_times_every_algorithm(algo: str, capsys: pytest.CaptureFixture[str]) -> None:
    """The baselines' updates too (one role where an algorithm has none), on one loss: ROMA's
    sampled roles are drawn from one seed in every variant."""
    assert main([*SMALL, "--T", "12", "--set", f"algo={algo}"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["roles"] == (Config.hsd_skills if algo == "hsd" else 1)  # not --roles
    assert result["loss_abs_diff"] < 1e-5 and result["fused_ms"] > 0


def test_bench_learner_on_cuda_without_a_gpu_is_a_usage_error(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main([*SMALL, "--T", "20", "--device", "cuda"]) == 2
    assert "--device cuda" in capsys.readouterr().err


@pytest.mark.parametrize("lengths", ["0,5", "21", "5,x"])
def test_bench_learner_bad_lengths(lengths: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*SMALL, "--T", "20", "--lengths", lengths]) == 2
    err = capsys.readouterr().err
    assert "rode bench: error:" in err and "--lengths" in err
