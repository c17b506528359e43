"""Environment steps per second, single and batched (the evaluation protocol's cost).

    python benchmarks/env_speed.py                       # f1tenth and pendulum, batch 1 and 100
    python benchmarks/env_speed.py --tasks f1tenth --batch 1 100 --steps 100 --json

Each task runs its expert (the racing expert reads the true state, the others the
observation) for ``--steps`` control steps after a short warm-up; reported: control
steps per second summed over the batch, and for f1tenth also physics steps (×5) and the
time a 100-episode evaluation takes at that rate.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil.envs import make_env, task_spec  # noqa: E402
from torchrl_ccil.experts import make_expert  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--tasks", nargs="+", default=["f1tenth", "pendulum"])
p.add_argument("--batch", type=int, nargs="+", default=[1, 100])
p.add_argument("--steps", type=int, default=100)
p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
args = p.parse_args()
if args.threads:
    torch.set_num_threads(args.threads)
if args.quick:
    args.steps, args.batch = 5, [1, 4]
rows = []
for task in args.tasks:
    expert = make_expert(task)
    for b in args.batch:
        env = make_env(task, batch_size=[b] if b > 1 else [], seed=0)
        env.rollout(3, policy=expert)  # warm-up
        t0 = time.perf_counter()
        env.rollout(args.steps, policy=expert, break_when_any_done=False)
        dt = time.perf_counter() - t0
        rate = b * args.steps / dt
        row = {"task": task, "batch": b, "steps_per_s": rate, "seconds": dt,
               "eval_100_episodes_s": 100 * task_spec(task).max_steps / rate}
        if task == "f1tenth":
            row["physics_steps_per_s"] = 5 * rate
        rows.append(row)
        print(f"{task:10s} batch {b:4d}: {rate:10,.0f} control steps/s "
              f"(100 episodes ≈ {row['eval_100_episodes_s']:,.0f} s)")
machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
print(f"machine: {machine}")
if args.json:
    print(json.dumps({"benchmark": "env_speed", "machine": machine, "quick": args.quick, "rows": rows}))
