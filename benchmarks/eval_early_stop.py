"""What stopping an evaluation once every episode has ended saves, and that it measures the same.

    python benchmarks/eval_early_stop.py            # f1tenth crash, hopper falls, hopper expert, pendulum expert
    python benchmarks/eval_early_stop.py --quick    # hopper falls and the pendulum only
    python benchmarks/eval_early_stop.py --json     # last line: one JSON object

``evaluate`` used to run TorchRL's non-stop rollout for the task's whole ``max_steps`` even where every
episode had ended (ended envs are reset and their further steps ignored): a racing policy that crashes
at once paid all 800 control steps. It now runs :func:`torchrl_ccil.suite.evaluation.rollout_first_episodes`,
the same steps cut short once every env has been done. Each case times both on the same policy, seed and
batch, and checks that the cut rollout is the full one's prefix bit for bit (NaNs of invalid observations
included) and that the returns and success flags are equal.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_ccil.suite import make_env, make_expert, task_spec
from torchrl_ccil.suite.evaluation import evaluate, rollout_first_episodes

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--threads", type=int, default=1)
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
args = p.parse_args()
torch.set_num_threads(args.threads)


def constant(action):
    value = torch.tensor(action)
    return lambda td: td.set("action", torch.zeros(td.shape + value.shape) + value)


CASES = [  # (name, task, policy, episodes, seed, in the quick run)
    ("f1tenth, full throttle (crashes)", "f1tenth", lambda: constant([0.0, 8.0]), 2, 0, False),
    ("hopper, full torque (falls)", "hopper", lambda: constant([1.0, 1.0, 1.0]), 5, 3, True),
    ("hopper, expert (stays up)", "hopper", lambda: make_expert("hopper"), 3, 3, False),
    ("pendulum, expert (never ends early)", "pendulum", lambda: make_expert("pendulum"), 4, 0, True),
]
CASES = [case[:5] for case in CASES if case[5] or not args.quick]


def prefix_equal(full, cut) -> bool:
    part = full[..., : cut.shape[-1]]
    if set(part.keys(True, True)) != set(cut.keys(True, True)):
        return False
    try:  # bit for bit, NaN where NaN
        for k in cut.keys(True, True):
            torch.testing.assert_close(part.get(k), cut.get(k), rtol=0, atol=0, equal_nan=True)
    except AssertionError:
        return False
    return True


rows = []
for name, task, make_policy, episodes, seed in CASES:
    policy, steps = make_policy(), task_spec(task).max_steps
    make_env(task, batch_size=[episodes], seed=seed, reuse=True)  # build the simulators outside the timings
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        env = make_env(task, batch_size=[episodes], seed=seed, reuse=True)
        t = time.perf_counter()
        full = env.rollout(steps, policy=policy, break_when_any_done=False, auto_reset=True)
        full_s = time.perf_counter() - t
        env = make_env(task, batch_size=[episodes], seed=seed, reuse=True)
        t = time.perf_counter()
        cut = rollout_first_episodes(env, policy, steps)
        cut_s = time.perf_counter() - t
    res = evaluate(policy, task, episodes=episodes, seed=seed)
    done = full["next", "done"].reshape(*full.shape, -1).any(-1)
    first = (done.cumsum(-1) - done.long()) == 0
    returns = (full["next", "reward"].reshape(*full.shape, -1).sum(-1) * first).sum(-1)
    success = task_spec(task).success
    same = (prefix_equal(full, cut) and torch.equal(res.returns, returns)
            and (success is None or torch.equal(res.success, success(full))))
    rows.append({"case": name, "episodes": episodes, "steps_full": full.shape[-1], "steps_cut": cut.shape[-1],
                 "seconds_full": round(full_s, 3), "seconds_cut": round(cut_s, 3), "identical": bool(same)})
    if not args.json:
        print(f"{name:38s} {episodes:3d} episodes  {full.shape[-1]:4d} steps {full_s:7.2f} s  ->  "
              f"{cut.shape[-1]:4d} steps {cut_s:7.2f} s   identical: {same}", flush=True)

machine = f"{platform.machine()}, torch {torch.__version__}, {args.threads} thread(s)"
if args.json:
    print(json.dumps({"rows": rows, "quick": args.quick, "machine": machine}))
else:
    print(machine)
