"""The recipes resume where they were killed: expert training, the BC/CCIL recipe under SIGKILL, evaluation."""

import json
from pathlib import Path

import pytest
import torch

from torchrl_ccil.suite import experiment

from conftest import load_recipe

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_train_expert_checkpoints_and_resumes(tmp_path, monkeypatch, capsys):
    """SAC expert training writes a checkpoint, the expert file and the curve, and resumes from them."""
    pytest.importorskip("gymnasium")
    pytest.importorskip("mujoco")
    train_expert = load_recipe("train_expert")

    common = ["--task", "halfcheetah", "--init-random-frames", "200", "--refill-frames", "100",
              "--frames-per-batch", "100", "--eval-every", "300", "--eval-episodes", "1", "--checkpoint-every", "300",
              "--batch-size", "32", "--hidden-sizes", "16", "16", "--run-dir", str(tmp_path / "run"),
              "--results-dir", str(tmp_path / "results"), "--weights-out", str(tmp_path / "expert.pt"),
              "--no-progress"]
    train_expert.main(train_expert.parse_config(common + ["--total-frames", "300"]))
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    # one update per frame from the batch that completes the 200 warm-up (random) frames on
    assert ck["frames"] == 300 and ck["updates"] == 200
    blob = torch.load(tmp_path / "expert.pt", weights_only=True)
    assert blob["meta"]["frames"] == 300
    # the replay buffer was kept beside the checkpoint: the resume restores its 300 transitions, no refill
    kept = json.loads((tmp_path / "run" / "buffer" / "frames.json").read_text())
    assert kept == {"frames": 300}
    capsys.readouterr()
    train_expert.main(train_expert.parse_config(common + ["--total-frames", "600"]))  # resumes at 300
    assert "replay buffer restored (300 transitions)" in capsys.readouterr().out
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ck["frames"] == 600 and ck["updates"] == 500  # updates from the first resumed batch on
    # a buffer that is not the checkpoint's (a kill between the two writes) is never read: refill instead
    (tmp_path / "run" / "buffer" / "frames.json").write_text(json.dumps({"frames": 500}))
    train_expert.main(train_expert.parse_config(common + ["--total-frames", "700"]))
    assert "not the checkpoint's: refilling" in capsys.readouterr().out
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ck["frames"] == 700 and ck["updates"] == 600  # the 100 refill frames complete the warm-up at once
    # the committed curve lives apart from the resume state
    rows = (tmp_path / "results" / "curve.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["300", "600", "700"]
    # --reselect: the saved expert and the given checkpoints on the same fresh selection seeds; the best is kept
    import shutil

    shutil.copy(tmp_path / "run" / "checkpoint.pt", tmp_path / "ck700.pt")
    train_expert.main(train_expert.parse_config(common + ["--reselect", "--reselect-episodes", "1",
                                                          "--candidates", str(tmp_path / "ck700.pt")]))
    kept = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(kept) == 3 and kept["kept"] in kept  # saved + one candidate, and the name of the one kept
    blob = torch.load(tmp_path / "expert.pt", weights_only=True)
    scores = {k: v for k, v in kept.items() if k != "kept"}
    assert scores[kept["kept"]][0] == max(v[0] for v in scores.values())  # the best (either, on a tie)
    if "ck700" in kept["kept"]:  # the candidate won: its weights replaced the file
        assert blob["meta"]["selection"].startswith("--reselect") and blob["meta"]["frames"] == 700
    else:
        assert "selection" not in blob["meta"]
    from torchrl_ccil.suite.experts.sac import load_expert_file

    expert = load_expert_file(tmp_path / "expert.pt")
    assert expert.in_keys == ["observation"]


def test_bc_ccil_survives_sigkills_and_resumes_bit_for_bit(tmp_path):
    """SIGKILL the recipe three times: while it trains a NoiseBC policy, inside the dynamics fit, and while it
    trains the online CCIL policy (labels sampled through the replay buffer's transform); each time resume with
    ``--resume``. The cells equal an uninterrupted run's, so every fit and policy continued from its saved state
    (model, Adam, schedule, every random stream) and no half-written file was read."""
    import os
    import signal
    import subprocess
    import sys
    import time

    env = dict(os.environ, TORCHRL_CCIL_CACHE=str(tmp_path / "cache"), RL_LOGGING_LEVEL="WARNING")

    def cmd(name, *extra):
        return [sys.executable, str(RECIPES / "bc_ccil.py"), "--preset", "tiny", "--methods", "noisebc", "ccil",
                "ccil-online", "--dynamics.epochs", "40", "--dynamics.checkpoint-seconds", "0",
                "--bc.max-steps", "1200", "--bc.checkpoint-seconds", "0.05", "--threads", "1", "--jobs", "1",
                "--no-progress",
                "--run-dir", str(tmp_path / name / "run"), "--cells-dir", str(tmp_path / name / "cells"), *extra]

    def content(name):
        out = {}
        for p in sorted((tmp_path / name / "cells").glob("*.json")):
            cell = json.loads(p.read_text())
            cell.pop("seconds")
            cell.pop("cpu_seconds", None)
            cell.pop("label_seconds", None)
            out[p.name] = cell
        return out

    def mid_way(pattern, done_key, lo, hi, step_key):
        for f in (tmp_path / "killed" / "run").glob(pattern):
            try:
                state = torch.load(f, weights_only=True)
            except Exception:  # replaced while we read it
                continue
            if not state[done_key] and lo <= state[step_key] <= hi:
                return True
        return False

    whole = subprocess.run(cmd("whole"), env=env, capture_output=True, text=True, timeout=400)
    assert whole.returncode == 0, whole.stderr[-2000:]
    kills = [("noisebc", "bc/pendulum_s40_noisebc_*.pt", "done", 150, 1000, "step"),
             ("ccil", "dynamics/pendulum_s40_reg_*.pt", "finished", 2, 30, "epoch"),
             ("ccil-online", "bc/pendulum_s40_ccil-online_*.pt", "done", 150, 1000, "step")]
    for method, pattern, done_key, lo, hi, step_key in kills:
        proc = subprocess.Popen(cmd("killed", "--resume"), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        deadline, caught = time.time() + 300, False
        while not caught and time.time() < deadline and proc.poll() is None:
            caught = mid_way(pattern, done_key, lo, hi, step_key)
            time.sleep(0.02)
        assert caught, f"never caught {method} mid-training"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        cells = tmp_path / "killed" / "cells"
        assert f"pendulum_s40_{method}.json" not in {p.name for p in cells.glob("*.json")}  # really cut short
        assert not list(cells.glob("*.tmp*"))  # atomic writes: no half-written cell
    resumed = subprocess.run(cmd("killed", "--resume"), env=env, capture_output=True, text=True, timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert content("killed") == content("whole")  # bit-identical: same seeds, one thread


def test_evaluation_keeps_each_finished_noise_level(tmp_path, monkeypatch):
    """A run killed mid-evaluation evaluates only the levels it had not finished: they are kept beside the policy."""
    from torchrl_ccil.suite import make_expert

    cfg = experiment.parse_config(["--task", "pendulum", "--preset", "tiny", "--eval.noise", "0", "0.01",
                                 "--eval.max-steps", "0"])  # whole episodes: the expert's success is 1
    partial = tmp_path / "policy.eval2.json"
    kept = {"return_mean": -1.0, "return_std": 0.0, "success_rate": 0.0, "episodes": 2, "returns": [-1.0, -1.0]}
    partial.write_text(json.dumps({"0.0": kept}))
    out = experiment.run_eval(cfg, make_expert("pendulum"), 40, 2, partial)
    assert list(out) == ["0.0", "0.01"] and out["0.0"] == kept  # the finished level is not run again
    assert out["0.01"]["episodes"] == 2 and out["0.01"]["success_rate"] == 1.0  # the expert, really evaluated
    assert json.loads(partial.read_text()) == out
