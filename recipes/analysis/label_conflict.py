"""Do a seed's labels contradict the demonstrations? Each label's nearest expert row, and the two actions.

    python recipes/analysis/label_conflict.py --tasks pendulum hopper walker2d coffee-pull ant --seed 40

A label is a pair (s_G, a). Behaviour cloning fits one action per state, so a label that lands on
(or next to) demonstration states and gives the action they already give there is more of the same
data; one is worth something where it reaches states the demonstrations do not cover, or answers
differently where they do. For a random subset of a seed's cached labels
(``runs/table/<task>/labels/<task>_s<seed>_reg_*.pt``, the recipe's own files) this prints
:func:`torchrl_ccil.labels.label_novelty` against the recipe's demonstrations: the labels' distance to
their nearest demonstration row and the action gap there, beside the same for the demonstrations
against themselves (each row's nearest row outside its own step ± 1), in standardized units.

Writes ``results/table/label_conflict.json`` (one row per task, with the command and machine).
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

ROOT = Path(__file__).resolve().parents[2]
from torchrl_ccil.labels import label_novelty  # noqa: E402
from torchrl_ccil.suite import experiment  # noqa: E402
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402


def conflict(task: str, seed: int, max_labels: int) -> dict | None:
    found = sorted((ROOT / "runs" / "table" / task / "labels").glob(f"{task}_s{seed}_reg_*.pt"))
    if not found:
        print(f"{task}: no label cache for seed {seed} (run the campaign first)", flush=True)
        return None
    saved = torch.load(found[-1], weights_only=True)  # the recipe's own file: plain tensors
    labels = TensorDict.from_dict(saved["labels"], batch_size=[int(saved["rows"])])
    cfg = experiment.parse_config(["--task", task, "--preset", "paper"])
    expert = experiment.expert_transitions(cfg)
    novelty = label_novelty(labels, expert, max_labels=max_labels, seed=seed)
    return {"task": task, "seed": seed, "labels_cached": int(saved["rows"]), "technique": cfg.labels.technique,
            "delta": cfg.labels.delta, **{k: round(v, 4) if isinstance(v, float) else v
                                          for k, v in novelty.to_dict().items()}}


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
        # the command that measures every row the file holds, one per seed (rows measured apart give the same
        # numbers: each row's draws are seeded by its seed alone)
        rows = list(out["rows"].values())
        commands = [f"python recipes/analysis/label_conflict.py --tasks "
                    f"{' '.join(dict.fromkeys(r['task'] for r in rows if r['seed'] == s))} --seed {s}"
                    for s in sorted({r["seed"] for r in rows})]
        out["command"] = commands[0] if len(commands) == 1 else commands
        out["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
        atomic_write_json(out_path, out)


if __name__ == "__main__":
    main()
