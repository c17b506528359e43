"""A BC training step beside other CPU-bound work: torch threads, and whether they spin or sleep while waiting.

    python benchmarks/thread_contention.py [--busy 2] [--steps 1000]

Each configuration runs in a fresh process (OMP_WAIT_POLICY only takes effect before torch starts its thread
pool): the recipe's 256×256 BC MLP, batch 512, Adam, idle and beside ``--busy`` pure-Python busy loops (nice 0).
Prints wall and CPU milliseconds per step. The recipe's choice (``recipes/bc_ccil.py``'s ``choose_threads``: one
thread per core, ``OMP_WAIT_POLICY=PASSIVE``) comes from this table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

STEP = r"""
import sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
net = torch.nn.Sequential(torch.nn.Linear(3, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
                          torch.nn.Linear(256, 1))
opt = torch.optim.Adam(net.parameters(), 1e-3)
x, y = torch.randn(512, 3), torch.randn(512, 1)
def step():
    loss = ((net(x) - y) ** 2).mean(); opt.zero_grad(); loss.backward(); opt.step()
for _ in range(50):
    step()
n = int(sys.argv[2]); t, c = time.perf_counter(), time.process_time()
for _ in range(n):
    step()
print((time.perf_counter() - t) / n * 1e3, (time.process_time() - c) / n * 1e3)
"""


def measure(threads: int, wait: str | None, steps: int) -> tuple[float, float]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if wait:
        env["OMP_WAIT_POLICY"] = wait
    out = subprocess.run([sys.executable, "-c", STEP, str(threads), str(steps)], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    return float(out[0]), float(out[1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--busy", type=int, default=2, help="busy loops beside the measured process")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    configs = [(1, None), (2, None), (2, "PASSIVE")]
    rows = []
    for busy in (0, args.busy):
        loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
        time.sleep(1 if busy else 0)
        try:
            for threads, wait in configs:
                wall, cpu = measure(threads, wait, args.steps)
                rows.append({"busy": busy, "threads": threads, "wait": wait or "torch default", "wall_ms": wall,
                             "cpu_ms": cpu})
        finally:
            for proc in loops:
                proc.kill()
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print("| beside | threads | OpenMP wait | wall ms/step | CPU ms/step |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['busy']} busy loops | {r['threads']} | {r['wait']} | {r['wall_ms']:.2f} | {r['cpu_ms']:.2f} |")


if __name__ == "__main__":
    main()
