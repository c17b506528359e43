"""Write a task's demonstrations as a D4RL-format HDF5 file (what ``--dataset file.hdf5`` reads).

    python recipes/data/export_hdf5.py --task hopper --out runs/hopper-expert.hdf5   # the paper's 25 episodes
    python recipes/data/export_hdf5.py --task pendulum --num-trajectories 5 --out runs/pendulum.hdf5

Columns: ``observations``, ``actions``, ``next_observations``, ``rewards``, ``terminals`` (the episode ended in a
terminal state) and ``timeouts`` (it was cut off): one transition per row, in episode order. Used for the
README's ``ccil-report`` example on a file, and as a template for writing your own.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402

from torchrl_ccil.suite import TASKS, load_demos  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", choices=sorted(TASKS), required=True)
p.add_argument("--out", required=True)
p.add_argument("--num-trajectories", type=int, default=None, help="default: the task's (the paper's Table 4)")
args = p.parse_args()

try:
    import h5py
except ImportError:
    raise SystemExit("writing HDF5 needs h5py: pip install 'torchrl_ccil[datasets]'") from None

td = load_demos(args.task, args.num_trajectories, allow_pickle=True).storage[:]
episode = td["episode"]
last = torch.cat([episode[1:] != episode[:-1], torch.ones(1, dtype=torch.bool)])  # each episode's last row
terminal = td["next", "terminated"].reshape(-1) & last if ("next", "terminated") in td.keys(True) else last & False
os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
with h5py.File(args.out, "w") as f:
    f["observations"] = td["observation"].numpy()
    f["actions"] = td["action"].numpy()
    f["next_observations"] = td["next", "observation"].numpy()
    f["rewards"] = td["next", "reward"].reshape(-1).numpy()
    f["terminals"] = terminal.numpy()
    f["timeouts"] = (last & ~terminal).numpy()
print(f"{args.out}: {td.batch_size[0]} transitions, {int(last.sum())} episodes ({int(terminal.sum())} terminal)")
