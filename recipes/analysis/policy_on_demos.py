"""Do the labels pull a trained policy off the expert's own actions? Each cell's policy on the demonstrations.

    python recipes/analysis/policy_on_demos.py --task pendulum-wall --seeds 40 41 42 43

A CCIL policy trains on the demonstrations plus its labels; where the labels outnumber the demonstrations (the
wall pendulum: ~4.3 million labels beside 250,000 rows), the fit can trade accuracy on the expert's states for
the labels'. For each cell of a row (``results/table/<task>/cells/``) whose trained policy is still in the
campaign's run directory (``runs/table/<task>/bc/<task>_s<seed>_<method>_<width>_*.pt``, the recipe's own resume
file, the finished policy), this measures the policy's action error on every demonstration row (root mean
square, in units of the action box's half-width) and, for ``ccil``, on a sample of its seed's cached labels
(``runs/table/<task>/labels/``), with how far the labels' actions are from their source rows' expert actions
(where that is ~0 the labels are the ``ccil-states`` control's rows), beside the cell's success rate and return at
the row's headline level. Nothing is trained or simulated: forward passes only, seconds a row.

Writes ``results/table/<task>/policy_on_demos.json`` (the command and machine with it); a cell whose policy is not
on this machine keeps the row that file already holds for it, while that row is still the cell's (``kept_row``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_ccil.suite import experiment  # noqa: E402
from torchrl_ccil.suite.experiment.policy import make_policy  # noqa: E402
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TABLE = ROOT / "results" / "table"


def policy_of(task: str, seed: int, method: str, width: list[int], obs_clip: float = 0.0):
    """The finished policy of a cell, rebuilt from its resume file, or None.

    The state dict holds every buffer (standardization, the tanh head's box) but not ``obs_clip``, a plain
    attribute: pass the row's ``bc.obs_clip``."""
    name = f"{task}_s{seed}_{method}_{'x'.join(map(str, width))}_"
    found = [p for p in (ROOT / "runs" / "table" / task / "bc").glob(name + "*.pt")]
    states = [torch.load(p, weights_only=True, map_location="cpu") for p in sorted(found, key=os.path.getmtime)]
    states = [s for s in states if s.get("done")]
    if not states:
        return None
    sd = states[-1]["policy"]  # the newest finished one: the cell's (older files belong to replaced configs)
    obs_dim = sd["module.0.mean"].numel()
    last = max((k for k in sd if k.startswith("module.1.") and k.endswith(".bias")), key=lambda k: int(k.split(".")[2]))
    act_dim = sd[last].numel()  # the MLP's last layer
    head = "tanh" if "module.2.low" in sd else "none"
    box = (sd["module.2.low"], sd["module.2.high"]) if head == "tanh" else (torch.zeros(act_dim), torch.ones(act_dim))
    policy = make_policy(torch.zeros(obs_dim), torch.ones(obs_dim), box, width, head, obs_clip)
    policy.load_state_dict(sd)
    return policy.eval()


def kept_row(earlier: dict, cell: dict, level: str | None) -> dict | None:
    """The row measured earlier for this cell, where it is still this cell's: same seed, method, width and
    headline return (a cell re-run on other inputs gets no stale row); else None."""
    old = earlier.get((cell["seed"], cell["method"]))
    if old is None or old["width"] != cell["bc"]["hidden"]:
        return None
    if level is not None and old.get("return") != round(cell["eval"][level]["return_mean"], 1):
        return None
    return old


def rms(policy, obs: torch.Tensor, act: torch.Tensor, half: torch.Tensor) -> float:
    with torch.no_grad():
        pred = torch.cat([policy(TensorDict(observation=o, batch_size=[o.shape[0]]))["action"]
                          for o in obs.split(65536)])
    return float((((pred - act) / half) ** 2).mean().sqrt())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[40, 41, 42, 43, 44])
    p.add_argument("--max-labels", type=int, default=200_000, help="labels sampled per seed (all where fewer)")
    args = p.parse_args()
    torch.set_num_threads(1)
    task = args.task
    verdicts = json.loads((TABLE / "verdicts.json").read_text())
    level = verdicts[task]["n"] if task in verdicts else None
    cfg = experiment.parse_config(["--task", task, "--preset", "paper"])
    expert = experiment.expert_transitions(cfg)
    obs, act = expert["observation"].float(), expert["action"].float()
    digest = experiment.demos_digest(expert)
    out = TABLE / task / "policy_on_demos.json"
    # a cell whose policy lives on another machine keeps the row measured there, if it is still that cell's
    # (same seed, method, width and headline result): re-running on a new seed must not erase the old seeds
    earlier = {(r["seed"], r["method"]): r for r in json.loads(out.read_text())["rows"]} if out.exists() else {}
    rows, kept = [], 0
    for path in sorted((TABLE / task / "cells").glob(f"{task}_s*.json")):
        cell = json.loads(path.read_text())
        if cell["seed"] not in args.seeds:
            continue
        if cell.get("demos", digest) != digest:  # cells from before the digest was recorded: the row's check
            raise SystemExit(f"{path.name} was trained on other demonstrations than these ({cell['demos']})")
        policy = policy_of(task, cell["seed"], cell["method"], cell["bc"]["hidden"], cfg.bc.obs_clip)
        if policy is None:
            old = kept_row(earlier, cell, level)
            if old is not None:
                rows.append(old)
                kept += 1
                print(f"{path.name}: no finished policy here; kept the row measured earlier", flush=True)
            else:
                print(f"{path.name}: no finished policy in runs/table/{task}/bc (run on another machine?)",
                      flush=True)
            continue
        if len(policy.module) > 2:  # the tanh head's box
            low, high = policy.module[2].low, policy.module[2].high
        else:  # an unbounded head: the demonstrations' range
            low, high = act.min(0).values, act.max(0).values
        half = ((high - low) / 2).clamp_min(1e-6)
        row = {"seed": cell["seed"], "method": cell["method"], "width": cell["bc"]["hidden"],
               "train_rows": cell["bc"].get("train_rows"), "demo_rows": int(obs.shape[0]),
               "rms_on_demos": round(rms(policy, obs, act, half), 5)}
        if level is not None:
            ev = cell["eval"][level]
            row |= {"level": level, "return": round(ev["return_mean"], 1), "success": ev.get("success_rate")}
        if cell["method"] == "ccil":
            found = sorted((ROOT / "runs" / "table" / task / "labels").glob(f"{task}_s{cell['seed']}_reg_*.pt"),
                           key=os.path.getmtime)
            if found:
                saved = torch.load(found[-1], weights_only=True)
                labels = TensorDict.from_dict(saved["labels"], batch_size=[int(saved["rows"])])
                g = torch.Generator().manual_seed(cell["seed"])
                pick = torch.randperm(labels.shape[0], generator=g)[: args.max_labels]
                sub = labels[pick]
                row["rms_on_labels"] = round(rms(policy, sub["observation"].float(), sub["action"].float(), half), 5)
                row["labels_sampled"] = int(pick.numel())
                # how far a label's action is from its source row's expert action: where it is ~0 the labels
                # are the ccil-states control's rows (label states, the expert's action) to that precision
                src = labels["ccil", "source_index"]
                shift = (labels["action"].float() - act[src]) / half
                row["labels_per_demo_row"] = round(labels.shape[0] / obs.shape[0], 2)
                row["label_action_shift_rms"] = float(f"{float(shift.pow(2).mean().sqrt()):.4g}")
                offset = (labels["observation"] - obs[src]).norm(dim=-1).mean()
                row["label_state_offset_mean"] = float(f"{float(offset):.4g}")
        print(json.dumps(row), flush=True)
        rows.append(row)
    seeds = " ".join(map(str, args.seeds))
    if kept:
        print(f"{kept} rows kept from the earlier measurement (their policies are not on this machine)")
    atomic_write_json(out, {
        "question": "does training on the labels pull the policy off the expert's own actions?",
        "command": f"python recipes/analysis/policy_on_demos.py --task {task} --seeds {seeds}",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
        "units": "root mean square action error ÷ the action box's half-width", "level": level, "rows": rows})


if __name__ == "__main__":
    main()
