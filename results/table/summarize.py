"""Rebuild results/table.md and the per-family figures from the committed cells.

    python results/table/summarize.py

Reads ``results/table/<task>/cells/*.json`` (one per task, seed, method, written by
``recipes/bc_ccil.py --preset paper``), ``expert.json`` and ``config.json`` beside them.
Everything in the table is derived from those files; nothing is typed in by hand except
the paper's published numbers (reference-facts §5), which are labelled as such.
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
from campaign import REST, TABLE1  # noqa: E402

METHOD_ORDER = ("bc", "noisebc", "noisebc-matched", "ccil", "ccil-states", "ccil-isotropic", "ccil-unreg",
                "ccil-online", "ccil-filtered", "ccil-selected")
PROTOCOL_SEEDS = 10
FIRST_SEED = 40  # the protocol's seeds are 40-49; lower ones are development seeds
FAMILIES = {
    "MuJoCo locomotion": ("hopper", "walker2d", "halfcheetah", "ant"),
    "MetaWorld": ("coffee-pull", "button-press-topdown", "coffee-push", "drawer-close", "drawer-open",
                  "window-close", "push", "soccer"),
    "Drone": ("drone-hover", "drone-circle", "drone-gate"),
    "Racing": ("f1tenth",),
    "Pendulum": ("pendulum", "pendulum-wall"),
    "DeepMind Control": ("dmc-cartpole-swingup", "dmc-reacher-easy", "dmc-finger-spin", "dmc-walker-walk"),
}
# The paper's Table 1 (returns under its per-task noise) and Table 2 (racing success), reference-facts §5
PAPER = {
    "hopper": {"expert": 3234.30, "bc": (1983.98, 672.66), "noisebc": (1563.56, 1012.02), "ccil": (2631.25, 303.86)},
    "walker2d": {"expert": 4592.30, "bc": (1922.55, 1410.09), "noisebc": (2893.21, 1076.89), "ccil": (3538.48, 573.23)},
    "ant": {"expert": 3879.70, "bc": (2965.20, 202.71), "noisebc": (3776.65, 442.13), "ccil": (3338.35, 474.17)},
    "halfcheetah": {"expert": 12135.00, "bc": (1798.98, 791.89), "noisebc": (2044.24, 291.59),
                    "ccil": (8893.81, 472.70)},
    "coffee-pull": {"expert": 4409.95, "bc": (3552.59, 233.41), "noisebc": (3072.86, 785.91),
                    "ccil": (4168.46, 192.98)},
    "button-press-topdown": {"expert": 3895.82, "bc": (3693.02, 104.99), "noisebc": (3663.44, 63.10),
                             "ccil": (3775.22, 91.24)},
    "coffee-push": {"expert": 4488.29, "bc": (1288.19, 746.37), "noisebc": (2551.11, 857.79),
                    "ccil": (2484.19, 976.03)},
    "drawer-close": {"expert": 4329.34, "bc": (3247.06, 468.73), "noisebc": (4226.71, 18.90), "ccil": (4145.45, 76.23)},
}
PAPER_RACING_SUCCESS = {"expert": 1.0, "bc": 0.319, "noisebc": 0.392, "ccil": 0.564}
# The paper's evaluation noise per task (reference-facts §4; the registry's middle level): Table 1's returns are at it
PAPER_NOISE = {"hopper": 0.01, "walker2d": 0.03, "halfcheetah": 0.005, "ant": 1e-4,
               **{t: 3e-4 for t in FAMILIES["MetaWorld"] + FAMILIES["Drone"]}}
ALL_TASKS = tuple(dict.fromkeys(t for fam in FAMILIES.values() for t in fam))


def load(task: str):
    d = HERE / task
    cells = [json.loads(p.read_text()) for p in sorted((d / "cells").glob("*.json"))]
    recorded = [c for c in cells if "config" in c]
    for c in recorded[1:]:  # the recipe refuses to write such a row; a hand-copied cell could still make one
        first = recorded[0]["config"]
        odd = sorted(k for k in first.keys() & c["config"].keys() if first[k] != c["config"][k])
        if odd:
            raise SystemExit(f"{d / 'cells'}: seed {c['seed']} {c['method']} was measured under other settings "
                             f"({', '.join(odd)}) than seed {recorded[0]['seed']} {recorded[0]['method']}; a row is "
                             f"one configuration: move the odd cells out.")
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
    audits = defaultdict(list)
    geometry = defaultdict(list)
    novelty = defaultdict(list)
    models = defaultdict(list)
    isotropic = []
    for c in cells:
        seconds[c["method"]].append(c.get("seconds", 0.0))
        if "identical_to" not in c:  # a reused twin cost nothing
            seconds_by_seed[c["seed"]].append(c.get("seconds", 0.0))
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
            "seconds_by_seed": dict(seconds_by_seed), "prefit": prefit,
            "prefit_estimated": prefit_estimated, "audits": audits,
            "geometry": geometry, "novelty": novelty, "models": models, "isotropic": isotropic}


def task_section(task, s) -> list[str]:
    per, expert, config = s["per"], s["expert"], s["config"]
    noises = list(config["eval"]["noise"]) if config else sorted({n for m in per.values() for n in m}, key=float)
    noises = [str(float(n)) for n in noises]
    has_success = any(v[1] is not None for m in per.values() for nn in m.values() for v in nn.values())
    lines = [f"### {task}", ""]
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
    first = next((c["audit"] for c in s["cells"] if "audit" in c), None)
    if first is not None and not first.get("available", True):
        lines += ["", f"No label audit: {first['reason']}."]
    lines.append("")
    return lines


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
        out.append(f"BC's action head chosen on development seed {b['seed']} (`results/table/bc_head_check.py`): "
                   + "; ".join(f"{r['head']}: held-out MSE {r['heldout_mse']:.3g}, return {r['return_mean']:.1f}"
                               for r in b["rows"]) + ".")
    return [x for line in out for x in ("", line)]


NO_MODEL = ("bc", "noisebc")  # methods whose cells need no dynamics model (the rest fit one, or use its labels)


def estimate_lines() -> list[str]:
    path = HERE / "estimate.json"
    if not path.exists():
        return []
    est = json.loads(path.read_text())
    lines = ["## What the campaign costs per task (measured, `results/table/estimate.py`)", "",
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


def cost_lines(summaries) -> list[str]:
    """What is done and what is left, in worker-hours, for every task of the campaign.

    A worker-hour is an hour of one campaign worker as it runs here (one thread, nice, beside the
    other worker and whatever else shares the two cores): cells record their wall time, so the
    remaining time is in the campaign's own units, not in quiet-machine CPU time.
    """
    est = json.loads((HERE / "estimate.json").read_text())["rows"] if (HERE / "estimate.json").exists() else {}
    lines = ["## Campaign progress (cells' own wall time, `nice`, beside the campaign's other jobs)", "",
             "A cell's time holds its own seed's model fit when the fit ran inside it; the BC width selection on the "
             "development seed runs before any cell's clock starts (paid once, with seed 40) and is in none. Fits "
             "that ran by `campaign.py --prefit` are in no cell: their recorded times (`<task>/prefit/`) are added, "
             "one fit per protocol seed still without one. While only seed 40 has run, its mean is an upper bound "
             "(those cells often ran beside two other jobs); tasks with no cell yet take the estimate above.", "",
             "| task | cells done | of | mean s/cell (seed 40 / later seeds) | remaining worker-hours | from |",
             "|---|---|---|---|---|---|"]
    total, upper = 0.0, False
    configs = HERE.parents[1] / "recipes" / "configs"
    for task in dict.fromkeys(t for fam in FAMILIES.values() for t in fam):
        path = configs / f"{task}.json"
        if not path.exists():
            continue
        config = json.loads(path.read_text())  # the methods and labels the campaign runs now
        s = summaries.get(task) or {"cells": [], "seconds_by_seed": {}, "prefit": {}}
        methods = config.get("methods", list(METHOD_ORDER[:5]))
        want, done = PROTOCOL_SEEDS * len(methods), len(s["cells"])
        # with backtrack labels ccil-states reuses ccil's cell (no cost): only the paid cells are left to run
        twin = config.get("labels", {}).get("technique") == "backtrack" and "ccil-states" in methods
        to_pay = PROTOCOL_SEEDS * (len(methods) - twin) - sum("identical_to" not in c for c in s["cells"])
        first = [x for seed, xs in s["seconds_by_seed"].items() if seed == min(s["seconds_by_seed"]) for x in xs]
        later = [x for seed, xs in s["seconds_by_seed"].items() if seed != min(s["seconds_by_seed"]) for x in xs]
        if later:
            per = float(np.mean(later))
            remaining, source = max(to_pay, 0) * per / 3600, "later seeds' mean"
            shown = f"{np.mean(first):.0f} / {per:.0f}"
        elif first:
            per = float(np.mean(first))
            remaining, source, upper = max(to_pay, 0) * per / 3600, "seed 40's mean (upper bound)", True
            shown = f"{per:.0f} / –"
            fitted = any(c["method"] not in NO_MODEL for c in s["cells"])
            if not fitted and task in est:  # only BC-type cells so far: their mean leaves out every model fit
                paid = PROTOCOL_SEEDS * (len(methods) - twin)
                by_estimate = est[task]["campaign_s"] / 3600 * max(to_pay, 0) / paid
                if by_estimate > remaining:
                    remaining, source = by_estimate, "estimate (the cells so far fit no model)"
        elif task in est:
            remaining, shown = est[task]["campaign_s"] / 3600, "– / –"
            source = "estimate" + (f" (its 5 methods; the config runs {len(methods)})" if len(methods) != 5 else "")
        else:
            lines.append(f"| {task} | 0 | {want} | – / – | not estimated yet | – |")
            continue
        fits = [x for seed, x in s.get("prefit", {}).items() if seed >= FIRST_SEED]
        if fits:  # each protocol seed still without its fit pays one more, at the measured fits' mean
            fitted = {c["seed"] for c in s["cells"] if c["method"] not in NO_MODEL} | set(s["prefit"])
            left = PROTOCOL_SEEDS - len({seed for seed in fitted if seed >= FIRST_SEED})
            remaining += max(left, 0) * float(np.mean(fits)) / 3600
            guessed = [seed for seed in s.get("prefit_estimated", []) if seed >= FIRST_SEED]
            source += (f" + {max(left, 0)} prefit fits at {np.mean(fits) / 60:.0f} min"
                       + (f" (seed {', '.join(map(str, guessed))}'s fit time estimated, not measured)" if guessed
                          else ""))
        total += remaining
        lines.append(f"| {task} | {done} | {want} | {shown} | {remaining:.1f} | {source} |")
    lines += ["", f"Remaining: about {total:.0f} worker-hours (cells' wall time under the campaign's load), about "
              f"{total / 2:.0f} hours of wall time on the two cores (cells timed at about two jobs per core; "
              "more workers share the same cores, so they change the order, not the total)"
              + (" (upper bounds where only seed 40 has run)" if upper else "") + ".",
              "", "Each working session here has about 3 hours on these two cores and may start from a fresh "
              "checkout (the runs/ directory, with every resume file, carried over to the last three sessions but "
              "is not guaranteed to), so the plan counts only stages that finish within a session: a row's seed "
              "is one session's work at most (the drones' two 512×512 "
              "fits on 216,000 rows, the longest, take about 2 hours of one core), and the total is some "
              f"{total / 5:.0f} sessions at about 5 worker-hours each."]
    return lines + [""]


def level_of(task: str, noises: list[str]) -> str | None:
    """The noise level a task's headline compares at: the paper's where it ran the task, else the middle one."""
    if task in PAPER_NOISE:
        return str(float(PAPER_NOISE[task]))
    return noises[len(noises) // 2] if noises else None


def glance_lines(summaries) -> list[str]:
    """One line per task with cells: BC, NoiseBC and CCIL at the task's headline level, CCIL − BC with its interval.

    The issue's goals as measured statements: "CCIL ≥ BC" holds for a task unless the 95 % interval of the
    paired difference lies below zero; "best of three" is the highest seed-mean return among BC, NoiseBC, CCIL.
    """
    lines = ["## At a glance: BC, NoiseBC and CCIL at each task's headline noise level", "",
             "The paper's evaluation noise where it ran the task (Table 1's level), otherwise the middle of the task's "
             "levels. Mean return over seeds (success in parentheses where the task defines one); CCIL − BC: paired "
             "over seeds, 95 % bootstrap interval (needs ≥ 2 seeds), and a ✓ / ✗ where the paired t interval also "
             "excludes zero (at a few seeds the bootstrap is only the range of the seeds' differences); the larger "
             "level's difference beside it. Every method and level is in the per-task tables below.", "",
             "| task | seeds | n | BC | NoiseBC | CCIL | CCIL − BC | best of the three | CCIL − BC at the largest n |",
             "|---|---|---|---|---|---|---|---|---|"]
    t1 = {"measured": 0, "resolved_loss": 0, "best": 0, "resolved": 0}
    for task in ALL_TASKS:
        s = summaries.get(task)
        if not s or not s["cells"]:
            continue
        per = s["per"]
        noises = sorted({n for m in per.values() for n in m}, key=float)
        n = level_of(task, noises)
        if n not in noises or not all(m in per and per[m].get(n) for m in ("bc", "ccil")):
            continue
        means, cols = {}, []
        for m in ("bc", "noisebc", "ccil"):
            vals = list(per.get(m, {}).get(n, {}).values())
            if not vals:
                cols.append("–")
                continue
            means[m] = float(np.mean([v[0] for v in vals]))
            succ = [v[1] for v in vals if v[1] is not None]
            cols.append(fmt(means[m]) + (f" ({100 * np.mean(succ):.0f} %)" if succ else ""))

        def diff(level):
            a = {k: v[0] for k, v in per["ccil"].get(level, {}).items()}
            b = {k: v[0] for k, v in per["bc"].get(level, {}).items()}
            r = paired_bootstrap(a, b)
            if r is None:
                seeds = sorted(set(a) & set(b))
                return (f"{a[seeds[0]] - b[seeds[0]]:+.1f} (1 seed)" if seeds else "–"), None
            mark = " ✓" if r[4] > 0 else (" ✗" if r[5] < 0 else "")
            return f"{r[0]:+.1f} [{r[1]:+.1f}, {r[2]:+.1f}]{mark}", r

        shown, r = diff(n)
        best = max(means, key=means.get)
        nseeds = len(set(per["ccil"][n]) & set(per["bc"][n]))
        largest = noises[-1]
        lines.append(f"| {task} | {nseeds} | {n} | " + " | ".join(cols) + f" | {shown} | {best} | "
                     + (diff(largest)[0] if largest != n else "–") + " |")
        if task in TABLE1:
            t1["measured"] += 1
            t1["best"] += best == "ccil"
            if r is not None:
                t1["resolved"] += 1
                t1["resolved_loss"] += r[5] < 0
    goals = []
    for task in FAMILIES["Drone"]:  # the goal: CCIL within 10 % of the expert's return where BC is not
        s = summaries.get(task)
        n = str(float(PAPER_NOISE[task]))
        if not s or not s["expert"] or n not in s["expert"]["eval"] or not all(
                s["per"].get(m, {}).get(n) for m in ("bc", "ccil")):
            continue
        exp = s["expert"]["eval"][n]["return_mean"]
        ret = {m: float(np.mean([v[0] for v in s["per"][m][n].values()])) for m in ("bc", "ccil")}
        gap = {m: abs(ret[m] - exp) / abs(exp) for m in ret}
        # a policy that flies off misses by orders of magnitude: a percentage that large reads as noise
        off = {m: f"{100 * g:.0f} %" if g < 10 else f"{g:.2g}× the expert's |return|" for m, g in gap.items()}
        goals.append(f"{task} at n = {n}: return CCIL {ret['ccil']:.4g}, BC {ret['bc']:.4g} against the expert's "
                     f"{exp:.4g} (off by {off['ccil']} and {off['bc']}; the goal: CCIL within 10 % where BC is not)")
    s = summaries.get("f1tenth")
    if s and s["cells"]:  # the goal: racing success ≥ 56.4 % (the paper's CCIL) against its BC 31.9 %
        for n in ("0.0002", "0.0004", "0.0008"):
            rates = {m: [v[1] for v in s["per"].get(m, {}).get(n, {}).values() if v[1] is not None]
                     for m in ("bc", "ccil")}
            if all(rates.values()):
                goals.append(f"f1tenth at n = {n}: success CCIL {100 * np.mean(rates['ccil']):.0f} %, BC "
                             f"{100 * np.mean(rates['bc']):.0f} % (the goal: CCIL ≥ 56.4 %, the paper's; "
                             "its BC 31.9 %)")
    lines += ["", f"Table 1's eight tasks: {t1['measured']} with cells; CCIL best of BC / NoiseBC / CCIL (seed means) "
              f"on {t1['best']} of them (the goal: ≥ 5 of 8; the paper: 4 of 8); CCIL − BC paired (≥ 2 seeds) on "
              f"{t1['resolved']}, a loss whose t interval excludes zero on {t1['resolved_loss']} (the goal: none).", ""]
    if goals:
        lines += [f"- {g}" for g in goals] + [""]
    return lines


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
        fig, axes = plt.subplots(rows, len(tasks), figsize=(max(3.6 * len(tasks), 5.0), 3.2 * rows), squeeze=False)
        for j, t in enumerate(tasks):
            s = summaries[t]
            noises = sorted({n for m in s["per"].values() for n in m}, key=float)
            methods = [m for m in METHOD_ORDER if m in s["per"]]
            for k, m in enumerate(methods):
                for row, idx in ((0, 0), (1, 1)):
                    if row == 1 and (rows == 1 or not has_success[t]):
                        continue
                    xs, ys, es = [], [], []
                    for i, n in enumerate(noises):
                        vals = [v[idx] for v in s["per"][m].get(n, {}).values() if v[idx] is not None]
                        if vals:
                            xs.append(i + (k - len(methods) / 2) * 0.08)
                            ys.append(np.mean(vals) * (100 if idx else 1))
                            es.append((np.std(vals, ddof=1) if len(vals) > 1 else 0.0) * (100 if idx else 1))
                    # one colour per method in every panel (the legend sits in the last one only)
                    axes[row, j].errorbar(xs, ys, yerr=es, fmt="o", capsize=3, label=m, ms=4,
                                          color=f"C{METHOD_ORDER.index(m) % 10}")
            if s["expert"]:
                ev = [s["expert"]["eval"].get(n) for n in noises]
                axes[0, j].plot(range(len(noises)), [e["return_mean"] if e else np.nan for e in ev], "k--", lw=1,
                                label="expert")
            for row in range(rows):
                axes[row, j].set_xticks(range(len(noises)))
                axes[row, j].set_xticklabels([f"n={n}" for n in noises], fontsize=7)
            axes[0, j].set_title(t, fontsize=9)
            axes[0, 0].set_ylabel("return (mean ± std over seeds)")
            if rows == 2:
                axes[1, 0].set_ylabel("success % (mean ± std)")
                if not has_success[t]:
                    axes[1, j].axis("off")
        legend = {}  # every method of the family, whichever panel has it
        for ax in axes.flat:
            for handle, label in zip(*ax.get_legend_handles_labels()):
                legend.setdefault(label, handle)
        fig.legend(list(legend.values()), list(legend), fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
        fig.suptitle(f"{fam} (mean ± std over seeds; dashed: expert)", fontsize=9)
        fig.tight_layout()
        name = "fig_" + fam.split()[0].lower() + ".png"
        fig.savefig(HERE / name, dpi=110, bbox_inches="tight")  # the legend sits right of the panels
        plt.close(fig)
        out.append(f"![{fam}](table/{name})")
    return out


def main() -> None:
    summaries = {t: summarize_task(t) for t in dict.fromkeys(TABLE1 + REST + ALL_TASKS)
                 if (HERE / t / "cells").exists()}
    lines = [
        "# The results table: every task, BC vs NoiseBC vs CCIL, with controls",
        "",
        "Generated by `python results/table/summarize.py` from the cells in `results/table/<task>/cells/` "
        "(written by `nice -n 10 python results/table/campaign.py`, i.e. `python recipes/bc_ccil.py --task T "
        "--preset paper --seeds S --resume` per task and seed). Do not edit by hand.",
        "",
        "Protocol: evaluation seeds 40–49 (the table fills one seed of every task at a time), 100 episodes per seed "
        "and noise level, disturbance `(1 − n)·x + n·u` on sensors and actuators; per-task settings and every "
        "deviation from the authors' in `recipes/configs/<task>.json` (and `config.json` beside the cells). "
        "BC width chosen per method among 64×64 and 256×256 on development seed 1; every BC policy has a tanh head "
        "into the action box and trains 30,000 steps on a cosine schedule (validation loss on a held-out 10 % of "
        "each method's own rows is recorded). Returns: mean ± sample std over seeds of each seed's mean episode "
        "return; success rates (in parentheses) where the task defines one.",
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
    (ROOT / "results" / "table.md").write_text("\n".join(lines) + "\n")
    print(f"wrote results/table.md ({sum(len(s['cells']) for s in summaries.values())} cells)")


if __name__ == "__main__":
    main()
