"""Does BC's action head fit the expert? The recipe's BC with each head, on a development seed.

    nice -n 10 python recipes/analysis/bc_head_check.py --task drone-hover    # results/table/<task>/bc_head.json

Why it exists: on the drone tasks the action spec's box is [0, MAX_RPM] while the expert's RPMs
stay within a few per cent of hover, and BC with the recipe's default head (tanh into the box)
failed to fit the demonstrations at all. For each head (``tanh``: the env's box; ``tanh_data``:
the demonstrations' own range, d3rlpy's MinMaxActionScaler) this trains the recipe's
``train_bc`` (``bc`` method, 256×256, ``--steps`` steps) on the development seed's split,
reports the held-out MSE (also by the row's step within its episode), the policy's action on a
demonstration's first row (the drone's
last-RPM inputs are zero there), and the return and success of ``--episodes`` noise-free
episodes (the suite's ``evaluate``) on reset seeds far from the evaluation seeds' (seed 40–49
evaluations use 50,000–59,999). Nothing here touches an evaluation seed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
ROOT = Path(__file__).resolve().parents[2]

import torch  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402

from torchrl_ccil.suite import (
    evaluate,  # noqa: E402
    experiment,  # noqa: E402
)
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="drone-hover")
p.add_argument("--seed", type=int, default=1, help="a development seed (never 40-49)")
p.add_argument("--steps", type=int, default=10_000)
p.add_argument("--episodes", type=int, default=10)
p.add_argument("--heads", nargs="+", default=["tanh", "tanh_data"])
p.add_argument("--losses", nargs="+", default=["l2"], help="BCLoss loss functions, each tried with every head")
p.add_argument("--obs-clips", type=float, nargs="+", default=[0.0],
               help="bc.obs_clip values (standardized-input clip, 0: none), each tried with every head and loss")
p.add_argument("--out", default="", help="default: results/table/<task>/bc_head.json")
p.add_argument("--threads", type=int, default=1)
args = p.parse_args()
if 40 <= args.seed <= 49:
    raise SystemExit("seeds 40-49 are the evaluation seeds: use a development seed")
torch.set_num_threads(args.threads)

run_dir = ROOT / "runs" / "bc_head" / args.task
base = experiment.parse_config(["--task", args.task, "--preset", "paper"])
expert = experiment.expert_transitions(base)
episode = expert["episode"].reshape(-1)
index = torch.arange(episode.numel())
starts = torch.cat([torch.ones(1, dtype=torch.bool), episode[1:] != episode[:-1]])
step_in_episode = index - torch.cummax(torch.where(starts, index, torch.zeros_like(index)), 0).values
rows = []
for head, loss, clip in [(h, lo, c) for h in args.heads for lo in args.losses for c in args.obs_clips]:
    cfg = experiment.parse_config(["--task", args.task, "--preset", "paper", "--bc.head", head, "--bc.loss", loss,
                               "--bc.max-steps", str(args.steps), "--bc.obs-clip", str(clip)])
    seed = experiment.Seed(cfg, args.seed, expert, run_dir, run_dir)
    t0 = time.perf_counter()
    policy, rec = experiment.train_bc(cfg, args.seed, (256, 256), seed.expert_rows(), seed.obs_stats, "bc",
                                  CSVLogger(f"bc_{head}_{loss}_clip{clip:g}", log_dir=str(run_dir / "logs")))
    seconds = time.perf_counter() - t0
    # noise-free episodes on reset seeds 1000·(1 + s) + [0, episodes): far from the evaluation seeds' 50,000+
    res = evaluate(policy, args.task, episodes=args.episodes, seed=1000 * (1 + args.seed))
    with torch.no_grad():
        first_action = policy(expert[0:1].select("observation"))["action"][0]  # a demonstration's first row
        # where the held-out error sits: by the row's step within its episode (rows are stored episode by episode)
        err = ((policy(expert.select("observation"))["action"] - expert["action"]) ** 2).mean(-1)
    by_step = {}
    for name, lo, hi in (("0", 0, 1), ("1-9", 1, 10), ("10-49", 10, 50), ("50-239", 50, 240), ("240+", 240, 10**9)):
        m = seed.is_val & (step_in_episode >= lo) & (step_in_episode < hi)
        by_step[name] = {"rows": int(m.sum()), "mse": float(err[m].mean()) if m.any() else None,
                         "share": float(err[m].sum() / err[seed.is_val].sum())}
    row = {"head": head, "loss": loss, "obs_clip": clip, "steps": args.steps, "bc_seconds": round(seconds, 1),
           "heldout_mse": rec["final_val_loss"], "action_variance": float(expert["action"].var(0).mean()),
           "first_row_action": first_action.tolist(), "first_row_expert_action": expert["action"][0].tolist(),
           "heldout_mse_by_step": by_step,
           "returns": res.returns.tolist(), "return_mean": float(res.returns.mean()),
           "success_rate": res.to_dict().get("success_rate")}
    rows.append(row)
    print(f"{head:10s} {loss:9s} clip {clip:g} held-out MSE {row['heldout_mse']:12.4g} "
          f"(action variance {row['action_variance']:.4g})  "
          f"return {row['return_mean']:14.1f}  success {row['success_rate']}  first action "
          f"{[round(x, 3) for x in row['first_row_action']]}", flush=True)
expert_ret = json.loads((ROOT / "results" / "experts" / f"{args.task}.json").read_text())["expert_eval"]
atomic_write_json(Path(args.out) if args.out else ROOT / "results" / "table" / args.task / "bc_head.json",
                  {"task": args.task, "seed": args.seed, "rows": rows, "expert_eval": expert_ret,
                   "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
                   "command": "python recipes/analysis/bc_head_check.py " + " ".join(sys.argv[1:])})
