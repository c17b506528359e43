"""Environment steps per second: raw simulator vs the evaluation path (the protocol's cost).

    python benchmarks/env_speed.py                                   # hopper, coffee-pull, f1tenth, pendulum, drone
    python benchmarks/env_speed.py --tasks hopper coffee-pull --batch 100 --steps 200 --json
    python benchmarks/env_speed.py --quick

For each task and batch size: control steps per second summed over the batch through
``make_env(..., reuse=True)`` (what ``evaluation.evaluate`` runs), with the task's expert and
with a BC-sized policy (MLP 256×256 on the observation, what the results table evaluates).
For Gymnasium and DeepMind Control tasks also, side by side: the raw single-process rate
(``gym.make`` env or dm_control suite env, ``env.step`` in a Python loop, no policy: the
simulator's own speed), and the path used before (a ``SerialEnv`` of one TorchRL env per
episode: ``GymWrapper`` / ``DMControlEnv``), with the ratio of each to the raw rate.
Environment construction is timed separately (MetaWorld's is the expensive part).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs import SerialEnv  # noqa: E402
from torchrl.modules import MLP, Actor  # noqa: E402

from torchrl_ccil.suite import make_env, task_spec  # noqa: E402
from torchrl_ccil.suite.envs.dmc import DMC_TASKS  # noqa: E402
from torchrl_ccil.suite.envs.dmc import _single as _dmc_single  # noqa: E402
from torchrl_ccil.suite.envs.gym_tasks import LOCOMOTION, METAWORLD, _make_gymnasium, _make_single  # noqa: E402
from torchrl_ccil.suite.experts import make_expert  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--tasks", nargs="+", default=["hopper", "coffee-pull", "f1tenth", "pendulum", "drone-hover"])
p.add_argument("--batch", type=int, nargs="+", default=[100])
p.add_argument("--steps", type=int, default=200)
p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
p.add_argument("--no-serial", action="store_true", help="skip the old SerialEnv path (slow to build for MetaWorld)")
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
args = p.parse_args()
if args.threads:
    torch.set_num_threads(args.threads)
if args.quick:
    args.steps, args.batch, args.tasks = 5, [4], ["hopper", "pendulum"]
THREADS = torch.get_num_threads()


def bc_policy(env) -> Actor:
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.full_action_spec["action"].shape[-1]
    return Actor(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[256, 256]), in_keys=["observation"])


def rate_of(env, policy, batch: int, steps: int) -> float:
    with torch.no_grad():
        env.rollout(3, policy=policy, break_when_any_done=False)  # warm-up
        t0 = time.perf_counter()
        env.rollout(steps, policy=policy, break_when_any_done=False)
    return batch * steps / (time.perf_counter() - t0)


def raw_rate(task: str, steps: int) -> float:
    """The simulator's own single-env rate: gymnasium's ``env.step`` or dm_control's, zero actions, no policy."""
    if task in DMC_TASKS:
        env = _dmc_single(task).base_env._env
        env.reset()
        action = np.zeros(env.action_spec().shape)
        t0 = time.perf_counter()
        for _ in range(steps):
            if env.step(action).last():
                env.reset()
        return steps / (time.perf_counter() - t0)
    env = _make_gymnasium(task, 0)
    env.reset(seed=0)
    action = env.action_space.sample() * 0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def serial_env(task: str, b: int) -> SerialEnv:
    """The path used before: a ``SerialEnv`` of b single TorchRL envs."""
    if task in DMC_TASKS:
        return SerialEnv(b, lambda: _dmc_single(task))
    return SerialEnv(b, [(lambda k=k: _make_single(task, k, "cpu")) for k in range(b)])


rows = []
for task in args.tasks:
    spec = task_spec(task)
    gym_task = task in LOCOMOTION or task in METAWORLD or task in DMC_TASKS  # a raw simulator to compare with
    raw = raw_rate(task, max(args.steps * 10, 50)) if gym_task else None
    for b in args.batch:
        t0 = time.perf_counter()
        env = make_env(task, batch_size=[b], seed=0, reuse=True)
        build = time.perf_counter() - t0
        try:
            expert = make_expert(task)
        except FileNotFoundError:  # an expert not trained yet: the BC-sized policy is what evaluation runs
            expert = None
        row = {"task": task, "batch": b, "build_s": build,
               "expert_steps_per_s": None if expert is None else rate_of(env, expert, b, args.steps),
               "bc_steps_per_s": rate_of(env, bc_policy(env), b, args.steps)}
        row["eval_100_episodes_s"] = 100 * spec.max_steps / row["bc_steps_per_s"]
        if gym_task:
            row["raw_steps_per_s"] = raw
            row["bc_vs_raw"] = row["bc_steps_per_s"] / raw
            if not args.no_serial:
                t0 = time.perf_counter()
                serial = serial_env(task, b)
                row["serial_build_s"] = time.perf_counter() - t0
                row["serial_bc_steps_per_s"] = rate_of(serial, bc_policy(env), b, max(args.steps // 4, 3))
                row["serial_vs_raw"] = row["serial_bc_steps_per_s"] / raw
                serial.close()
        rows.append(row)
        extra = ""
        if gym_task:
            extra = f"; raw {raw:,.0f}/s → BC path {row['bc_vs_raw']:.2f}× raw"
            if "serial_vs_raw" in row:
                extra += f" (SerialEnv before: {row['serial_vs_raw']:.2f}×, built in {row['serial_build_s']:.1f}s)"
        shown = "not trained" if expert is None else f"{row['expert_steps_per_s']:9,.0f} steps/s"
        print(f"{task:12s} batch {b:4d}: expert {shown}, BC policy "
              f"{row['bc_steps_per_s']:9,.0f} steps/s, built in {build:.1f}s{extra}; "
              f"100 episodes ≈ {row['eval_100_episodes_s']:,.0f} s", flush=True)
machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {THREADS} torch threads"
print(f"machine: {machine}")
if args.json:
    print(json.dumps({"benchmark": "env_speed", "machine": machine, "quick": args.quick, "rows": rows}))
