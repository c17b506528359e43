"""How many of the campaign's accepted labels lie outside the env's observation box (CCILAugment's state_bounds).

    python recipes/analysis/label_feasibility.py                 # every label file in runs/table/<task>/labels/

Each label file holds one seed's accepted labels (``recipes/bc_ccil.py``'s cache); a label is outside when any
observation dim leaves ``make_env(task).observation_spec["observation"]``'s box. Prints one line per file: the
labels, the share outside and the dims where it happens.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil.suite import make_env  # noqa: E402
from torchrl_ccil.suite.table import task_of  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
boxes: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
for path in sorted((ROOT / "runs" / "table").glob("*/labels/*.pt")):
    task = task_of(path.parent.parent.name)  # a variant row's labels are its task's
    labels = torch.load(path, weights_only=True)["labels"]  # our own cache file: plain tensors
    if "observation" not in labels:  # a seed whose every label was rejected
        print(f"{path.name}: 0 labels")
        continue
    if task not in boxes:
        space = make_env(task).observation_spec["observation"].space
        boxes[task] = (space.low, space.high)
    low, high = boxes[task]
    obs = labels["observation"]
    outside = (obs < low) | (obs > high)
    dims = torch.nonzero(outside.any(0)).flatten().tolist()
    print(f"{path.name}: {obs.shape[0]} labels, {100 * outside.any(-1).float().mean().item():.2f} % outside the "
          f"observation box, dims {dims}")
