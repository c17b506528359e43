"""Label generation speed: this library vs the authors' per-transition loop vs one bare forward pass.

    python benchmarks/augment_speed.py            # full run (a few minutes on 2 cores)
    python benchmarks/augment_speed.py --quick    # under a minute
    python benchmarks/augment_speed.py --json     # last line: one JSON object
    python benchmarks/augment_speed.py --device cuda

Every figure is a ratio measured side by side in this process, on the same model and
data: a residual MLP 512×512 on Hopper's dimensions (11-dim state, 3-dim action), fitted
on the paper's D4RL Hopper subset from ``../shared/data/ccil-reference/`` when present,
else on synthetic data of the same size (~24k transitions). Rates are labels per second,
medians over repeats; the baseline loop runs on a subset of rows (its rate per label
does not depend on how many rows it is given).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from hopper_data import hopper_sized_data  # noqa: E402
from reference_loop import ReferenceLoop  # noqa: E402

from torchrl_ccil import CCILAugment  # noqa: E402
from torchrl_ccil.data import make_replay_buffer  # noqa: E402
from torchrl_ccil.dynamics import as_residual_function  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
p.add_argument("--device", default="cpu")
p.add_argument("--repeats", type=int, default=3)
p.add_argument("--epochs", type=int, default=5, help="dynamics training epochs (the speed does not depend on the fit)")
p.add_argument("--baseline-rows", type=int, default=1000)
args = p.parse_args()
if args.quick:
    args.repeats, args.epochs, args.baseline_rows = 1, 1, 20
dev = torch.device(args.device)
torch.manual_seed(0)

# ---------------------------------------------------------------- data and model
data, source = hopper_sized_data()
if args.quick:
    data = data[:500]  # a smoke run: every path once, not a measurement
rb = make_replay_buffer(data, batch_size=256)
fit = CCILAugment(hidden_sizes=(512, 512), lipschitz="sampled", L=2.0, lam=5e-4, sigma=3e-4, epochs=args.epochs,
                  device=dev, progress=False).fit(rb)
model, report = fit.dynamics, fit.report
f = as_residual_function(model)
obs, act, nxt = (data[k].to(dev) for k in ("observation", "action", ("next", "observation")))
N = obs.shape[0]
EPS = 10.0  # the authors' Hopper rejection radius


def timed(fn, repeats=args.repeats):
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


# ---------------------------------------------------------------- the limit: one bare forward pass
@torch.no_grad()
def bare_forward():
    return [model.residual_net(obs[i : i + 65536], act[i : i + 65536]) for i in range(0, N, 65536)]


t_fwd, _ = timed(bare_forward)
forward_rate = N / t_fwd

# ---------------------------------------------------------------- the library
rows = []
configs = [
    ("backtrack", "one_step"), ("disturbed_action", "one_step"),
    ("backtrack", "newton"), ("disturbed_action", "newton"),
    ("backtrack", "fixed_point"), ("disturbed_action", "fixed_point"),
]
for technique, solver in configs:
    aug = CCILAugment(technique, solver=solver, epsilon=EPS, num_labels=20, delta=1e-4, dynamics=model,
                      compute_residual=False, device=dev, progress=False, tol=1e-5)
    aug.report = report
    t, labels = timed(lambda: aug.generate(rb))
    c = aug.counts
    rows.append({
        "impl": "library generate", "technique": technique, "solver": solver, "labels_per_s": c.generated / t,
        "generated": c.generated, "acceptance": c.acceptance_rate, "unconverged": c.unconverged,
        "mean_iterations": labels["ccil", "iterations"].float().mean().item() if labels.numel() else float("nan"),
    })

# the transform path: sampled batches with labels vs plain sampling + one forward of the same rows
for technique, bs, cache in (("backtrack", 256, False), ("disturbed_action", 256, False), ("backtrack", 4096, False),
                             ("disturbed_action", 4096, False), ("backtrack", 256, True), ("backtrack", 4096, True)):
    plain = make_replay_buffer(data, batch_size=bs)
    aug_rb = make_replay_buffer(data, batch_size=bs)
    aug = CCILAugment(technique, epsilon=EPS, delta=1e-4, dynamics=model, compute_residual=False, label_ratio=1,
                      device=dev, progress=False, cache_labels=cache)
    aug.report = report
    if cache:
        aug.build_label_cache(aug_rb)
    aug_rb.append_transform(aug)
    reps = max(2, (5 if args.quick else 50) * 256 // bs)
    batches = [plain.sample() for _ in range(reps)]

    def plain_sample():
        for _ in range(reps):
            plain.sample()

    @torch.no_grad()
    def forward_only():
        for b in batches:
            model.residual_net(b["observation"].to(dev), b["action"].to(dev))

    def with_aug():
        for _ in range(reps):
            aug_rb.sample()

    t_sample, _ = timed(plain_sample)
    t_forward, _ = timed(forward_only)
    t_aug, _ = timed(with_aug)
    rows.append({"impl": "transform + cache" if cache else "library transform", "technique": technique,
                 "solver": "one_step", "batch_size": bs, "cache_labels": cache,
                 "labels_per_s": reps * bs / t_aug, "ms_per_batch": 1e3 * t_aug / reps,
                 "ratio_to_plain_plus_forward": t_aug / (t_sample + t_forward),
                 "added_cost_in_forwards": (t_aug - t_sample) / t_forward})

# ---------------------------------------------------------------- the authors' per-transition loop
ref = ReferenceLoop(lambda s, a: model.residual_net.residual(s, a))
g = torch.Generator().manual_seed(0)
m = min(args.baseline_rows, N)
cpu = lambda x: x[:m].cpu()  # noqa: E731  the loop is CPU/numpy code, as theirs
if dev.type == "cpu":
    baseline = {
        ("backtrack", "one_step"): (lambda: ref.backtrack_one_step(cpu(obs), cpu(act)), m),
        ("disturbed_action", "one_step"): (lambda: ref.disturbed_one_step(cpu(nxt), cpu(act), 20, 1e-4, g), 20 * m),
        ("backtrack", "newton"): (lambda: ref.backtrack_newton(cpu(obs)[: m // 4], cpu(act)[: m // 4]), m // 4),
        ("disturbed_action", "newton"): (lambda: ref.disturbed_newton(
            cpu(obs)[: m // 20 or 1], cpu(nxt)[: m // 20 or 1], cpu(act)[: m // 20 or 1], 20, 1e-4, g),
                                         20 * (m // 20 or 1)),
    }
    for (technique, solver), (fn, count) in baseline.items():
        t, (_, iters) = timed(fn, repeats=1)
        rows.append({"impl": "baseline loop", "technique": technique, "solver": solver, "labels_per_s": count / t,
                     "mean_iterations": iters / count if solver == "newton" else 1})

# ---------------------------------------------------------------- ratios and report
base = {(r["technique"], r["solver"]): r["labels_per_s"] for r in rows if r["impl"] == "baseline loop"}
for r in rows:
    r["ratio_to_forward"] = r["labels_per_s"] / forward_rate
    key = (r["technique"], "newton" if r["solver"] == "fixed_point" else r["solver"])
    if r["impl"] != "baseline loop" and key in base:
        r["ratio_to_baseline"] = r["labels_per_s"] / base[key]

machine = (f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
           f"{torch.get_num_threads()} threads, device {dev}")
print(f"data: {source}; {N} transitions; model 512x512 residual MLP ({report.epochs_run} epochs)")
print(f"machine: {machine}")
print(f"bare forward: {forward_rate:,.0f} rows/s")
print(f"{'impl':<18} {'technique':<17} {'solver':<12} {'labels/s':>12} {'x forward':>10} {'x baseline':>11} "
      f"{'iters':>6} {'accept':>7}")
for r in rows:
    print(f"{r['impl']:<18} {r['technique']:<17} {r['solver']:<12} {r['labels_per_s']:>12,.0f} "
          f"{r['ratio_to_forward']:>10.2f} {r.get('ratio_to_baseline', float('nan')):>11.1f} "
          f"{r.get('mean_iterations', float('nan')):>6.2f} {r.get('acceptance', float('nan')):>7.3f}"
          + (f"  (batch {r['batch_size']}: {r['ms_per_batch']:.2f} ms/batch, "
             f"{r['ratio_to_plain_plus_forward']:.2f}x plain sample + forward, "
             f"adds {r['added_cost_in_forwards']:.2f} forwards)" if "ms_per_batch" in r else ""))
if args.json:
    print(json.dumps({"source": source, "machine": machine, "transitions": N, "forward_rows_per_s": forward_rate,
                      "quick": args.quick, "rows": rows}))
