"""The benchmarks run in --quick mode and end with one well-formed JSON line (no timing asserted)."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


SCRIPTS = ["augment_speed.py", "augment_scale.py", "train_speed.py", "env_speed.py", "sac_update_speed.py",
           "ensemble_speed.py", "augment_distributed.py", "denormals.py", "bc_step_speed.py", "eval_early_stop.py"]
HAS_RAY = importlib.util.find_spec("ray") is not None


@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_quick_json(script, tmp_path):
    if script == "augment_distributed.py" and not HAS_RAY:
        pytest.skip("ray is not installed: pip install 'torchrl_ccil[distributed]'")
    env = dict(os.environ, RL_LOGGING_LEVEL="WARNING")
    out = subprocess.run(
        [sys.executable, str(BENCH / script), "--quick", "--json"],
        capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["quick"] is True and result["rows"]
    for row in result["rows"]:
        if script == "env_speed.py":
            assert row["bc_steps_per_s"] > 0 and row["expert_steps_per_s"] > 0
        elif script == "sac_update_speed.py":
            assert row["adam"] in ("foreach", "fused") and row["ms_per_update"] > 0
        elif script == "train_speed.py":
            # per-epoch times are differences of two runs: well-formed numbers, sign not asserted (no timing tests)
            assert all(isinstance(row[k], float) for k in ("library_s_per_epoch", "plain_s_per_epoch", "ratio"))
        elif script == "augment_distributed.py":
            assert row["labels_per_s"] > 0 and row["identical"] is True  # Ray's labels are the single-process ones
        elif script == "bc_step_speed.py":
            assert row["ms_per_step_blocks"] > 0 and row["identical"] is True  # the same policy, bit for bit
        elif script == "eval_early_stop.py":
            assert row["identical"] is True and row["steps_cut"] <= row["steps_full"]  # the same measurement, shorter
        elif script == "denormals.py":
            assert row["ms_per_step"] > 0
        elif script == "ensemble_speed.py":
            assert row["ensemble"] >= 2 and row["epoch_s_ensemble"] > 0 and row["labels_per_s_ensemble"] > 0
        else:
            assert row["labels_per_s"] > 0
