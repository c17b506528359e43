"""Which observation dimensions does a disturbance break BC through? (MetaWorld: dims constant in the demos.)

    nice -n 15 python recipes/analysis/constant_dims.py --task coffee-pull            # development seed 1
    python recipes/analysis/constant_dims.py --task pendulum --episodes 4 --steps 500  # smoke

MetaWorld's 39-dim observation holds slots that never change in a task's demonstrations (a second
object's pose, padding): 14 of coffee-pull's 39 dims have a standard deviation of exactly 0. The
policy standardizes its input by the demonstrations' std (+ 1e-3, d3rlpy's), so the table's sensor
disturbance at n = 0.01 (``(1 − n)·x + n·u``, u standard normal on unbounded dims) moves such a dim by
about 10 of its "standard deviations", along weights the data never trained. This script trains the
recipe's BC (``recipes/bc_ccil.py``'s ``train_bc``, one width) on a development seed and evaluates it with
the same disturbance applied to the sensors on all dims, on the constant dims only, on the varying dims
only, and to the actuators only (and the table's sensors + actuators), so the failure is located by
measurement. ``--methods bc ccil noisebc-matched`` does the same for the recipe's other methods (their
policies trained as the recipe trains them, on the same development seed), so the question "does CCIL help
once the constant dims are out of the way" is measured too; ``--ignore-constant-dims`` trains them with
``--bc.constant-dims ignore`` (the policy reads those dims as their demonstrated value), the fix measured beside
the failure. Development seeds only; writes ``results/table/<task>/constant_dims.json`` (seed 1) or
``constant_dims_s<seed>.json`` (``--seed``: a second development seed, so a reading is not one seed's).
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

ROOT = Path(__file__).resolve().parents[2]

import torch  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402

from torchrl_ccil.suite import (
    evaluate,  # noqa: E402
    experiment,  # noqa: E402
)
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="coffee-pull")
p.add_argument("--seed", type=int, default=1, help="a development seed (never 40-49)")
p.add_argument("--noise", type=float, default=0.01)
p.add_argument("--episodes", type=int, default=30)
p.add_argument("--width", default="256x256")
p.add_argument("--steps", type=int, default=None, help="BC steps (default: the paper preset's)")
p.add_argument("--threads", type=int, default=1)
p.add_argument("--methods", nargs="+", default=["bc"],
               help="the recipe's methods to train and disturb (e.g. bc ccil noisebc-matched); each lands in the JSON "
                    "beside the ones measured before under the same settings")
p.add_argument("--run-dir", type=Path, default=None,
               help="default runs/table/<task>: the campaign's own, whose fingerprinted model, label and policy files "
                    "are then read back instead of trained again")
p.add_argument("--again", action="store_true", help="measure methods already in the JSON again")
p.add_argument("--ignore-constant-dims", action="store_true",
               help="train the policies with --bc.constant-dims ignore (they read those dims as their demonstrated "
                    "value); lands in the JSON as '<method>, constant dims ignored'")
args = p.parse_args()
if 40 <= args.seed <= 49:
    raise SystemExit("seeds 40-49 are the evaluation seeds: use a development seed (e.g. 1)")
torch.set_num_threads(args.threads)

argv = ["--task", args.task, "--preset", "paper"] + (["--bc.max-steps", str(args.steps)] if args.steps else [])
argv += ["--bc.constant-dims", "ignore"] if args.ignore_constant_dims else []
SUFFIX = ", constant dims ignored" if args.ignore_constant_dims else ""
cfg = experiment.parse_config(argv)
run_dir = args.run_dir or ROOT / "runs" / "table" / args.task
expert = experiment.expert_transitions(cfg)
std = expert["observation"].std(0)
constant = std < 1e-6  # exactly constant in the demonstrations
print(f"[dims] {cfg.task}: {int(constant.sum())} of {constant.numel()} observation dims constant in the demos "
      f"{constant.nonzero().flatten().tolist()}", flush=True)

seed = experiment.Seed(cfg, args.seed, expert, run_dir, run_dir / f"figures_s{args.seed}")
hidden = experiment.parse_width(args.width)


def run(policy, name: str, obs_dims: torch.Tensor | None = None, obs_noise: float = 0.0,
        act_noise: float = 0.0) -> dict:
    """One condition: the table's disturbance (`evaluate`'s env-side `Disturbance`), its sensor noise
    reaching only ``obs_dims`` where given."""
    t = time.perf_counter()
    # development-seed episodes: reset seeds 10_000 + 1000·seed + [0, episodes), as the recipe's run_eval
    res = evaluate(policy, cfg.task, episodes=args.episodes, seed=10_000 + 1000 * args.seed, obs_noise=obs_noise,
                   act_noise=act_noise, noise_mode=cfg.eval.noise_mode, obs_noise_dims=obs_dims)
    out = {"condition": name, "return_mean": res.to_dict()["return_mean"],
           "success_rate": res.to_dict().get("success_rate"), "seconds": time.perf_counter() - t}
    succ = "" if out["success_rate"] is None else f" ({100 * out['success_rate']:.0f} %)"
    print(f"  {name:34s} return {out['return_mean']:9.1f}{succ} [{out['seconds']:.0f}s]", flush=True)
    return out


n = args.noise
# development seed 1 in constant_dims.json (what the table's reasons cite), any other beside it
out_path = ROOT / "results" / "table" / cfg.task / ("constant_dims.json" if args.seed == 1
                                                     else f"constant_dims_s{args.seed}.json")
settings = {"task": cfg.task, "seed": args.seed, "noise": n, "episodes": args.episodes, "width": args.width}
summary = json.loads(out_path.read_text()) if out_path.exists() else {}
if "rows" in summary:  # the first layout: BC only, at the default width
    summary = {**summary, "width": "256x256",
               "methods": {"bc": {k: summary[k] for k in ("bc", "rows", "command")}}}
if any(summary.get(k) != v for k, v in settings.items()):
    summary = {}  # measured under other settings: measured again
methods = summary.get("methods", {})
for method in args.methods:
    key = method + SUFFIX
    if key in methods and not args.again:  # its evaluations are deterministic under the seed: not repeated
        print(f"[dims] {key}: measured before under these settings (--again to repeat)", flush=True)
        continue
    t0 = time.perf_counter()
    logger = CSVLogger(f"dims_{method}_s{args.seed}", log_dir=str(run_dir / "logs"))
    policy, rec = seed.run(method, hidden, logger)  # resumable; read back where the campaign trained it
    print(f"[dims] {method} {args.width}: {rec['steps_run']} steps, val loss {rec['final_val_loss']:.3g} "
          f"[{time.perf_counter() - t0:.0f}s]", flush=True)
    methods[key] = {"bc": rec, "rows": [
        run(policy, "no disturbance"),
        run(policy, f"sensors, all dims (n = {n:g})", obs_noise=n),
        run(policy, "sensors, constant dims only", constant, obs_noise=n),
        run(policy, "sensors, varying dims only", ~constant, obs_noise=n),
        run(policy, f"actuators only (n = {n:g})", act_noise=n),
        run(policy, "sensors + actuators (the table's)", obs_noise=n, act_noise=n),
    ], "command": "python recipes/analysis/constant_dims.py " + " ".join(sys.argv[1:])}
    summary = {**settings, "constant_dims": constant.nonzero().flatten().tolist(), "obs_dims": constant.numel(),
               "methods": methods,
               "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"}
    if args.task != "pendulum":  # the pendulum run is a smoke test of the script
        atomic_write_json(out_path, summary)  # after every method: a kill loses at most the one being measured
        print(f"[dims] written {out_path.relative_to(ROOT)} ({key})", flush=True)
