"""Do a seed's labels contradict the demonstrations? Each label's nearest expert row, and the two actions.

    python results/table/label_conflict.py --tasks pendulum hopper walker2d coffee-pull ant --seed 40

A label is a pair (s_G, a). Behaviour cloning fits one action per state, so a label that lands on
(or next to) an expert state whose action differs is not a correction beside the data but a second
answer at the same place: BC then averages the two. For a random subset of a seed's cached labels
(``runs/table/<task>/labels/<task>_s<seed>_reg_*.pt``, the recipe's own files) this finds, in the
expert's standardized state space (per-dim std), the nearest expert row ``s_nn`` and reports:

- ``nn_over_offset``: ‖s_G − s_nn‖ / ‖s_G − s_t‖ (s_t the label's source row). Near 0: the label
  sits on another demonstration row, not beside the trajectory.
- ``nn_is_previous``: the share of labels whose nearest expert row is the source's previous step
  (the one-step backtrack's reflection ``2·s_t − s_{t+1}`` lands there when steps are regular).
- ``action_gap``: ‖a − a_nn‖ in the action's per-dim std, against ``expert_step_action_gap``, the
  same for consecutive expert steps (‖a_t − a_{t−1}‖), and ``expert_nn_action_gap`` (each expert row
  against its nearest other row outside its own step ± 1: how different the demonstrations'
  answers are at the closest place they revisit).
- ``beyond_data_p90``: the share of labels farther from every expert row than 90 % of the expert rows
  are from their nearest revisit (outside step ± 1): labels that reach where the data does not.

Writes ``results/table/label_conflict.json`` (one row per task, with the command and machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "recipes"))
import bc_ccil  # noqa: E402  (the recipe's own demonstrations: the rows the labels' source_index points at)


def nearest(query: torch.Tensor, data: torch.Tensor, chunk: int = 512, skip=None) -> tuple[torch.Tensor, ...]:
    """Index and distance of each query's nearest data row (``skip(lo, hi)``: a [hi-lo, n] mask of rows to ignore)."""
    idx, dist = [], []
    for lo in range(0, query.shape[0], chunk):
        d = torch.cdist(query[lo : lo + chunk], data)
        if skip is not None:
            d = d.masked_fill(skip(lo, lo + d.shape[0]), float("inf"))
        v, i = d.min(1)
        idx.append(i)
        dist.append(v)
    return torch.cat(idx), torch.cat(dist)


def median(x: torch.Tensor) -> float:
    return round(float(x.float().median()), 4)


def conflict(task: str, seed: int, max_labels: int) -> dict | None:
    found = sorted((ROOT / "runs" / "table" / task / "labels").glob(f"{task}_s{seed}_reg_*.pt"))
    if not found:
        print(f"{task}: no label cache for seed {seed} (run the campaign first)", flush=True)
        return None
    saved = torch.load(found[-1], weights_only=True)  # the recipe's own file: plain tensors
    labels = TensorDict.from_dict(saved["labels"], batch_size=[int(saved["rows"])])
    cfg = bc_ccil.parse_config(["--task", task, "--preset", "paper"])
    expert = bc_ccil.expert_transitions(cfg)
    if labels.shape[0] == 0:
        return {"task": task, "seed": seed, "labels": 0}
    g = torch.Generator().manual_seed(seed)
    pick = torch.randperm(labels.shape[0], generator=g)[:max_labels]
    labels = labels[pick]
    obs, act = expert["observation"].float(), expert["action"].float()
    s_mean, s_std = obs.mean(0), obs.std(0).clamp_min(1e-8)
    a_std = act.std(0).clamp_min(1e-8)
    z = (obs - s_mean) / s_std
    src = labels["ccil", "source_index"].reshape(-1).long()
    zg = (labels["observation"].float() - s_mean) / s_std
    nn, d_nn = nearest(zg, z)
    offset = (zg - z[src]).norm(dim=-1)
    a_gap = ((labels["action"].float() - act[nn]) / a_std).norm(dim=-1)
    # the previous step of the source, where it is in the same episode
    episode = expert.get("episode", torch.zeros(obs.shape[0], dtype=torch.long)).reshape(-1)
    prev = (src - 1).clamp_min(0)
    has_prev = (src > 0) & (episode[prev] == episode[src])
    # the demonstrations against themselves: consecutive steps, and the nearest row outside step ± 1
    same = episode[1:] == episode[:-1]
    step_gap = ((act[1:] - act[:-1]) / a_std).norm(dim=-1)[same]
    rows = torch.randperm(obs.shape[0], generator=g)[:max_labels]

    def own_steps(lo: int, hi: int) -> torch.Tensor:
        r = rows[lo:hi, None]
        cols = torch.arange(obs.shape[0])[None]
        return ((cols - r).abs() <= 1) & (episode[None] == episode[r])

    e_nn, e_d = nearest(z[rows], z, skip=own_steps)
    e_gap = ((act[rows] - act[e_nn]) / a_std).norm(dim=-1)
    return {
        "task": task, "seed": seed, "labels_measured": int(labels.shape[0]), "labels_cached": int(saved["rows"]),
        "technique": cfg.labels.technique, "delta": cfg.labels.delta,
        "offset_p50": median(offset), "nn_distance_p50": median(d_nn),
        "nn_over_offset_p50": median(d_nn / offset.clamp_min(1e-12)),
        "nn_is_source": round(float((nn == src).float().mean()), 4),
        "nn_is_previous": round(float(((nn == prev) & has_prev).float().mean()), 4),
        "action_gap_p50": median(a_gap),
        "expert_step_action_gap_p50": median(step_gap),
        "expert_nn_distance_p50": median(e_d), "expert_nn_action_gap_p50": median(e_gap),
        "expert_nn_distance_p90": round(float(e_d.quantile(0.9)), 4),
        "beyond_data_p90": round(float((d_nn > e_d.quantile(0.9)).float().mean()), 4),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["pendulum", "hopper", "walker2d", "coffee-pull", "ant"])
    p.add_argument("--seed", type=int, default=40)
    p.add_argument("--max-labels", type=int, default=20_000)
    args = p.parse_args()
    torch.manual_seed(0)
    out_path = ROOT / "results" / "table" / "label_conflict.json"
    out = json.loads(out_path.read_text()) if out_path.exists() else {"rows": {}}
    for task in args.tasks:
        row = conflict(task, args.seed, args.max_labels)
        if row is None:
            continue
        print(json.dumps(row), flush=True)
        out["rows"][f"{task}_s{args.seed}"] = row
        out["command"] = "python results/table/label_conflict.py " + " ".join(sys.argv[1:])
        out["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
        bc_ccil.atomic_write_json(out_path, out)


if __name__ == "__main__":
    main()
