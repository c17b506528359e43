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
