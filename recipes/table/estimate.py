"""Measure what one seed of each task costs on this machine, and extrapolate the campaign.

    nice -n 10 python recipes/table/estimate.py                 # every task, one thread
    python recipes/table/estimate.py --tasks hopper drone-hover

Per task, with the task's own config (recipes/configs/<task>.json, --preset paper): the time
of dynamics minibatches (the task's model, Lipschitz option and batch size), of BC steps
(64×64 and 256×256, batch 512), and of evaluation steps (batch 100, a 256×256 BC policy);
each is timed over a short window after a warm-up and multiplied out to the protocol
(epochs × minibatches per epoch, ``bc.max_steps`` per method, 100 episodes × noise levels
× methods, the width selection on the development seed). An upper bound: dynamics
training usually stops early on its validation error. Written to
``results/table/estimate.json``, which ``summarize.py`` puts in the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from torchrl.modules import MLP, Actor  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
HERE = ROOT / "results" / "table"  # where estimate.json lands, beside the cells
from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics  # noqa: E402
from torchrl_ccil.suite import (  # noqa: E402
    experiment,  # noqa: E402
    load_demos,  # noqa: E402
    make_env,
    task_spec,
)
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402
from torchrl_ccil.suite.table import REST, TABLE1  # noqa: E402


def timed(fn, warmup=1):
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def measure(task: str, dyn_batches: int, bc_steps: int, eval_steps: int) -> dict:
    cfg = experiment.parse_config(["--task", task, "--preset", "paper"])
    rb = load_demos(task, cfg.num_trajectories or None, seed=cfg.demo_seed, allow_pickle=True, progress=False)
    data = rb.storage[: len(rb.storage)]
    n = data.shape[0]
    # dynamics: a fit of ~dyn_batches minibatches on a slice, per-minibatch time
    rows = min(n, cfg.dynamics.batch_size * dyn_batches)
    sub = data[torch.randperm(n, generator=torch.Generator().manual_seed(0))[:rows]]
    dcfg = DynamicsConfig(**{**{k: v for k, v in vars(cfg.dynamics).items()}, "epochs": 2, "progress": False,
                             "val_fraction": 0.0})
    t_fit = timed(lambda: fit_dynamics(sub, dcfg), warmup=0)
    batches_measured = 2 * max(rows // cfg.dynamics.batch_size, 1)
    t_batch = t_fit / batches_measured
    per_epoch = max(n // cfg.dynamics.batch_size, 1)
    dyn_s = cfg.dynamics.epochs * per_epoch * t_batch
    fits = 1 + ("ccil-unreg" in cfg.methods)
    # BC: per-step time per width
    obs, act = data["observation"], data["action"]
    bc_ms = {}
    for width in ("64x64", "256x256"):
        policy = Actor(MLP(in_features=obs.shape[-1], out_features=act.shape[-1],
                           num_cells=list(experiment.parse_width(width))), in_keys=["observation"])
        opt = torch.optim.Adam(policy.parameters(), lr=1e-3)

        def steps():
            for _ in range(bc_steps):
                i = torch.randint(0, n, (cfg.bc.batch_size,))
                loss = ((policy(data[i].select("observation"))["action"] - act[i]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()

        bc_ms[width] = 1000 * timed(steps) / bc_steps
    # evaluation: batch 100, a 256×256 policy, env steps per second
    env = make_env(task, batch_size=[100], seed=0, reuse=True)
    pol = Actor(MLP(in_features=obs.shape[-1], out_features=act.shape[-1], num_cells=[256, 256]),
                in_keys=["observation"])
    with torch.no_grad():
        rate = 100 * eval_steps / timed(lambda: env.rollout(eval_steps, pol, break_when_any_done=False))
    T, levels, methods = task_spec(task).max_steps, len(cfg.eval.noise), len(cfg.methods)
    eval_cell = levels * 100 * T / rate
    bc_cell = cfg.bc.max_steps * bc_ms["256x256"] / 1000
    seed_s = fits * dyn_s + methods * (bc_cell + eval_cell)
    select_s = fits * dyn_s + methods * sum(cfg.bc.max_steps * bc_ms[w] / 1000 + levels * cfg.eval.select_episodes
                                            * T / rate for w in cfg.bc.hidden_candidates)
    return {
        "task": task, "transitions": n, "dyn_s_per_minibatch": t_batch, "dyn_s_per_seed_upper": fits * dyn_s,
        "bc_ms_per_step": bc_ms, "eval_steps_per_s": rate, "eval_s_per_cell": eval_cell, "bc_s_per_cell": bc_cell,
        "methods": methods, "seed_s": seed_s, "selection_s": select_s, "campaign_s": 10 * seed_s + select_s,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TABLE1 + REST))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--dyn-batches", type=int, default=20)
    p.add_argument("--bc-steps", type=int, default=200)
    p.add_argument("--eval-steps", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out_path = HERE / "estimate.json"
    out = json.loads(out_path.read_text()) if out_path.exists() else {"rows": {}}
    for task in args.tasks:
        t0 = time.perf_counter()
        row = measure(task, args.dyn_batches, args.bc_steps, args.eval_steps)
        # each row says how loaded the machine was when it was measured (rows are added across sessions)
        row["load_1min"] = round(os.getloadavg()[0], 2)
        row["date"] = time.strftime("%Y-%m-%d")
        out["rows"][task] = row
        out["machine"] = (f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                          f"{args.threads} thread(s), measured while the campaign ran beside it (upper bounds; "
                          f"each row's 1-minute load average in estimate.json)")
        out["command"] = "nice -n 10 python recipes/table/estimate.py [--tasks T ...]"
        atomic_write_json(out_path, out)
        print(f"{task:22s} {row['transitions']:7d} rows: seed {row['seed_s'] / 60:6.1f} min "
              f"(dynamics ≤ {row['dyn_s_per_seed_upper'] / 60:.1f}, BC {row['bc_s_per_cell']:.0f} s/cell, "
              f"eval {row['eval_s_per_cell']:.0f} s/cell at {row['eval_steps_per_s']:,.0f} steps/s); "
              f"10 seeds + selection ≈ {row['campaign_s'] / 3600:.1f} h  [{time.perf_counter() - t0:.0f}s]", flush=True)


if __name__ == "__main__":
    main()
