"""Rebuild results/table.md and the per-family figures from the committed cells.

    python recipes/table/summarize.py

Reads ``results/table/<task>/cells/*.json`` (one per task, seed, method, written by
``recipes/bc_ccil.py --preset paper``), ``expert.json`` and ``config.json`` beside them.
Everything in the table is derived from those files; nothing is typed in by hand except
the paper's published numbers (reference-facts §5), which are labelled as such.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchrl_ccil.suite.experiment.cells import comparable_settings
from torchrl_ccil.suite.table import CONTROL, REST, ROWS, TABLE1, config_of, protocol

ROOT = Path(__file__).resolve().parents[2]
HERE = ROOT / "results" / "table"  # the cells, and the tables and figures made from them

METHOD_ORDER = ("bc", "noisebc", "noisebc-matched", "ccil", "ccil-states", "ccil-isotropic", "ccil-unreg",
                "ccil-online", "ccil-filtered", "ccil-selected")
PROTOCOL_SEEDS = 10
FIRST_SEED = 40  # the protocol's seeds are 40-49; lower ones are development seeds
FAMILIES = {
    "MuJoCo locomotion": ("hopper", "walker2d", "halfcheetah", "ant"),
    "MetaWorld": ("coffee-pull", "button-press-topdown", "coffee-push", "drawer-close", "drawer-open",
                  "window-close", "push", "soccer"),
    "Drone": ("drone-hover", "drone-circle", "drone-gate"),
    "Racing": ("f1tenth", "f1tenth-paper-budget"),
    "Pendulum": ("pendulum", "pendulum-wall"),
    "DeepMind Control": ("dmc-cartpole-swingup", "dmc-reacher-easy", "dmc-finger-spin", "dmc-walker-walk"),
}
# The paper's published numbers (Table 1, Table 2, its noise per task): data, in results/paper.json
_PAPER = json.loads((ROOT / "results" / "paper.json").read_text())
PAPER = {task: {k: v if not isinstance(v, dict) else (v["mean"], v["std"]) for k, v in row.items()}
         for task, row in _PAPER["table1"].items()}
PAPER_RACING_SUCCESS = _PAPER["racing_success"]
PAPER_NOISE = _PAPER["noise"]
ALL_TASKS = tuple(dict.fromkeys(t for fam in FAMILIES.values() for t in fam))


def load(task: str):
    d = HERE / task
    cells = [json.loads(p.read_text()) for p in sorted((d / "cells").glob("*.json"))]
    recorded = [c for c in cells if "config" in c]
    # the recipe refuses to write such a row; a hand-copied cell could still make one. A cell depends only on some
    # settings (a BC cell on no model or label setting: torchrl_ccil.suite.experiment.cells), so each cell is
    # compared with the first cell of every method on the settings both depend on
    firsts = list({c["method"]: c for c in reversed(recorded)}.values())
    for c in recorded:
        for first in firsts:
            if first is c:
                continue
            a = comparable_settings(first["method"], first["config"], c["method"])
            b = comparable_settings(first["method"], c["config"], c["method"])
            odd = sorted(k for k in a.keys() & b.keys() if a[k] != b[k])
            if odd:
                raise SystemExit(f"{d / 'cells'}: seed {c['seed']} {c['method']} was measured under other settings "
                                 f"({', '.join(odd)}) than seed {first['seed']} {first['method']}; a row is one "
                                 f"configuration: move the odd cells out.")
    digests = defaultdict(list)  # and one set of demonstrations (recorded since 2026-12-24; older cells say nothing)
    for c in cells:
        if c.get("demos"):
            digests[c["demos"]].append(f"s{c['seed']} {c['method']}")
    if len(digests) > 1:
        raise SystemExit(f"{d / 'cells'}: the cells were measured on {len(digests)} sets of demonstrations ("
                         + "; ".join(f"sha1 {k[:10]}: {', '.join(v)}" for k, v in digests.items())
                         + "); a row is one set of inputs: move the odd cells out.")
    expert = json.loads((d / "expert.json").read_text()) if (d / "expert.json").exists() else None
    config = json.loads((d / "config.json").read_text()) if (d / "config.json").exists() else None
    return cells, expert, config


def paired_bootstrap(a: dict[int, float], b: dict[int, float], reps: int = 10_000, seed: int = 0):
    """Mean of a − b over the seeds both have, its 95 % bootstrap interval over seeds, and the paired Student-t
    95 % interval: ``(mean, lo, hi, seeds, t_lo, t_hi)``.

    The verdicts use the t interval. At a few seeds the percentile bootstrap is no 95 % interval: at two
    seeds it is the range of the two differences, so two wins of any size "exclude zero". The t interval
    widens with fewer seeds as it should, and the two agree as seeds accrue.
    """
    from scipy.stats import t as student_t

    seeds = sorted(set(a) & set(b))
    if len(seeds) < 2:
        return None
    diff = np.array([a[s] - b[s] for s in seeds])
    rng = np.random.default_rng(seed)
    boots = diff[rng.integers(0, len(diff), (reps, len(diff)))].mean(1)
    half = float(student_t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / math.sqrt(len(diff)))
    mean = float(diff.mean())
    return (mean, float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5)), len(seeds),
            mean - half, mean + half)


def fmt(x, digits=1):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def summarize_task(task):
    cells, expert, config = load(task)
    per = defaultdict(lambda: defaultdict(dict))  # method -> noise -> seed -> (return, success)
    seconds = defaultdict(list)
    seconds_by_seed = defaultdict(list)
    seconds_by_method = defaultdict(dict)  # method -> seed -> seconds: a missing cell is priced by its own method
    audits = defaultdict(list)
    geometry = defaultdict(list)
    novelty = defaultdict(list)
    models = defaultdict(list)
    isotropic = []
    for c in cells:
        seconds[c["method"]].append(c.get("seconds", 0.0))
        if "identical_to" not in c:  # a reused twin cost nothing
            # CPU seconds where the cell has them (one thread: the work, whatever else ran or paused it), else wall
            spent = c.get("cpu_seconds", c.get("seconds", 0.0))
            seconds_by_seed[c["seed"]].append(spent)
            seconds_by_method[c["method"]][c["seed"]] = spent
        for n, ev in c["eval"].items():
            per[c["method"]][n][c["seed"]] = (ev["return_mean"], ev.get("success_rate"))
        if c.get("identical_to"):  # the same labels as the cell it copies: counted once
            continue
        dyn = c.get("dynamics") or {}
        if dyn.get("no_change_error"):  # recorded since 2026-12-16
            models[c["method"]].append(dyn)
        geo = c.get("geometry") or c.get("bc", {}).get("geometry")  # cells before 2026-12-15 kept it under "bc"
        if geo:
            geometry[c["method"]].append(geo)
        if c.get("novelty") and c["method"] != "ccil-states":  # its rows carry the expert's action, not the labels'
            novelty[c["method"]].append(c["novelty"])
        if c.get("isotropic", {}).get("rows"):
            isotropic.append(c["isotropic"])
        if c.get("audit", {}).get("labels"):
            audits[c["method"]].append(c["audit"] | {"accept": c["label_counts"]["accepted"] /
                                                     max(c["label_counts"]["generated"], 1)})
    # model fits run by `campaign.py --prefit` in their own process: their time is in no cell's seconds
    records = [json.loads(q.read_text()) for q in sorted((HERE / task / "prefit").glob("*.json"))]
    prefit = {r["seed"]: r["seconds"] for r in records}
    prefit_estimated = sorted(r["seed"] for r in records if r.get("estimated"))  # a lost log's fit, estimated
    return {"cells": cells, "per": per, "expert": expert, "config": config, "seconds": seconds,
            "seconds_by_seed": dict(seconds_by_seed), "seconds_by_method": dict(seconds_by_method),
            "prefit": prefit,
            "prefit_estimated": prefit_estimated, "audits": audits,
            "geometry": geometry, "novelty": novelty, "models": models, "isotropic": isotropic}


def task_section(task, s) -> list[str]:
    per, expert, config = s["per"], s["expert"], s["config"]
    noises = list(config["eval"]["noise"]) if config else sorted({n for m in per.values() for n in m}, key=float)
    noises = [str(float(n)) for n in noises]
    has_success = any(v[1] is not None for m in per.values() for nn in m.values() for v in nn.values())
    lines = [f"### {task}", "", "Each method's mean ± std over its own seeds (unpaired: methods may have different "
             "seeds; the paired differences below and the verdicts above use shared seeds only).", ""]
    head = "| method | seeds | " + " | ".join(f"n = {n}" for n in noises) + " |"
    lines += [head, "|---|---|" + "---|" * len(noises)]
    if expert:
        row = []
        for n in noises:
            ev = expert["eval"].get(n)
            row.append("–" if ev is None else fmt(ev["return_mean"]) + (
                f" ({100 * ev['success_rate']:.0f} %)" if ev.get("success_rate") is not None else ""))
        lines.append("| expert | – | " + " | ".join(row) + " |")
    for m in [m for m in METHOD_ORDER if m in per]:
        row, nseeds = [], 0
        for n in noises:
            vals = per[m].get(n, {})
            if not vals:
                row.append("–")
                continue
            r = np.array([v[0] for v in vals.values()])
            nseeds = max(nseeds, len(r))
            # sample std over seeds (ddof = 1); one seed has none to show
            txt = f"{r.mean():.1f}" + (f" ± {r.std(ddof=1):.1f}" if len(r) > 1 else "")
            if has_success:
                sr = np.array([v[1] for v in vals.values()], dtype=float)
                txt += (f" ({100 * sr.mean():.0f} ± {100 * sr.std(ddof=1):.0f} %)" if len(sr) > 1
                        else f" ({100 * sr.mean():.0f} %)")
            row.append(txt)
        lines.append(f"| {m} | {nseeds} | " + " | ".join(row) + " |")
    if task in PAPER:
        p = PAPER[task]
        lines.append(f"| *paper, Table 1 (its noise level)* | – | expert {p['expert']:.0f}; "
                     f"BC {p['bc'][0]:.0f} ± {p['bc'][1]:.0f}; NoiseBC {p['noisebc'][0]:.0f} ± {p['noisebc'][1]:.0f}; "
                     f"CCIL {p['ccil'][0]:.0f} ± {p['ccil'][1]:.0f} |"
                     + " |" * (len(noises) - 1))
    if task == "f1tenth":
        lines.append("| *paper (Table 2)* | 10 | success: expert 100 %, BC 31.9 %, NoiseBC 39.2 %, CCIL 56.4 % |"
                     + " |" * (len(noises) - 1))
    # CCIL − baseline, paired over seeds
    diffs = []
    for base in ("bc", "noisebc", "noisebc-matched", "ccil-states", "ccil-isotropic"):
        if "ccil" not in per or base not in per:
            continue
        for n in noises:
            a = {k: v[0] for k, v in per["ccil"].get(n, {}).items()}
            b = {k: v[0] for k, v in per[base].get(n, {}).items()}
            r = paired_bootstrap(a, b)
            if r:
                verdict = "CCIL better" if r[4] > 0 else ("CCIL worse" if r[5] < 0 else "no difference resolved")
                diffs.append(f"ccil − {base} at n = {n}: {r[0]:+.1f} [{r[1]:+.1f}, {r[2]:+.1f}], t [{r[4]:+.1f}, "
                             f"{r[5]:+.1f}] over {r[3]} seeds ({verdict})")
    if diffs:
        lines += ["", "Paired differences of per-seed mean returns, 95 % bootstrap interval over seeds, then the "
                  "paired t interval, which the verdict uses (at a few seeds the bootstrap is only the seeds' range):",
                  ""]
        lines += [f"- {d}" for d in diffs]
    same = defaultdict(list)  # methods whose cells audited the same labels (ccil-states reuses ccil's): one line
    for m, rows in s["audits"].items():
        if rows:
            same[json.dumps(rows, sort_keys=True)].append(m)
    for names in same.values():
        m, rows = ", ".join(names), s["audits"][names[0]]
        def avg(k):
            vals = [r[k] for r in rows if r.get(k) is not None]
            return float(np.mean(vals)) if vals else None
        lines += ["", f"Label audit ({m}, {len(rows)} seeds, true simulator): accepted {100 * avg('accept'):.1f} %, "
                  f"gap mean {avg('gap_mean'):.3g} / p90 {avg('gap_p90'):.3g}, "
                  f"within bound {100 * avg('within_bound'):.1f} %, "
                  f"mean bound {avg('bound_mean'):.3g} (tightness bound/gap {fmt(avg('tightness'), 1)}×), expert floor "
                  f"p50 {avg('floor_p50'):.3g}, label gap / floor at the median {fmt(avg('gap_over_floor_p50'), 1)}×, "
                  f"mean ‖s_G − s_t‖ {avg('distance_mean'):.3g}"
                  + (f"; gap / ‖s_G − s_t‖ {avg('gap_mean') / avg('distance_mean'):.2f} (near 1: a label misses its "
                     "promise by as much as it lies off the data, so it carries no correction)"
                     if avg("distance_mean") else "") + "."]
    same_model = defaultdict(list)  # methods trained on one model's labels (ccil-states, ccil-isotropic): one line
    for m, rows in s.get("models", {}).items():
        same_model[json.dumps(rows, sort_keys=True)].append(m)
    for names in same_model.values():
        m, rows = ", ".join(names), s["models"][names[0]]
        val = float(np.mean([r["val_error"]["mean"] for r in rows]))
        base = float(np.mean([r["no_change_error"]["mean"] for r in rows]))
        beats = float(np.mean([r["beats_no_change"] for r in rows]))
        per_dim = [x for r in rows for x in r.get("skill_by_dim") or [] if x is not None]
        lines += ["", f"Dynamics model ({m}, {len(rows)} seeds): validation error mean {val:.3g} against "
                  f"{base:.3g} for predicting that nothing changes (skill 1 − ε/‖s' − s‖ = {1 - val / base:.2f}; "
                  f"better than no change on {100 * beats:.0f} % of the validation rows"
                  + (f"; per observation dim, median skill {float(np.median(per_dim)):.2f}, lowest "
                     f"{min(per_dim):.2f}" if per_dim else "") + ")."]
    if s.get("isotropic"):
        rows = s["isotropic"]
        lines += ["", f"Direction control (ccil-isotropic, {len(rows)} seeds): "
                  f"{np.mean([r['rows'] for r in rows]):.0f} labels per seed moved to random directions at their own "
                  f"standardized distance (mean "
                  f"{np.mean([r['mean_length_std'] for r in rows]):.3g} against the labels' "
                  f"{np.mean([r['label_mean_length_std'] for r in rows]):.3g}); median cosine with the label's own "
                  f"displacement {np.mean([r['cosine_with_label_median'] for r in rows]):+.2f} (0: no direction kept)."]
    same_geo = defaultdict(list)  # methods on the same labels (ccil-states reuses ccil's): one line
    for m, rows in s["geometry"].items():
        same_geo[json.dumps(rows, sort_keys=True)].append(m)
    for names in same_geo.values():
        m, rows = ", ".join(names), s["geometry"][names[0]]
        g = {k: float(np.mean([r[k] for r in rows if k in r])) for k in rows[0]}
        lines += ["", f"Label geometry ({m}, {len(rows)} seeds): mean ‖s_G − s_t‖ {g['distance_mean']:.3g} against the "
                  f"expert's mean step {g['step_mean']:.3g}; median cosine of s_G − s_t with the backward step "
                  f"−(s_t+1 − s_t) {g['cos_backward_p50']:.3f} (1: the trajectory shifted back, not beside it); "
                  f"{100 * g['top3_share_p50']:.0f} % of the displacement in its three largest dimensions (median)"
                  + (f"; the solve's own residual in the model {g['residual_mean']:.3g} on average, "
                     f"{100 * g['residual_mean'] / g['distance_mean']:.0f} % of the offset (the solver's error, not "
                     "the technique's)" if g.get("residual_mean") is not None and g["distance_mean"] > 0 else "")
                  + "."]
    for m, rows in s.get("novelty", {}).items():
        v = {k: float(np.mean([r[k] for r in rows])) for k in ("nn_distance", "revisit_distance", "beyond_revisit_p90",
                                                              "action_gap", "revisit_action_gap")}
        lines += ["", f"Label novelty ({m}, {len(rows)} seeds; medians in the demonstrations' standardized units): the "
                  f"labels lie {v['nn_distance']:.3g} from the nearest demonstration row against the rows' own "
                  f"{v['revisit_distance']:.3g} from their nearest revisit ({100 * v['beyond_revisit_p90']:.0f} % of "
                  f"the labels beyond its p90), and their action differs from that row's by {v['action_gap']:.3g} "
                  f"action std against {v['revisit_action_gap']:.3g} between the rows' revisits (labels near the data "
                  "with a gap no larger than the data's own add no answer the demonstrations lack)."]
    if any(c.get("identical_to") == "ccil" for c in s["cells"] if c["method"] == "ccil-states"):
        lines += ["", "`ccil-states` = `ccil` here by construction: backtrack labels already carry their source row's "
                  "expert action (measured bit-identical on Hopper), so on this task `ccil-isotropic` (the same "
                  "labels' displacements turned to random directions) and the matched noise are the controls that "
                  "tell correction from smoothing."]
    scatters = [f"![{task} {kind} labels](table/{task}/labels_{kind}.png)" for kind in ("reg", "unreg")
                if (HERE / task / f"labels_{kind}.png").exists()]
    if scatters:
        lines += ["", "Label states against expert states (the paper's Fig. 3b, on the task registry's axes):", ""]
        lines += scatters
    lines += development_lines(task)
    commits = defaultdict(int)  # which code measured the row's cells (recorded since 2026-12-15)
    for c in s["cells"]:
        code = c.get("code")
        commits["not recorded" if not code else (code["commit"] or "outside git")[:10]
                + (" (uncommitted changes)" if code.get("dirty") else "")] += 1
    lines += ["", "Code of the cells: " + "; ".join(f"{k}: {v}" for k, v in sorted(commits.items())) + "."]
    lines += ["", "Inputs of the cells: " + inputs_line(s["cells"]) + "."]
    first = next((c["audit"] for c in s["cells"] if "audit" in c), None)
    if first is not None and not first.get("available", True):
        lines += ["", f"No label audit: {first['reason']}."]
    lines.append("")
    return lines


def inputs_line(cells: list[dict]) -> str:
    """Which demonstrations (their sha1), simulator versions and processors the row's cells were measured on, with
    counts."""
    demos, sims, cpus = defaultdict(int), defaultdict(int), defaultdict(int)
    for c in cells:
        demos[c["demos"][:10] if c.get("demos") else "not recorded"] += 1
        versions = (c.get("code") or {}).get("simulators")
        sims["not recorded" if not versions else
             ", ".join(f"{k} {v}" for k, v in sorted(versions.items()) if v is not None)] += 1
        m = (c.get("code") or {}).get("machine")
        cpus["not recorded" if not m else f"{m['cpu']} ({m['torch_cpu_capability']})"] += 1
    return "; ".join(f"{what} " + "; ".join(f"{k}: {v}" for k, v in sorted(counts.items()))
                     for what, counts in (("demonstrations", demos), ("simulators", sims), ("processors", cpus)))


def development_lines(task: str) -> list[str]:
    """The development-seed studies beside a row (never its evaluation seeds), one line each."""
    out, d = [], HERE / task
    for path in sorted(d.glob("tuning*.json")):  # tuning.json: the full grid; tuning_<names>.json: a subset
        t = json.loads(path.read_text())

        def scored(r):
            gap = r.get("audit_gap_mean")
            return f"{r['candidate']} {r['score_mean']:.1f}" + ("" if gap is None else f" (label gap {gap:.3g})")
        verb = "chosen" if path.name == "tuning.json" else "compared"
        out.append(f"Labels {verb} on development seeds {t['seeds']} (`{t['command']}`; mean return over the noise "
                   f"levels, and the labels' audited gap where the truth can be had): "
                   f"{', '.join(scored(r) for r in t['table'])}; best **{t['best']}**.")
    if (d / "constant_dims.json").exists():
        c = json.loads((d / "constant_dims.json").read_text())

        def shown(r):
            succ = "" if r["success_rate"] is None else f" ({100 * r['success_rate']:.0f} %)"
            return f"{r['condition']} {r['return_mean']:.1f}{succ}"
        methods = c.get("methods") or {"bc": {"rows": c["rows"], "command": c["command"]}}  # or the first layout
        for method, m in methods.items():
            out.append(f"`{method}` under a disturbance on chosen dims (development seed {c['seed']}, "
                       f"`{m['command']}`; {len(c['constant_dims'])} of {c['obs_dims']} observation dims constant in "
                       "the demos): "
                       + "; ".join(shown(r) for r in m["rows"]) + ".")
    if (d / "bc_head.json").exists():
        b = json.loads((d / "bc_head.json").read_text())
        out.append(f"BC's action head chosen on development seed {b['seed']} (`recipes/analysis/bc_head_check.py`): "
                   + "; ".join(f"{r['head']}: held-out MSE {r['heldout_mse']:.3g}, return {r['return_mean']:.1f}"
                               for r in b["rows"]) + ".")
    return [x for line in out for x in ("", line)]


NO_MODEL = ("bc", "noisebc")  # methods whose cells need no dynamics model (the rest fit one, or use its labels)


def estimate_lines() -> list[str]:
    path = HERE / "estimate.json"
    if not path.exists():
        return []
    est = json.loads(path.read_text())
    lines = ["## What the campaign costs per task (measured, `recipes/table/estimate.py`)", "",
             f"Command: `{est['command']}`; machine: {est['machine']}. Upper bounds (dynamics at the config's full "
             "epoch count; it usually stops early).", "",
             "| task | transitions | dynamics per seed (min) | BC s/cell | eval steps/s (batch 100) | eval s/cell | "
             "one seed (min) | 10 seeds + width selection (h) | load when measured |",
             "|---|---|---|---|---|---|---|---|---|"]
    total = 0.0
    for task in dict.fromkeys(t for fam in FAMILIES.values() for t in fam):
        r = est["rows"].get(task)
        if r is None:
            continue
        total += r["campaign_s"]
        lines.append(f"| {task} | {r['transitions']} | {r['dyn_s_per_seed_upper'] / 60:.1f} | "
                     f"{r['bc_s_per_cell']:.0f} | "
                     f"{r['eval_steps_per_s']:,.0f} | {r['eval_s_per_cell']:.0f} | {r['seed_s'] / 60:.1f} | "
                     f"{r['campaign_s'] / 3600:.1f} | {r.get('load_1min', '≈ 3')} |")
    lines += ["", f"All measured tasks: about {total / 3600:.0f} CPU-hours on one core; with both cores (two campaign "
              f"workers) about {total / 7200:.0f} hours of wall time.", ""]
    return lines


@dataclass
class RowPrice:
    """What a row's missing cells cost under a protocol, in one worker's CPU seconds (:func:`row_price`).

    ``cells`` prices each missing ``(seed, method)``; a seed in neither ``fitted`` nor a cell that fits a model
    pays ``fit`` once more where the row's fits ran apart from its cells (``campaign.py --prefit``; else 0: a
    model-fitting cell's own time holds its fit)."""

    done: int
    want: int
    cells: dict[tuple[int, str], float]
    fit: float
    fitted: set[int]
    shown: str
    source: str

    def run_seconds(self, seed: int, methods) -> float:
        """One recipe run's price: these methods' missing cells of this seed, and its fit if it still needs one."""
        seconds = sum(self.cells.get((seed, m), 0.0) for m in methods)
        needs_fit = any((seed, m) in self.cells and m not in NO_MODEL for m in methods) and seed not in self.fitted
        return seconds + (self.fit if needs_fit else 0.0)

    @property
    def unfitted(self) -> int:
        return len({seed for seed, m in self.cells if m not in NO_MODEL and seed not in self.fitted}) if self.fit else 0

    @property
    def hours(self) -> float:
        return (sum(self.cells.values()) + self.unfitted * self.fit) / 3600


def estimates() -> dict:
    """``recipes/table/estimate.py``'s measured per-row costs, where it ran."""
    return json.loads((HERE / "estimate.json").read_text())["rows"] if (HERE / "estimate.json").exists() else {}


def row_price(task: str, s: dict, est: dict, protocol_name: str) -> RowPrice:
    """Each missing cell of one row under a protocol, priced (NaN where nothing measured prices the row).

    A missing cell is priced at its own method's measured mean seconds (the seeds after the row's first where
    there are some: the first seed's cells also paid its fits), so a seed whose cheap BC cells landed first does
    not price the CCIL cell that fits the model at BC's time; a method without a cell takes the row's mean
    (later seeds' where there are some), else the estimate; a seed still without a model fit pays one more at the
    recorded prefit fits' mean."""
    seeds, methods = protocol(task, protocol_name, HERE.parents[1] / "recipes" / "configs")
    have = {(c["seed"], c["method"]) for c in s["cells"]}
    want = [(seed, m) for seed in seeds for m in methods]
    done = sum(k in have for k in want)
    missing = [k for k in want if k not in have]
    first = [x for seed, xs in s["seconds_by_seed"].items() if seed == min(s["seconds_by_seed"]) for x in xs]
    later = [x for seed, xs in s["seconds_by_seed"].items() if seed != min(s["seconds_by_seed"]) for x in xs]
    if later:
        per, source = float(np.mean(later)), "later seeds' mean"
        shown = f"{np.mean(first):.0f} / {per:.0f}"
    elif first:
        per, source, shown = float(np.mean(first)), "first seed's mean (upper bound)", f"{np.mean(first):.0f} / –"
        by_estimate = est[task]["campaign_s"] / (PROTOCOL_SEEDS * 5) if task in est else 0.0
        if not any(c["method"] not in NO_MODEL for c in s["cells"]) and by_estimate > per:
            per, source = by_estimate, "estimate (the cells so far fit no model)"  # their mean leaves out every fit
    elif task in est:
        per = est[task]["campaign_s"] / max(PROTOCOL_SEEDS * 5, 1)  # the estimate's 10 seeds × 5 methods
        source, shown = "estimate", "– / –"
    else:
        per, source, shown = math.nan, "not estimated yet", "– / –"  # the row's cells are unpriced: nan hours
    first_seed = min(s["seconds_by_seed"], default=None)

    def priced_by(method: str) -> dict[int, float]:  # the seeds a method's price is the mean of
        own = s["seconds_by_method"].get(method, {})
        return {seed: x for seed, x in own.items() if seed != first_seed} or own

    def price(method: str) -> float:
        own = priced_by(method)
        return float(np.mean(list(own.values()))) if own else per

    prefit = s.get("prefit", {})
    fits = [x for seed, x in prefit.items() if seed >= FIRST_SEED]
    # a model cell of a seed fitted in its own run holds the fit in its time: priced by such cells, a missing
    # seed pays no prefit fit on top (button-press-topdown: seed 40 prefit, seed 41's fit inside its CCIL cell)
    model_seeds = {seed for m in s["seconds_by_method"] if m not in NO_MODEL for seed in priced_by(m)}
    if any(seed not in prefit for seed in model_seeds):
        fits = []
    fitted = {c["seed"] for c in s["cells"] if c["method"] not in NO_MODEL} | set(prefit)
    row = RowPrice(done, len(want), {(seed, m): price(m) for seed, m in missing}, float(np.mean(fits)) if fits
                   else 0.0, fitted, shown, source)
    if fits:
        row.source += f" + {row.unfitted} prefit fits at {row.fit / 60:.0f} min"
    return row


def remaining_hours(task: str, s: dict, est: dict, protocol_name: str) -> tuple[int, int, float, str, str]:
    """``(cells done, cells wanted, worker-hours left, per-cell shown, source)`` of one row (:func:`row_price`)."""
    row = row_price(task, s, est, protocol_name)
    return row.done, row.want, row.hours, row.shown, row.source


def cost_lines(summaries) -> list[str]:
    """What is done and what is left of the table's protocol, in worker-hours, and the paper protocol's price.

    A worker-hour is an hour of one campaign worker as it runs here (one thread, nice): cells record their CPU
    seconds (since 2026-12-24; their wall time before), so the remaining time is in the campaign's own units.
    Cells timed by wall before the table's protocol ran at about two jobs per core: their means are upper bounds."""
    est = estimates()
    lines = ["## Campaign progress: the table's protocol (cells' own time)", "",
             "Cells done and wanted under the table's protocol (`campaign.py --protocol table`), and the worker-hours "
             "left, each missing cell at its own method's measured mean seconds on the row (the seeds after the first "
             "where it has some; a method with no cell yet at the row's mean, from the source in the last column). "
             "Times are CPU seconds where a cell records them (one thread), wall seconds before, timed beside other "
             "jobs at about two per core: upper bounds. A "
             "cell's time holds its seed's model fit when the fit ran inside it; fits run by `campaign.py --prefit` "
             "are added from their records (`<task>/prefit/`).", "",
             "| task | cells done | of | mean s/cell (first seed / later seeds) | remaining worker-hours | from |",
             "|---|---|---|---|---|---|"]
    totals = {"table": 0.0, "paper": 0.0}
    configs = HERE.parents[1] / "recipes" / "configs"
    for task in dict.fromkeys(t for fam in FAMILIES.values() for t in fam):
        if not (configs / f"{task}.json").exists():
            continue
        if task not in ROWS:  # a task the protocol does not run (dmc-walker-walk: no trained expert yet)
            lines.append(f"| {task} | – | – | – | – | not in the protocol (`torchrl_ccil/suite/table.py`) |")
            continue
        s = summaries.get(task) or {"cells": [], "seconds_by_seed": {}, "seconds_by_method": {}, "prefit": {}}
        done, want, hours, shown, source = remaining_hours(task, s, est, "table")
        totals["table"] += 0.0 if math.isnan(hours) else hours
        paper = remaining_hours(task, s, est, "paper")[2]
        totals["paper"] += 0.0 if math.isnan(paper) else paper
        lines.append(f"| {task} | {done} | {want} | {shown} | {fmt(hours)} | {source} |")
    lines += ["", f"Remaining under the table's protocol: about {totals['table']:.0f} worker-hours, "
              f"{totals['table'] / 2:.0f} hours of wall time on the two cores. The paper's protocol "
              f"(`campaign.py --protocol paper`: seeds 40–49 of every method a row's config lists) would cost "
              f"about {totals['paper']:.0f} worker-hours more from here ({totals['paper'] / 2:.0f} hours on two "
              "cores), at the same per-cell means.", ""]
    return lines


def level_of(task: str, noises: list[str]) -> str | None:
    """The noise level a task's headline compares at: the paper's where it ran the task, else the middle one."""
    if task in PAPER_NOISE:
        return str(float(PAPER_NOISE[task]))
    return noises[len(noises) // 2] if noises else None


LEVEL_BAND = 0.05  # "level": the whole paired t interval within ±5 % of the expert's |return| (5 points of success)
MIN_IQM_SEEDS = 2  # tasks in the cross-task interval estimate need at least this many seeds of both methods


def shared_seeds(per, methods, n) -> list[int]:
    """The seeds at noise level ``n`` that every one of ``methods`` has a cell for."""
    sets = [set(per.get(m, {}).get(n, {})) for m in methods]
    return sorted(set.intersection(*sets)) if sets else []


def headline(task: str, per, noises) -> tuple[str | None, int]:
    """``(noise level, value index)`` a row's verdict is read at: return (index 0), success (1) on racing."""
    return level_of(task, noises), 1 if task.startswith("f1tenth") else 0


def paired_at(per, x: str, y: str, n: str, idx: int):
    """``paired_bootstrap`` of method ``x`` against ``y`` at level ``n`` over the seeds both have (value ``idx``;
    success rates in points)."""
    seeds = shared_seeds(per, (x, y), n)
    scale = 100.0 if idx else 1.0
    return paired_bootstrap({k: per[x][n][k][idx] * scale for k in seeds},
                            {k: per[y][n][k][idx] * scale for k in seeds})


def verdict(task: str, s: dict) -> dict | None:
    """The row's CCIL − BC verdict at its headline level, over the seeds both methods share.

    *helps* / *hurts*: the paired Student-t 95 % interval lies above / below zero; *level*: it includes zero and
    lies within ±``LEVEL_BAND`` of the expert's |score| at that level; otherwise *unresolved* (one seed is always
    unresolved)."""
    per = s["per"]
    noises = sorted({n for m in per.values() for n in m}, key=float)
    n, idx = headline(task, per, noises)
    seeds = shared_seeds(per, ("bc", "ccil"), n) if n in noises else []
    if not seeds:
        return None
    scale = 100.0 if idx else 1.0
    out = {"n": n, "seeds": len(seeds), "unit": "success points" if idx else "return",
           "mean": float(np.mean([(per["ccil"][n][k][idx] - per["bc"][n][k][idx]) * scale for k in seeds]))}
    r = paired_at(per, "ccil", "bc", n, idx)
    if r is None:
        return {**out, "word": "unresolved", "lo": None, "hi": None}
    lo, hi = r[4], r[5]
    expert = (s["expert"] or {}).get("eval", {}).get(n)
    band = (LEVEL_BAND * 100.0 if idx else LEVEL_BAND * abs(expert["return_mean"])) if expert else None
    if lo > 0:
        word = "helps"
    elif hi < 0:
        word = "hurts"
    elif band is not None and max(abs(lo), abs(hi)) <= band:
        word = "level"
    else:
        word = "unresolved"
    return {**out, "word": word, "lo": lo, "hi": hi}


def reasons() -> dict:
    """The measured reason, one sentence and a link, for each row where CCIL does not help (hand-written data):
    a string, or ``{"text": ..., "seeds": N}`` for a reason whose numbers were read at N paired seeds, with
    ``"read_on": "<markdown>"`` where they were read on cells the table no longer holds."""
    path = HERE / "reasons.json"
    return json.loads(path.read_text()) if path.exists() else {}


def reason_note(reason, seeds: int) -> str:
    """The reason as the table shows it: one read at fewer seeds than the row has now says so."""
    if reason is None:
        return "not measured yet"
    if isinstance(reason, str):
        return reason
    text, at = reason["text"], reason.get("seeds")
    if reason.get("read_on"):
        return f"{text} *(read on {reason['read_on']})*"
    return text if at is None or at == seeds else f"{text} *(read at {at} seeds; the row has {seeds} now)*"


CONTROL_READING = {  # what CCIL − control says, by the sign its paired interval resolves (+1, 0, -1)
    "noisebc": {1: "CCIL does more than NoiseBC's input noise", 0: "not resolved from NoiseBC's input noise",
                -1: "NoiseBC's input noise does more"},
    "ccil-isotropic": {1: "where the labels point does work (random directions at the same distances do less)",
                       0: "the labels' direction not resolved from random ones", -1: "random directions do more"},
    "ccil-states": {1: "the labels' actions do work (their states with the expert's action do less)",
                    0: "the labels' actions not resolved from the expert's", -1: "the expert's actions do more"},
}


def controls_note(task: str, s: dict, v: dict) -> str:
    """For a row where CCIL helps: CCIL against NoiseBC and the row's control, paired at the headline level, so a
    win says which ingredient does the work (a win counts once its controls are measured beside it)."""
    per, n = s["per"], v["n"]
    idx = 1 if v["unit"] == "success points" else 0
    technique = config_of(task).get("labels", {}).get("technique", "backtrack")
    parts, readings = [], []
    for other in ("noisebc", CONTROL[technique]):
        r = paired_at(per, "ccil", other, n, idx)
        if r is None:
            parts.append(f"CCIL − {other} not measured ({len(shared_seeds(per, ('ccil', other), n))} shared seeds)")
            continue
        parts.append(f"CCIL − {other} {r[0]:+.1f} [{r[4]:+.1f}, {r[5]:+.1f}] ({r[3]})")
        readings.append(CONTROL_READING[other][1 if r[4] > 0 else -1 if r[5] < 0 else 0])
    return f"its controls at n = {n}: " + "; ".join(parts) + (": " + "; ".join(readings) if readings else "")


def glance_lines(summaries) -> list[str]:
    """One line per row: BC, NoiseBC, CCIL at the headline level over the seeds all three share, and the verdict.

    Every mean compared here uses the seeds all compared methods share (the count is shown); each method's own
    unpaired mean over all its seeds is only in the per-task tables."""
    why = reasons()
    lines = ["## Verdicts: does CCIL help BC? (paired over shared seeds)", "",
             "At each row's headline noise level (the paper's where it ran the task, otherwise the middle of the "
             "row's levels; racing: success rate, every other row: return). BC, NoiseBC and CCIL are means over the "
             "seeds all three share (*seeds*); CCIL − BC is paired over the seeds BC and CCIL share (its count in "
             "parentheses) with the paired Student-t 95 % interval (`scipy.stats.t`). Verdict: *helps* / *hurts* "
             "where the interval excludes zero, *level* where it includes zero and lies within ±5 % of the "
             "expert's |score| (±5 success points), else *unresolved*. For each row where CCIL does not help, the "
             "measured reason (`results/table/reasons.json`, linking the measurement); for each where it helps, "
             "CCIL paired against NoiseBC and the row's control at the same level (which ingredient does the "
             "work). Unpaired per-method "
             "means over all their seeds are in the per-task tables below, labelled so.", "",
             "| task | n | seeds | BC | NoiseBC | CCIL | CCIL − BC [t 95 %] (seeds) | verdict "
             "| where CCIL does not help: the measured reason; where it helps: its controls, then the reading |",
             "|---|---|---|---|---|---|---|---|---|"]
    words = defaultdict(list)
    for task in ALL_TASKS:
        s = summaries.get(task)
        if not s or not s["cells"]:
            continue
        v = verdict(task, s)
        if v is None:
            continue
        per, n = s["per"], v["n"]
        idx = 1 if v["unit"] == "success points" else 0
        three = shared_seeds(per, [m for m in ("bc", "noisebc", "ccil") if m in per], n)
        cols = []
        for m in ("bc", "noisebc", "ccil"):
            vals = [per[m][n][k] for k in three] if m in per and three else []
            if not vals:
                cols.append("–")
                continue
            ret = float(np.mean([x[0] for x in vals]))
            succ = [x[1] for x in vals if x[1] is not None]
            cols.append(fmt(ret) + (f" ({100 * np.mean(succ):.0f} %)" if succ else ""))
        diff = (f"{v['mean']:+.1f} [{v['lo']:+.1f}, {v['hi']:+.1f}] ({v['seeds']})" if v["lo"] is not None
                else f"{v['mean']:+.1f} ({v['seeds']})")
        if idx:
            diff += " pts"
        note = reason_note(why.get(task), v["seeds"])
        if v["word"] == "helps":  # its controls, then the reading of its seeds where one is written
            note = controls_note(task, s, v) + (f"; {note}" if task in why else "")
        words[v["word"]].append(task)
        lines.append(f"| {task} | {n} | {len(three)} | " + " | ".join(cols) + f" | {diff} | *{v['word']}* | {note} |")
    judged = {t for ts in words.values() for t in ts}
    waiting = [t for t in ROWS if t not in judged]
    lines += ["", "Rows by verdict: " + "; ".join(f"*{w}* {len(ts)} ({', '.join(ts)})"
                                                  for w, ts in sorted(words.items()))
              + (f"; no seed of BC and CCIL yet {len(waiting)} ({', '.join(waiting)})" if waiting else "") + ".", ""]
    return lines + iqm_lines(summaries)


def iqm_lines(summaries) -> list[str]:
    """The one claim across rows: rliable's IQM of expert-normalized returns, stratified bootstrap over rows.

    A row enters where its expert's return at the headline level is positive (returns that are costs, the
    pendulums' and the drones', have no such normalization) and BC and CCIL share at least ``MIN_IQM_SEEDS``
    seeds there; every row contributes the same number of seeds (the smallest shared count), the first ones."""
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError:
        return ["Across rows: rliable is not installed (`pip install 'torchrl_ccil[analysis]'`), so no interval "
                "estimate is printed.", ""]
    rows = {}
    for task in ALL_TASKS:
        s = summaries.get(task)
        if not s or not s["cells"] or not s["expert"]:
            continue
        v = verdict(task, s)
        if v is None or v["seeds"] < MIN_IQM_SEEDS:
            continue
        exp = s["expert"]["eval"].get(v["n"], {}).get("return_mean")
        if exp is None or exp <= 0:
            continue
        seeds = shared_seeds(s["per"], ("bc", "ccil"), v["n"])
        rows[task] = {m: [s["per"][m][v["n"]][k][0] / exp for k in seeds] for m in ("bc", "ccil")}
    if len(rows) < 2:
        return ["Across rows: fewer than two rows have the seeds for an interval estimate yet.", ""]
    k = min(len(r["bc"]) for r in rows.values())
    scores = {m: np.array([r[m][:k] for r in rows.values()]).T for m in ("bc", "ccil")}  # [seeds, rows]
    # rliable's stratified bootstrap draws from NumPy's global stream (its random_state argument reaches arch, not
    # the draws), so seed that stream here: the same cells give the same table every run
    saved = np.random.get_state()
    np.random.seed(0)
    point, ci = rly.get_interval_estimates(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=5000)
    pair = {"ccil,bc": (scores["ccil"], scores["bc"])}
    p_point, p_ci = rly.get_interval_estimates(pair, probability_of_improvement, reps=5000)
    np.random.set_state(saved)
    return [f"Across rows ({len(rows)} rows, {k} seeds each: {', '.join(rows)}): IQM of the expert-normalized "
            f"return, BC {point['bc'][0]:.3f} [{ci['bc'][0][0]:.3f}, {ci['bc'][1][0]:.3f}], CCIL "
            f"{point['ccil'][0]:.3f} [{ci['ccil'][0][0]:.3f}, {ci['ccil'][1][0]:.3f}]; probability that CCIL "
            f"improves on BC {np.ravel(p_point['ccil,bc'])[0]:.2f} [{np.ravel(p_ci['ccil,bc'])[0]:.2f}, "
            f"{np.ravel(p_ci['ccil,bc'])[1]:.2f}] (rliable, stratified bootstrap, 95 %; rows with returns that are "
            "costs are left out).", ""]


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """rliable's ``metrics.probability_of_improvement`` as one array comparison: each row's Mann-Whitney U ÷ (m·n),
    ``P(X > Y) + ½·P(X = Y)``, averaged over rows. The same number; rliable's calls scipy once per row per bootstrap
    draw: the table's rebuild took 77 s with it, 19 s with this, at 16 rows × 5,000 draws (test: equal to rliable's)."""
    x, y = scores_x[:, None, :], scores_y[None, :, :]  # [runs_x, 1, rows], [1, runs_y, rows]
    return float(np.mean((x > y).mean(axis=(0, 1)) + 0.5 * (x == y).mean(axis=(0, 1))))


FIGURE_COLUMNS = 4


SYMLOG_SPAN = 100.0  # returns reaching past this × the expert's |return| are drawn on a symmetric log axis


def symlog_scale(returns: list[float], expert: float | None) -> float | None:
    """The linear range of a symmetric-log return axis where the returns span orders of magnitude, else None.

    The scale is the expert's |return| (its median |return| over the panel where there is no expert): returns
    within it stay linear, and a policy that diverges to 1e7× the expert's cost no longer flattens the others."""
    values = np.abs(np.asarray([r for r in returns if r is not None and np.isfinite(r)], dtype=float))
    if values.size == 0:
        return None
    ref = abs(expert) if expert else float(np.median(values))
    return ref if ref > 0 and values.max() > SYMLOG_SPAN * ref else None


def figures(summaries) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    out = []
    for fam, tasks in FAMILIES.items():
        tasks = [t for t in tasks if t in summaries and summaries[t]["cells"]]
        if not tasks:
            continue
        has_success = {t: any(c["eval"][n].get("success_rate") is not None for c in summaries[t]["cells"]
                              for n in c["eval"]) for t in tasks}
        rows = 2 if any(has_success.values()) else 1
        cols = min(len(tasks), FIGURE_COLUMNS)  # a long family wraps: eight panels in a row are unreadable
        blocks = -(-len(tasks) // cols)
        fig, axes = plt.subplots(rows * blocks, cols, figsize=(max(3.6 * cols, 5.0), 3.2 * rows * blocks),
                                 squeeze=False)

        def ax(row: int, j: int):  # task j's return (row 0) or success (row 1) panel
            return axes[(j // cols) * rows + row, j % cols]
        for j, t in enumerate(tasks):
            s = summaries[t]
            noises = sorted({n for m in s["per"].values() for n in m}, key=float)
            methods = [m for m in METHOD_ORDER if m in s["per"]]
            expert = {n: e["return_mean"] for n, e in (s["expert"] or {}).get("eval", {}).items()}
            # every seed's return in the panel, and the expert's: the panel's scale
            returns = [v[0] for m in methods for n in noises for v in s["per"][m].get(n, {}).values()]
            linthresh = symlog_scale(returns + [expert[n] for n in noises if n in expert], expert.get("0.0"))
            for k, m in enumerate(methods):
                for row, idx in ((0, 0), (1, 1)):
                    if row == 1 and (rows == 1 or not has_success[t]):
                        continue
                    xs, ys, es, dots_x, dots_y = [], [], [], [], []
                    scale = 100 if idx else 1
                    for i, n in enumerate(noises):
                        vals = [v[idx] for v in s["per"][m].get(n, {}).values() if v[idx] is not None]
                        if vals:
                            x = i + (k - (len(methods) - 1) / 2) * min(0.12, 0.8 / len(methods))
                            xs.append(x)
                            ys.append(np.mean(vals) * scale)
                            if row == 0 and linthresh:  # a std of values orders apart reaches past 0: the range
                                es.append((np.mean(vals) - min(vals), max(vals) - np.mean(vals)))
                            else:
                                es.append((np.std(vals, ddof=1) if len(vals) > 1 else 0.0) * scale)
                            # every seed as a dot: racing's and the pendulum's outcomes are bimodal, which a
                            # mean ± std bar hides (it reaches below 0 % success)
                            dots_x += list(x + np.linspace(-0.035, 0.035, len(vals)))
                            dots_y += [v * scale for v in vals]
                    # one colour per method in every panel (the legend sits in the last one only)
                    color = f"C{METHOD_ORDER.index(m) % 10}"
                    ax(row, j).plot(dots_x, dots_y, ".", ms=3, alpha=0.35, color=color)
                    yerr = np.asarray(es).T if es and np.ndim(es[0]) else es
                    ax(row, j).errorbar(xs, ys, yerr=yerr, fmt="o", capsize=2, label=m, ms=4, lw=0.8,
                                          color=color, markeredgecolor="k", markeredgewidth=0.5)
            if s["expert"]:
                ev = [s["expert"]["eval"].get(n) for n in noises]
                ax(0, j).plot(range(len(noises)), [e["return_mean"] if e else np.nan for e in ev], "k--", lw=1,
                                label="expert")
            if linthresh:  # a policy that flies off returns 1e7× the expert's: on a linear axis the rest is a line
                ax(0, j).set_yscale("symlog", linthresh=linthresh)
                ax(0, j).set_title(f"{t}\n(symlog, linear within ±{linthresh:.3g}; bars: the seeds' range)",
                                   fontsize=8)
            for row in range(rows):
                ax(row, j).set_xticks(range(len(noises)))
                ax(row, j).set_xticklabels([f"n={n}" for n in noises], fontsize=7)
            if not linthresh:
                ax(0, j).set_title(t, fontsize=9)
            if j % cols == 0:
                ax(0, j).set_ylabel("return (mean ± std over seeds)")
            if rows == 2:
                if j % cols == 0:
                    ax(1, j).set_ylabel("success % (mean ± std)")
                ax(1, j).set_ylim(-4, 104)  # a rate: the std bar of bimodal seeds is cut at its range
                if not has_success[t]:
                    ax(1, j).axis("off")
        for j in range(len(tasks), blocks * cols):  # the last block's empty places
            for row in range(rows):
                ax(row, j).axis("off")
        legend = {}  # every method of the family, whichever panel has it
        for ax in axes.flat:
            for handle, label in zip(*ax.get_legend_handles_labels()):
                legend.setdefault(label, handle)
        fig.legend(list(legend.values()), list(legend), fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
        fig.suptitle(f"{fam} (mean ± std over seeds, each seed a faint dot; dashed: expert)", fontsize=9)
        fig.tight_layout()
        name = "fig_" + fam.split()[0].lower() + ".png"
        fig.savefig(HERE / name, dpi=110, bbox_inches="tight")  # the legend sits right of the panels
        plt.close(fig)
        out.append(f"![{fam}](table/{name})")
    return out


# scripts that lived in results/ until 0.2: the commands recorded in older measurements, shown where they are now
MOVED = {f"results/table/{n}.py": f"recipes/{d}/{n}.py" for d, names in (
    ("table", ("campaign", "summarize", "estimate", "tune_labels")),
    ("analysis", ("bc_head_check", "constant_dims", "drone_rollout", "label_conflict", "label_feasibility",
                  "label_geometry", "large_steps", "model_skill"))) for n in names}
MOVED |= {f"results/trust/{n}.py": f"recipes/trust/{n}.py" for n in ("select_models", "audit_filter", "summarize")}


def moved(text: str) -> str:
    for old, new in MOVED.items():
        text = text.replace(old, new)
    return text


README_START, README_END = "<!-- verdicts: written by recipes/table/summarize.py -->", "<!-- /verdicts -->"


def readme_verdict_lines(verdicts: dict) -> list[str]:
    """The README's results list: one line per verdict, the rows and their paired CCIL − BC at the headline level."""
    def one(t: str, v: dict) -> str:
        unit = " pts" if v["unit"] == "success points" else ""
        return f"{t} ({v['mean']:+.0f}{unit} [{v['lo']:+.0f}, {v['hi']:+.0f}], {v['seeds']} seeds)"
    lines = []
    for word in ("helps", "hurts", "level"):
        rows = [one(t, v) for t, v in verdicts.items() if v["word"] == word]
        lines.append(f"- *{word}*: " + ("; ".join(rows) if rows else "no row yet") + ".")
    rows = [f"{t} ({v['seeds']})" for t, v in verdicts.items() if v["word"] == "unresolved"]
    if rows:
        lines.append(f"- *unresolved* (seeds so far): {', '.join(rows)}.")
    waiting = [t for t in ROWS if t not in verdicts]
    if waiting:
        lines.append(f"- *no paired seed yet*: {', '.join(waiting)}.")
    return lines


def readme_verdicts(verdicts: dict) -> None:
    """Rewrite the README's list between its markers (left alone where the README has none)."""
    path = ROOT / "README.md"
    text = path.read_text() if path.exists() else ""
    if README_START not in text or README_END not in text:
        return
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    path.write_text(head + README_START + "\n" + "\n".join(readme_verdict_lines(verdicts)) + "\n" + README_END + tail)


def main() -> None:
    summaries = {t: summarize_task(t) for t in dict.fromkeys(TABLE1 + REST + ALL_TASKS)
                 if (HERE / t / "cells").exists()}
    lines = [
        "# The results table: every task, BC vs NoiseBC vs CCIL, with controls",
        "",
        "Generated by `python recipes/table/summarize.py` from the cells in `results/table/<task>/cells/` "
        "(written by `nice -n 10 python recipes/table/campaign.py`, i.e. `python recipes/bc_ccil.py --task T "
        "--preset paper --seeds S --resume` per task and seed). Do not edit by hand.",
        "",
        "**Protocol** (fixed before any of its results, issue 36; `python recipes/table/campaign.py`, i.e. "
        "`--protocol table`): on every row, seeds 40–44 of `bc`, `noisebc`, `ccil` and the row's control "
        "(`ccil-states` where the labels are disturbed-action, `ccil-isotropic` where they are backtrack); racing "
        "(`f1tenth`) seeds 40–59 of the same four, whose per-seed outcomes are bimodal (0 % or > 50 %). The other "
        "methods stay at the seeds they have. Each seed is 100 episodes per noise level, disturbance "
        "`(1 − n)·x + n·u` on sensors and actuators; per-task settings and every deviation from the authors' in "
        "`recipes/configs/<task>.json` (and `config.json` beside the cells). BC width chosen per method among "
        "64×64 and 256×256 on development seed 1; every BC policy has a tanh head into the action box and trains "
        "30,000 steps on a cosine schedule (validation loss on a held-out 10 % of each method's own rows is "
        "recorded). The paper's protocol (seeds 40–49 of every method) stays available as `campaign.py "
        "--protocol paper`, priced below. Returns: mean ± sample std over seeds of each seed's mean episode "
        "return; success rates (in parentheses) where the task defines one. The slack rows' cells made with 0.1's "
        "`slack` are kept apart (`results/table/cells_slack_v0.md`), and so are Ant's first CCIL cells, which held no "
        "label (`results/table/cells_no_labels.md`), and the 154 cells made before 2026-12-21 15:40, which do not "
        "come out the same on the current inputs (`results/table/cells_other_inputs.md`): the protocol measures them "
        "again.",
        "",
        "Methods: `bc`; `noisebc` (the authors' NoiseBC, 1e-4·U[0,1) on half of each batch); `noisebc-matched` "
        "(Gaussian input noise on every row, mean norm = that seed's mean CCIL label distance); `ccil`; "
        "`ccil-states` (CCIL's label states with the source transition's expert action); `ccil-isotropic` (each "
        "label's displacement from its source state turned to a random direction, same standardized length, with the "
        "source's expert action: where backtrack labels make `ccil-states` = `ccil`, it tells *where* the labels lie "
        "from any state as near); `ccil-unreg` "
        "(unregularized model); `ccil-online` (`rb.append_transform(CCILAugment(...))`, fresh labels per batch); "
        "`ccil-filtered` (an ensemble of 5 of the same model; labels whose members disagree more than at the p95 of "
        "the expert rows are dropped, counted `uncertain`; on the rows where plain CCIL did not beat BC at seed 40 "
        "and on the wall pendulum); `ccil-selected` (the model the paper's bound picks among its grid on a "
        "development seed, `results/trust/<task>_selection.json`, where it differs from the authors' config).",
        "",
    ]
    lines += glance_lines(summaries) + estimate_lines() + cost_lines(summaries)
    lines += figures(summaries) + [""]
    for fam, tasks in FAMILIES.items():
        lines += [f"## {fam}", ""]
        for t in tasks:
            if t in summaries and summaries[t]["cells"]:
                lines += task_section(t, summaries[t])
            else:
                lines += [f"### {t}", "", "No cells yet."] + development_lines(t) + [""]
    reading = HERE / "reading.md"  # the hand-written reading of the numbers above, kept apart from derived text
    if reading.exists():
        lines += [reading.read_text().rstrip(), ""]
    (ROOT / "results" / "table.md").write_text(moved("\n".join(lines)) + "\n")
    # each row's verdict as data (recipes/table/diagnose_rows.py sets the reports beside it); "relative": the
    # paired CCIL − BC mean ÷ the expert's |score| at that level (success points ÷ 100 on racing)
    out = {}
    for t, s in summaries.items():
        v = verdict(t, s) if s["cells"] else None
        if v:
            expert = (s["expert"] or {}).get("eval", {}).get(v["n"])
            scale = 100.0 if v["unit"] == "success points" else abs(expert["return_mean"]) if expert else None
            out[t] = v | {"relative": v["mean"] / scale if scale else None}
    (HERE / "verdicts.json").write_text(json.dumps(out, indent=1) + "\n")
    readme_verdicts(out)
    print(f"wrote results/table.md ({sum(len(s['cells']) for s in summaries.values())} cells)")


if __name__ == "__main__":
    main()
