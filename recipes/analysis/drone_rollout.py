"""How a drone BC policy fails over an episode: train the recipe's BC on a development seed, roll it out.

    python recipes/analysis/drone_rollout.py --task drone-circle                       # the recipe's BC
    python recipes/analysis/drone_rollout.py --task drone-circle --obs-clip 5          # bc.obs_clip
    python recipes/analysis/drone_rollout.py --task drone-circle --blind-last-rpm      # no last-action inputs

Trains ``train_bc`` (``bc``, 256×256, ``--steps`` steps) on the development seed's split, rolls out
``--episodes`` noise-free episodes (reset seeds 2000+, far from the evaluation seeds' 50,000+) and
prints, at chosen steps, the mean commanded RPM, the tracking error to the via point, the height and
the largest roll/pitch/yaw. ``--blind-last-rpm`` blanks the last applied RPMs (observation dims
16–19) in training and evaluation (their standardized input is then zero), to test the copycat
shortcut. Printed only; the numbers quoted in results/table/reading.md come from these runs.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
ROOT = Path(__file__).resolve().parents[2]

import torch  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402

from torchrl_ccil.dynamics import flush_denormals  # noqa: E402
from torchrl_ccil.suite import (
    experiment,  # noqa: E402
    make_env,  # noqa: E402
)

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="drone-circle", choices=["drone-hover", "drone-circle", "drone-gate"])
p.add_argument("--seed", type=int, default=1, help="a development seed (never 40-49)")
p.add_argument("--steps", type=int, default=10_000)
p.add_argument("--episodes", type=int, default=10)
p.add_argument("--obs-clip", type=float, default=0.0)
p.add_argument("--blind-last-rpm", action="store_true")
args = p.parse_args()
if 40 <= args.seed <= 49:
    raise SystemExit("seeds 40-49 are the evaluation seeds: use a development seed")
torch.set_num_threads(1)

run_dir = ROOT / "runs" / "drone_rollout" / args.task
cfg = experiment.parse_config(["--task", args.task, "--preset", "paper", "--bc.max-steps", str(args.steps),
                           "--bc.obs-clip", str(args.obs_clip)])
expert = experiment.expert_transitions(cfg)
seed = experiment.Seed(cfg, args.seed, expert, run_dir, run_dir)
stats = seed.obs_stats
if args.blind_last_rpm:  # an infinite std standardizes those inputs to zero, in training and evaluation alike
    std = stats[1].clone()
    std[16:20] = float("inf")
    stats = (stats[0], std, *stats[2:])
with flush_denormals():
    policy, rec = experiment.train_bc(cfg, args.seed, (256, 256), seed.expert_rows(), stats, "bc",
                                  CSVLogger("bc", log_dir=str(run_dir / "logs")))
print(f"held-out MSE {rec['final_val_loss']:.4g}")
env = make_env(args.task, batch_size=[args.episodes], seed=2000)
with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
    ro = env.rollout(4802, policy=policy, break_when_any_done=False)
obs, err = ro["observation"], (ro["observation"][..., :3] - ro["target"]).norm(dim=-1)
print("returns", [round(float(x)) for x in ro["next", "reward"].squeeze(-1).sum(-1)])
print("step  mean RPM  tracking error (median / max)  z (median)  max |roll, pitch, yaw|")
for t in (0, 1, 5, 10, 20, 50, 100, 200, 400, 800, 1200, 1600, 2400, 3200, 4000, 4800):
    if t < err.shape[1]:
        print(f"{t:4d}  {ro['action'][:, t].mean():8.0f}  {err[:, t].median():8.3f} / {err[:, t].max():8.3f}"
              f"  {obs[:, t, 2].median():8.2f}  {obs[:, t, 7:10].abs().max():6.2f}")
