"""Milliseconds per BC step as `recipes/bc_ccil.py` trains its policies: one replay-buffer sample per step
vs the recipe's block sampling (64 batches per call, the same batches).

    python benchmarks/bc_step_speed.py                     # MetaWorld's sizes (39 obs, 4 actions), 64x64 and 256x256
    python benchmarks/bc_step_speed.py --obs_dim 11 --act_dim 3 --json

One step = a batch of 512 rows from the ``TensorDictReplayBuffer``, ``BCLoss`` forward and backward, the
Adam step and the cosine schedule, on random rows (the recipe's ``train_bc``, called as the recipe calls it).
Median over ``--repeats`` runs of ``--steps`` steps; the final weights of the two ways are compared bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402

from torchrl_ccil import CCIL_MASK_KEY  # noqa: E402
from torchrl_ccil.suite import experiment  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--obs_dim", type=int, default=39)
p.add_argument("--act_dim", type=int, default=4)
p.add_argument("--rows", type=int, default=22_500)
p.add_argument("--batch_size", type=int, default=512)
p.add_argument("--hidden", nargs="+", default=["64x64", "256x256"])
p.add_argument("--steps", type=int, default=500)
p.add_argument("--repeats", type=int, default=3)
p.add_argument("--threads", type=int, default=1)
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
args = p.parse_args()
if args.quick:
    args.rows, args.steps, args.repeats, args.hidden = 2000, 20, 1, ["16x16"]
torch.set_num_threads(args.threads)

n, od, ad = args.rows, args.obs_dim, args.act_dim
gen = torch.Generator().manual_seed(0)
rows = TensorDict({"observation": torch.randn(n, od, generator=gen), "action": torch.rand(n, ad, generator=gen) * 2 - 1,
                   CCIL_MASK_KEY: torch.ones(n, dtype=torch.bool)}, [n])
split = int(0.9 * n)
data = {"train": rows[:split], "val": rows[split:]}
box = (-torch.ones(ad), torch.ones(ad))
stats = (rows["observation"].mean(0), rows["observation"].std(0), box, box)
cfg = experiment.parse_config(["--task", "pendulum", "--preset", "paper", "--no-progress"])
cfg.bc.max_steps, cfg.bc.batch_size, cfg.bc.eval_every = args.steps, args.batch_size, 10 * args.steps
logdir = tempfile.mkdtemp()
BLOCK = experiment.bc.SAMPLE_BLOCK


def train(hidden, blocks: bool):
    experiment.bc.SAMPLE_BLOCK = BLOCK if blocks else 1  # 1: the recipe's sampling before, one sample() per step
    torch.manual_seed(0)
    t0 = time.perf_counter()
    policy, _ = experiment.train_bc(cfg, 0, hidden, data, stats, "bc", CSVLogger("bench", log_dir=logdir))
    return (time.perf_counter() - t0) / args.steps, policy.state_dict()


out = []
for name in args.hidden:
    hidden = experiment.parse_width(name)
    times, identical = {False: [], True: []}, True
    for _ in range(args.repeats):  # alternated, so a change in the machine's load hits both ways alike
        (s_each, each), (s_blocks, blocked) = train(hidden, False), train(hidden, True)
        times[False].append(s_each)
        times[True].append(s_blocks)
        identical &= all(torch.equal(a, b) for a, b in zip(each.values(), blocked.values()))
    each_ms, blocks_ms = (1e3 * statistics.median(times[k]) for k in (False, True))
    out.append({"hidden": name, "ms_per_step_sample_each": each_ms, "ms_per_step_blocks": blocks_ms,
                "speedup": each_ms / blocks_ms, "identical": identical})
    print(f"{name:>8}: one sample() per step {each_ms:6.2f} ms, blocks of {BLOCK} {blocks_ms:6.2f} ms "
          f"({each_ms / blocks_ms:.2f}x), identical weights: {identical}")
machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} thread(s)"
print(f"machine: {machine}")
if args.json:
    print(json.dumps({"benchmark": "bc_step_speed", "machine": machine, "quick": args.quick, "rows": out}))
