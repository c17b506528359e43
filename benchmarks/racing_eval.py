"""Racing evaluation speed: the iTTC check's rays stopped at the hit bound vs marched 30 m (same outcomes).

    python benchmarks/racing_eval.py                     # 100 episodes, 800 steps, the expert and a wall-hugger
    python benchmarks/racing_eval.py --episodes 20 --steps 100 --json

A policy that drives beside a wall (most BC policies of the table's racing row) made every physics step scan
all 1080 beams out to 30 m for the collision check; the check only asks whether a range is below
``side + 0.005·|v·cos θ|`` (plus the LiDAR noise), so each ray now stops past that bound. This times one
evaluation (``torchrl_ccil.suite.evaluation.evaluate``, one batched env) both ways, for the expert and for the
expert pursuing a line 1.1 m right of the centerline (a wall-hugger: it crashes at varying times), after a warm-up
run, and checks that every episode's return and success are the same bit for bit.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch
from tensordict.nn import TensorDictModule

from torchrl_ccil.suite.envs import f1tenth
from torchrl_ccil.suite.evaluation import evaluate

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--episodes", type=int, default=100)
p.add_argument("--steps", type=int, default=800)
p.add_argument("--noise", type=float, default=0.003, help="the disturbance n on sensors and actuators")
p.add_argument("--json", action="store_true")
args = p.parse_args()
torch.set_num_threads(1)


class PursuitPolicy(torch.nn.Module):
    """Pure pursuit from the true pose on the centerline moved ``shift`` metres to its right."""

    def __init__(self, shift: float) -> None:
        super().__init__()
        line = f1tenth.load_track().centerline.clone()
        tangent = torch.roll(line[:, :2], -1, 0) - line[:, :2]
        right = torch.stack([tangent[:, 1], -tangent[:, 0]], -1) / tangent.norm(dim=-1, keepdim=True)
        line[:, :2] += right * shift
        self.line = line

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        a = f1tenth.pure_pursuit_action(state.reshape(-1, 7)[:, [0, 1, 4]], self.line)
        return a.reshape(*state.shape[:-1], 2)


def full_march(self, pose, beams=None, max_iter=4000, limit=None):  # the code before: no stop
    return stopped(self, pose, beams, max_iter, None)


stopped = f1tenth.Lidar.scan
evaluate(TensorDictModule(PursuitPolicy(0.0), in_keys=["state"], out_keys=["action"]), "f1tenth", episodes=2,
         max_steps=5)  # warm-up: the track, its distance transform and the noise table are built once
rows = []
for name, shift in (("expert", 0.0), ("wall-hugger (pursuing a line 1.1 m right of the centerline)", 1.1)):
    policy = TensorDictModule(PursuitPolicy(shift), in_keys=["state"], out_keys=["action"])
    results = {}
    for scan_name, scan in (("stopped rays", stopped), ("full march", full_march)):
        f1tenth.Lidar.scan = scan
        wall, cpu = time.perf_counter(), time.process_time()
        res = evaluate(policy, "f1tenth", episodes=args.episodes, seed=0, obs_noise=args.noise,
                       act_noise=args.noise, max_steps=args.steps)
        results[scan_name] = (res, time.perf_counter() - wall, time.process_time() - cpu)
    f1tenth.Lidar.scan = stopped
    (a, wall_a, cpu_a), (b, wall_b, cpu_b) = results["stopped rays"], results["full march"]
    same = torch.equal(a.returns, b.returns) and torch.equal(a.success, b.success)
    rows.append(dict(policy=name, success=a.success_rate, mean_return=a.mean, cpu_s_stopped=cpu_a,
                     cpu_s_full=cpu_b, wall_s_stopped=wall_a, wall_s_full=wall_b, speedup=cpu_b / cpu_a,
                     identical=same))

machine = f"{platform.machine()}, {torch.get_num_threads()} thread, torch {torch.__version__}"
if args.json:
    print(json.dumps(dict(machine=machine, episodes=args.episodes, steps=args.steps, noise=args.noise, rows=rows),
                     indent=1))
else:
    print(f"{args.episodes} episodes × {args.steps} steps, n = {args.noise}; {machine}")
    print("| policy | success | CPU s, rays stopped | CPU s, full march | speed-up | identical |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['policy']} | {r['success']:.0%} | {r['cpu_s_stopped']:.1f} | {r['cpu_s_full']:.1f} | "
              f"{r['speedup']:.2f}× | {'yes' if r['identical'] else 'NO'} |")
