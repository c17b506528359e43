"""Choose a task's label configuration on development seeds (never an evaluation seed), for its table config.

    nice -n 19 python recipes/table/tune_labels.py --task dmc-cartpole-swingup        # resumable
    python recipes/table/tune_labels.py --task pendulum --seeds 1 --quick              # smoke
    python recipes/table/tune_labels.py --task ant --candidates config backtrack-newton  # a subset, as given

For a task the paper never ran (the DeepMind Control tasks), the table's config starts from the
nearest listed task's settings; this script is the procedure that then picks its label
technique, solver and δ: for each development seed the task's dynamics model is fitted once
(``recipes/configs/<task>.json``'s ``dynamics``), every candidate label configuration is
solved with that same model, BC (the recipe's ``train_bc``, one fixed width) is trained on the
expert rows plus the candidate's labels and evaluated on the seed's episodes at every noise
level of the task; BC on the expert rows alone is scored beside them. The score is the recipe's
width-selection score (mean return over the noise levels, averaged over the seeds); the best
candidate is the one to write into the config, which says so in its ``_comment``.

Default candidates: the config's own labels, backtrack with the exact (Newton) solver (and the
config's own technique with it, ``config-newton``, where that is not backtrack), and
disturbed-action labels (one step, 20 per row) at δ ∈ {0.1, 0.3, 1.0} (the pendulum's δ was
chosen from {1e-5, 0.1, 0.3, 1.0} the same way); when the best δ lies at the grid's edge the grid
grows one step (×3) beyond it, within [0.01, 3], until the best lies inside. Each (seed, candidate) lands in
``runs/tune/<task>/`` as it finishes; the summary in ``results/table/<task>/tuning.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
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

from torchrl_ccil.distributed import AugmenterSpec  # noqa: E402
from torchrl_ccil.labels import as_state_bounds  # noqa: E402
from torchrl_ccil.suite import (
    experiment,  # noqa: E402
    make_env,  # noqa: E402
)
from torchrl_ccil.suite.report import atomic_write_json  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--task", default="dmc-cartpole-swingup")
p.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="development seeds (never 40-49)")
p.add_argument("--width", default="256x256", help="the BC policy width used for every candidate")
p.add_argument("--threads", type=int, default=1)
p.add_argument("--candidates", nargs="+", default=None,
               help="only these candidates (names as below, e.g. config backtrack-newton); default: all")
p.add_argument("--quick", action="store_true", help="tiny models and few steps: a smoke test of the procedure")
p.add_argument("--run-dir", type=Path, default=None, help="default: runs/tune/<task>")
p.add_argument("--out", type=Path, default=None, help="default: results/table/<task>/tuning.json")
args = p.parse_args()
if any(40 <= s <= 49 for s in args.seeds):
    raise SystemExit("seeds 40-49 are the evaluation seeds: tune on development seeds only (e.g. 1 2 3)")
torch.set_num_threads(args.threads)

cfg = experiment.parse_config(["--task", args.task, "--preset", "tiny" if args.quick else "paper"])
base_labels = dataclasses.asdict(cfg.labels)
CANDIDATES = {
    "config": {},
    "backtrack-newton": {"technique": "backtrack", "solver": "newton"},
    **{f"disturbed-d{d:g}": {"technique": "disturbed_action", "solver": "one_step", "num_labels": 20, "delta": d}
       for d in (0.1, 0.3, 1.0)},
}
if base_labels["technique"] == "disturbed_action":
    # the config's labels with their disturbed actions clipped into the env's action box (CCILAugment's
    # action_bounds): is a label whose action the env would clip worse than none?
    CANDIDATES["config-clipped"] = {"clip_label_actions": True}
OBS_LOW = make_env(cfg.task).observation_spec["observation"].space.low
if (OBS_LOW.abs() < torch.finfo(OBS_LOW.dtype).max).any():  # a box on some dim (Unbounded specs hold ±float max)
    # the config's labels without those whose state lies outside the env's observation box (CCILAugment's
    # state_bounds; MetaWorld's gripper): does a label in a state the env can never be in hurt?
    CANDIDATES["config-bounded"] = {"bound_label_states": True}
if base_labels["solver"] != "newton" and base_labels["technique"] != "backtrack":
    # the config's own labels solved exactly: is the labels' error the one-step solve's? (for backtrack configs
    # this is backtrack-newton already)
    CANDIDATES["config-newton"] = {"solver": "newton"}
if args.candidates is not None:
    unknown = sorted(set(args.candidates) - set(CANDIDATES))
    if unknown:
        raise SystemExit(f"unknown candidates {unknown}; choose among {list(CANDIDATES)}")
    CANDIDATES = {n: o for n, o in CANDIDATES.items() if n in args.candidates}
run_dir = args.run_dir or ROOT / "runs" / "tune" / args.task
# a chosen subset is a study of its own, beside (never over) the full grid's tuning.json
default_out = "tuning.json" if args.candidates is None else f"tuning_{'_'.join(sorted(args.candidates))}.json"
out = args.out or ROOT / "results" / "table" / args.task / default_out
run_dir.mkdir(parents=True, exist_ok=True)
hidden = experiment.parse_width(args.width)
episodes = cfg.eval.select_episodes

expert = experiment.expert_transitions(cfg)
# everything a candidate's score depends on: a finished (seed, candidate) file of other settings or other
# demonstrations is measured again, never served (the dynamics resume file is guarded the same way)
SETTINGS = hashlib.sha1(json.dumps([experiment.measured_config(dataclasses.asdict(cfg)), args.width, episodes,
                                    experiment.demos_digest(expert)], sort_keys=True, default=str).encode())
SETTINGS = SETTINGS.hexdigest()[:12]
print(f"[tune] {cfg.task}: {expert.shape[0]} expert transitions, seeds {args.seeds}, candidates {list(CANDIDATES)}, "
      f"BC {args.width}, {episodes} episodes per level {list(cfg.eval.noise)}", flush=True)


def score(ev: dict) -> float:
    return sum(v["return_mean"] for v in ev.values()) / len(ev)


cells, seeds = {}, {}


def fitted_model(seed) -> AugmenterSpec:
    """The seed's fitted model as options + state: the recipe's own fit, whose resume file in the run
    directory (named by the model's options and the demonstrations) makes a later grid step or a resumed
    run read it back instead of fitting again."""
    return AugmenterSpec.from_augmenter(seed.augmenter("reg"))


def evaluate_candidate(s: int, name: str, overrides: dict | None) -> dict:
    """One (seed, candidate) cell: BC on the expert rows (``overrides`` None) or on rows plus these labels."""
    path = run_dir / f"s{s}_{name}.json"
    if path.exists():
        cell = json.loads(path.read_text())
        if cell.get("settings", SETTINGS) == SETTINGS:  # files written before settings were recorded are kept
            return cell
        print(f"  s{s} {name}: {path.name} was measured under other settings or demonstrations: measured again",
              flush=True)
    if s not in seeds:  # built on first need: a resumed run with every cell of a seed done fits nothing
        seeds[s] = experiment.Seed(cfg, s, expert, run_dir, run_dir / f"figures_s{s}")
    seed = seeds[s]
    t0 = time.perf_counter()
    logger = CSVLogger(f"{name}_s{s}", log_dir=str(run_dir / "logs"))
    record = {}
    if overrides is None:
        policy, rec = experiment.train_bc(cfg, s, hidden, seed.expert_rows(), seed.obs_stats, "bc", logger)
    else:
        overrides = dict(overrides)
        clip = overrides.pop("clip_label_actions", False)  # recipe options, not LabelConfig fields
        bounded = overrides.pop("bound_label_states", False)
        labels = {**base_labels, **overrides}
        cand_cfg = dataclasses.replace(cfg, labels=dataclasses.replace(cfg.labels, **overrides),
                                       clip_label_actions=clip, bound_label_states=bounded)
        spec = fitted_model(seed)  # one dynamics fit per seed, shared by every candidate
        kind = f"tune-{name}"
        bounds = {"action_bounds": seed.obs_stats[2]} if clip else {}
        if bounded:
            bounds["state_bounds"] = as_state_bounds(make_env(cfg.task).observation_spec["observation"])
        seed._augs[kind] = AugmenterSpec({**spec.options, **labels, **bounds}, spec.state).build()
        seed.cfg = cand_cfg  # the label cache key and audit follow the candidate's labels
        try:
            rows = seed.label_rows(kind)
            policy, rec = experiment.train_bc(cand_cfg, s, hidden, rows, seed.obs_stats, "ccil", logger)
            _, info = seed.labels(kind)
        finally:
            seed.cfg = cfg
        audit = info.get("audit") or {}
        record = {"labels": labels | ({"clip_label_actions": True} if clip else {})
                  | ({"bound_label_states": True} if bounded else {}),
                  "label_counts": info["label_counts"], "label_summary": info.get("label_summary"),
                  "audit": {k: audit[k] for k in ("gap_mean", "gap_p90", "within_bound") if k in audit}}
    ev = experiment.run_eval(cfg, policy, s, episodes)
    cell = {"task": cfg.task, "seed": s, "candidate": name, "settings": SETTINGS, "score": score(ev), "eval": ev,
            "bc": {k: rec[k] for k in ("hidden", "steps_run", "best_val_loss")}, **record,
            "seconds": time.perf_counter() - t0}
    atomic_write_json(path, cell)
    levels = ", ".join(f"n={n}: {v['return_mean']:.1f}" for n, v in ev.items())
    print(f"  s{s} {name:18s} score {cell['score']:9.2f} ({levels}) [{cell['seconds']:.0f}s]", flush=True)
    return cell


def run(grid: dict) -> None:
    for s in args.seeds:  # seed by seed: one dynamics fit in memory at a time
        for name, overrides in grid.items():
            cells[(s, name)] = evaluate_candidate(s, name, overrides)
        seeds.pop(s, None)


def mean_score(name: str) -> float:
    return sum(cells[(s, name)]["score"] for s in args.seeds) / len(args.seeds)


grid = {"bc": None, **CANDIDATES}
run(grid)
# the best δ at the edge of the grid: extend the grid one step (×3) beyond it, until the best is inside
# (or δ leaves [DELTA_MIN, DELTA_MAX]: below 0.01 the labels are the data's own states, the pendulum's 1e-5 case)
DELTA_MIN, DELTA_MAX = 0.01, 3.0
def disturbed_delta(name: str) -> float | None:
    labels = {**base_labels, **grid[name]}
    if labels.get("clip_label_actions") or labels.get("bound_label_states"):  # variants, not points on the δ grid
        return None
    return labels["delta"] if labels["technique"] == "disturbed_action" and labels["solver"] == "one_step" else None


while args.candidates is None:  # a chosen list is measured as given
    best = max((n for n in grid if n != "bc"), key=mean_score)
    d = disturbed_delta(best)
    if d is None:
        break
    deltas = sorted({disturbed_delta(n) for n in grid if n != "bc"} - {None})
    new = float(f"{d / 3:.1g}") if d == deltas[0] else float(f"{d * 3:.1g}") if d == deltas[-1] else None
    if new is None or not DELTA_MIN <= new <= DELTA_MAX:
        break
    name = f"disturbed-d{new:g}"
    print(f"[tune] best δ {d:g} is at the grid's edge: adding δ = {new:g}", flush=True)
    grid[name] = {"technique": "disturbed_action", "solver": "one_step", "num_labels": 20, "delta": new}
    run({name: grid[name]})
CANDIDATES = {n: o for n, o in grid.items() if n != "bc"}

table = []
for name in ["bc", *CANDIDATES]:
    scores = [cells[(s, name)]["score"] for s in args.seeds]
    gaps = [cells[(s, name)].get("audit", {}).get("gap_mean") for s in args.seeds]
    table.append({"candidate": name, "labels": None if name == "bc" else {**base_labels, **CANDIDATES[name]},
                  "score_mean": sum(scores) / len(scores), "scores": scores,
                  "audit_gap_mean": None if None in gaps else sum(gaps) / len(gaps)})
best = max((r for r in table if r["candidate"] != "bc"), key=lambda r: r["score_mean"])
summary = {"task": cfg.task, "seeds": args.seeds, "bc_width": args.width, "episodes_per_level": episodes,
           "noise": list(cfg.eval.noise), "dynamics": dataclasses.asdict(cfg.dynamics), "quick": args.quick,
           "score": "mean return over the noise levels, averaged over the development seeds",
           "candidates": list(CANDIDATES), "table": table, "best": best["candidate"], "best_labels": best["labels"],
           "machine": f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
           "command": "python recipes/table/tune_labels.py " + " ".join(sys.argv[1:])}
if not args.quick:
    atomic_write_json(out, summary)
for r in table:
    print(f"{r['candidate']:18s} {r['score_mean']:10.2f}  {[round(x, 1) for x in r['scores']]}")
print(f"best: {best['candidate']} {best['labels']}" + ("" if args.quick else f"; written to {out}"))
