"""Regenerate one task's expert demonstrations and report them (results/experts/<task>.json).

    python recipes/collect_demos.py --task coffee-pull
    python recipes/collect_demos.py --task hopper                  # the paper's D4RL subset (pickle, opted in here)
    python recipes/collect_demos.py --task halfcheetah --refresh true
    python recipes/collect_demos.py --all true                     # every task whose expert is available

For each task: ``load_demos`` (Collector + cache, or the reference subset), the dataset's
size and per-episode returns/success, and the expert's own evaluation over 10 noise-free
episodes (env seeds 0..9, ``torchrl_ccil.evaluation.evaluate``). ``results/experts.md``
is rebuilt from every JSON present.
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

import torch  # noqa: E402

from torchrl_ccil.data import load_demos  # noqa: E402
from torchrl_ccil.data.demos import AUTO_REFERENCE  # noqa: E402
from torchrl_ccil.envs import METAWORLD, task_spec  # noqa: E402
from torchrl_ccil.evaluation import evaluate  # noqa: E402
from torchrl_ccil.experts import NEURAL_EXPERTS, expert_weights_path, make_expert  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "experts"
# the paper's expert returns (Table 1; reference-facts §5)
PAPER_EXPERT = {"hopper": 3234.30, "walker2d": 4592.30, "ant": 3879.70, "halfcheetah": 12135.00, "coffee-pull": 4409.95,
                "button-press-topdown": 3895.82, "coffee-push": 4488.29, "drawer-close": 4329.34}
ORDER = ["pendulum", "pendulum-wall", *NEURAL_EXPERTS, *METAWORLD, "f1tenth"]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="coffee-pull")
    p.add_argument("--all", type=lambda s: s.lower() in ("1", "true", "yes"), default=False)
    p.add_argument("--num_trajectories", type=int, default=0, help="0: the paper's Table 4 count")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval_episodes", type=int, default=10)
    p.add_argument("--refresh", type=lambda s: s.lower() in ("1", "true", "yes"), default=False)
    return p.parse_args(argv)


def report(task: str, args) -> dict:
    t0 = time.perf_counter()
    rb = load_demos(task, args.num_trajectories or None, seed=args.seed, allow_pickle=True, refresh=args.refresh)
    td = rb.storage[:]
    collect_s = time.perf_counter() - t0
    episode = td["episode"].reshape(-1)
    ids, inverse = episode.unique(return_inverse=True)
    n_ep = ids.numel()
    row = {
        "task": task,
        "description": task_spec(task).description,
        "source": "the paper's D4RL expert-v2 subset" if task in AUTO_REFERENCE else "Collector + make_expert",
        "trajectories": n_ep,
        "transitions": td.batch_size[0],
        "collect_or_load_s": round(collect_s, 1),
        "command": f"python recipes/collect_demos.py --task {task}",
    }
    reward = td["next", "reward"].reshape(td.batch_size[0], -1).sum(-1)
    if reward.abs().sum() > 0:  # the reference pickles carry no rewards
        ep_ret = torch.zeros(n_ep).index_add_(0, inverse, reward)
        row.update(data_return_mean=ep_ret.mean().item(), data_return_std=ep_ret.std(unbiased=False).item())
    if ("next", "success") in td.keys(True):
        succ = torch.zeros(n_ep).index_add_(0, inverse, td["next", "success"].reshape(-1).float()) > 0
        row["data_success_rate"] = succ.float().mean().item()
    expert = make_expert(task)
    res = evaluate(expert, task, episodes=args.eval_episodes, seed=0)
    row["expert_eval"] = res.to_dict()
    if task in NEURAL_EXPERTS:
        row["expert_weights"] = str(expert_weights_path(task).relative_to(ROOT))
        row["expert_source"] = torch.load(expert_weights_path(task), weights_only=True)["meta"].get("source")
    row["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    return row


def write_table() -> None:
    rows = [json.loads(p.read_text()) for p in OUT.glob("*.json")]
    rows.sort(key=lambda r: ORDER.index(r["task"]) if r["task"] in ORDER else len(ORDER))
    lines = [
        "# Expert policies and demonstrations",
        "",
        "Produced by `python recipes/collect_demos.py --task <task>` (one JSON per task in `results/experts/`);",
        "the expert is evaluated noise-free over 10 episodes (env seeds 0..9), mean ± std of returns.",
        "Demonstrations are regenerated from the committed experts, never committed.",
        "",
        "| task | source of the demos | trajectories | transitions | demo return | demo success | expert return (10 ep.) | expert success | paper's expert |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ev = r["expert_eval"]
        demo_ret = f"{r['data_return_mean']:.1f} ± {r['data_return_std']:.1f}" if "data_return_mean" in r else "(no rewards stored)"
        demo_succ = f"{100 * r['data_success_rate']:.0f} %" if "data_success_rate" in r else "–"
        succ = f"{100 * ev['success_rate']:.0f} %" if ev.get("success_rate") is not None else "–"
        src = r["source"] + (f"; expert: {r['expert_source']}" if r.get("expert_source") else "")
        lines.append(f"| {r['task']} | {src} | {r['trajectories']} | {r['transitions']} | {demo_ret} | {demo_succ} | "
                     f"{ev['return_mean']:.1f} ± {ev['return_std']:.1f} | {succ} | {PAPER_EXPERT.get(r['task'], '–')} |")
    (ROOT / "results" / "experts.md").write_text("\n".join(lines) + "\n")


def main(args) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    tasks = ORDER if args.all else [args.task]
    for task in tasks:
        if task in NEURAL_EXPERTS and not expert_weights_path(task).exists():
            print(f"skip {task}: no expert weights yet (recipes/train_expert.py --task {task})")
            continue
        row = report(task, args)
        (OUT / f"{task}.json").write_text(json.dumps(row, indent=2))
        print(json.dumps(row))
    write_table()


if __name__ == "__main__":
    main(parse_args(sys.argv[1:]))
