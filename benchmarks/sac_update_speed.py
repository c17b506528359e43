"""Seconds per SAC gradient update as `recipes/train_expert.py` runs it: foreach vs fused Adam.

    python benchmarks/sac_update_speed.py                      # Ant's sizes (27 obs, 8 actions), 1 and 2 threads
    python benchmarks/sac_update_speed.py --obs_dim 17 --act_dim 6 --threads 1 --json

One update = ``SACLoss`` forward on a batch of 256, backward, the three Adam steps and the
target ``SoftUpdate``, on random transitions (no env: the update is the recipe's cost per
frame at UTD 1). Median over ``--repeats`` blocks of ``--updates`` updates after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.data import Bounded  # noqa: E402
from torchrl.objectives import SACLoss, SoftUpdate  # noqa: E402

from torchrl_ccil.suite.experts.sac import make_qvalue, make_sac_actor  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--obs_dim", type=int, default=27)
p.add_argument("--act_dim", type=int, default=8)
p.add_argument("--batch_size", type=int, default=256)
p.add_argument("--hidden_sizes", type=int, nargs="+", default=[256, 256])
p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
p.add_argument("--updates", type=int, default=100)
p.add_argument("--repeats", type=int, default=3)
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
args = p.parse_args()
if args.quick:
    args.updates, args.repeats, args.hidden_sizes, args.threads = 3, 1, [16, 16], [1]


def update_step(fused: bool):
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, shape=(args.act_dim,))
    actor = make_sac_actor(args.obs_dim, args.act_dim, args.hidden_sizes)
    loss = SACLoss(actor, make_qvalue(args.obs_dim, args.act_dim, args.hidden_sizes), num_qvalue_nets=2,
                   loss_function="l2", delay_qvalue=True, alpha_init=1.0, action_spec=spec)
    loss.make_value_estimator(gamma=0.99)
    target = SoftUpdate(loss, tau=0.005)
    opts = [torch.optim.Adam(list(loss.actor_network_params.flatten_keys().values()), lr=3e-4, fused=fused),
            torch.optim.Adam(list(loss.qvalue_network_params.flatten_keys().values()), lr=3e-4, fused=fused),
            torch.optim.Adam([loss.log_alpha], lr=3e-4)]
    b = args.batch_size
    flags = {k: torch.zeros(b, 1, dtype=torch.bool) for k in ("done", "terminated", "truncated")}
    nxt = {"observation": torch.randn(b, args.obs_dim), "reward": torch.randn(b, 1), **flags}
    batch = TensorDict({"observation": torch.randn(b, args.obs_dim), "action": torch.rand(b, args.act_dim) * 2 - 1,
                        "next": nxt}, [b])

    def step():
        out = loss(batch)
        for o in opts:
            o.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        for o in opts:
            o.step()
        target.step()

    return step


rows = []
for threads in args.threads:
    torch.set_num_threads(threads)
    for fused in (False, True):
        step = update_step(fused)
        for _ in range(max(3, args.updates // 10)):  # warm-up
            step()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for _ in range(args.updates):
                step()
            times.append((time.perf_counter() - t0) / args.updates)
        ms = 1e3 * statistics.median(times)
        rows.append({"threads": threads, "adam": "fused" if fused else "foreach", "ms_per_update": ms,
                     "updates_per_s": 1e3 / ms})
        print(f"{threads} thread(s), {rows[-1]['adam']:7s} Adam: {ms:6.2f} ms/update ({1e3 / ms:5.1f} updates/s)")
machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
print(f"machine: {machine}")
if args.json:
    print(json.dumps({"benchmark": "sac_update_speed", "machine": machine, "quick": args.quick, "rows": rows}))
