"""Smoke test of recipes/bc_ccil.py with tiny settings."""

import json
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_bc_ccil_recipe_smoke(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    monkeypatch.syspath_prepend(str(RECIPES))
    import bc_ccil

    args = [
        "--seeds", "40", "--num_trajectories", "3", "--hidden_sizes", "32", "32", "--dyn_epochs", "2",
        "--bc_steps", "20", "--bc_batch_size", "64", "--eval_episodes", "3", "--eval_noise", "0", "0.01",
        "--num_labels", "2", "--run_dir", str(tmp_path / "run"), "--progress", "false",
    ]
    summary = bc_ccil.main(args)
    run = tmp_path / "run"
    for name in ("results.md", "results.json", "config.json", "returns.png", "labels_ccil.png"):
        assert (run / name).exists(), name
    assert set(summary["returns"]) == {"bc", "noisebc", "ccil", "ccil-unreg"}
    assert summary["q1"]["ccil"]["labels"] > 0
    assert json.loads((run / "config.json").read_text())["bc_steps"] == 20
    assert list((run / "logs" / "ccil_s40" / "scalars").rglob("*.csv"))
    # resume: finished cells are read back, not recomputed
    before = {p.name: p.stat().st_mtime for p in (run / "cells").iterdir()}
    bc_ccil.main(args + ["--resume", "true"])
    assert {p.name: p.stat().st_mtime for p in (run / "cells").iterdir()} == before


def test_train_expert_checkpoints_and_resumes(tmp_path, monkeypatch, capsys):
    """SAC expert training writes a checkpoint, the expert file and the curve, and resumes from them."""
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    import torch

    monkeypatch.syspath_prepend(str(RECIPES))
    import train_expert

    common = ["--task", "halfcheetah", "--init_random_frames", "200", "--refill_frames", "100",
              "--frames_per_batch", "100", "--eval_every", "300", "--eval_episodes", "1", "--checkpoint_every", "300",
              "--batch_size", "32", "--hidden_sizes", "16", "16", "--run_dir", str(tmp_path / "run"),
              "--weights_out", str(tmp_path / "expert.pt"), "--progress", "false"]
    train_expert.main(train_expert.parse_config(common + ["--total_frames", "300"]))
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    # one update per frame from the batch that completes the 200 warm-up (random) frames on
    assert ck["frames"] == 300 and ck["updates"] == 200
    blob = torch.load(tmp_path / "expert.pt", weights_only=True)
    assert blob["meta"]["frames"] == 300
    train_expert.main(train_expert.parse_config(common + ["--total_frames", "600"]))  # resumes at 300
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ck["frames"] == 600 and ck["updates"] == 500  # the 100 refill frames complete the warm-up at once
    rows = (tmp_path / "run" / "curve.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["300", "600"]
    # --reselect: the saved expert and the given checkpoints on the same fresh selection seeds; the best is kept
    import shutil

    shutil.copy(tmp_path / "run" / "checkpoint.pt", tmp_path / "ck600.pt")
    train_expert.main(train_expert.parse_config(common + ["--reselect", "true", "--reselect_episodes", "1",
                                                          "--candidates", str(tmp_path / "ck600.pt")]))
    kept = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(kept) == 3 and kept["kept"] in kept  # saved + one candidate, and the name of the one kept
    blob = torch.load(tmp_path / "expert.pt", weights_only=True)
    scores = {k: v for k, v in kept.items() if k != "kept"}
    assert kept["kept"] == max(scores, key=lambda k: scores[k][0])
    if "ck600" in kept["kept"]:  # the candidate won: its weights replaced the file
        assert blob["meta"]["selection"].startswith("--reselect") and blob["meta"]["frames"] == 600
    else:
        assert "selection" not in blob["meta"]
    from torchrl_ccil.experts.sac import load_expert_file

    expert = load_expert_file(tmp_path / "expert.pt")
    assert expert.in_keys == ["observation"]
