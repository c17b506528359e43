"""Labels on Ray: 1 and 2 workers against the single-process ``write_labels``, side by side.

    python benchmarks/augment_distributed.py                  # 1M Hopper-sized rows in a memmap storage
    python benchmarks/augment_distributed.py --quick --json   # 20k rows, 2 workers only, seconds (CI smoke)

The source is one ``LazyMemmapStorage`` of synthetic Hopper-sized transitions (11-dim
state, 3-dim action), the model the out-of-core benchmark's (512x512, backtrack one-step
labels). Timed, each on the same storage and model:

- ``single, N threads``: ``aug.write_labels(rb, out)`` into a memmap buffer;
- ``ray, W workers``: ``write_labels_distributed`` (W actors of one thread each, 4 ranges per
  worker) end to end: Ray's start, the actors' start (each rebuilds the augmenter from its
  state dict), labelling and the part writes, the manifest; then ``LabelShards.open()``, the
  one-time merge into one buffer, timed apart.

Reported per run: labels/s end to end, the workers' own rate (labels per second of range
work, from each part's ``seconds``), the fixed overhead (wall − work / W) and the bytes read
and written per label, which the cost model in ``benchmarks/RESULTS.md`` scales to 10⁸ and
10⁹ rows. Every result is compared bit for bit with the single-process, one-thread labels
(``identical``; the workers run one thread each).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from hopper_data import synthetic_memmap_buffer  # noqa: E402
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer  # noqa: E402

from torchrl_ccil import CCILAugment  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--rows", type=int, default=1_000_000)
p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
p.add_argument("--scratch", default=None, help="folder for the memmap files (default: a temp dir)")
args = p.parse_args()
if args.quick:  # one Ray start: the CI smoke checks the layout and the bit-identity, not the scaling
    args.rows, args.workers = 20_000, [2]
import ray  # noqa: E402

from torchrl_ccil.distributed import write_labels_distributed  # noqa: E402

scratch = Path(args.scratch or tempfile.mkdtemp(prefix="ccil_ray_"))
fit_rb = synthetic_memmap_buffer(20_000, scratch / "fit")
aug = CCILAugment("backtrack", epsilon=10.0, hidden_sizes=(32, 32) if args.quick else (512, 512), epochs=1,
                  compute_residual=False, progress=False, seeding="chunk").fit(fit_rb)
src = synthetic_memmap_buffer(args.rows, scratch / "src")
os.sync()


def folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*.memmap"))


def same(a, b) -> bool:
    """Bit for bit, NaN equal to NaN (one-step labels without compute_residual carry a NaN residual)."""
    def eq(x, y):
        return x.shape == y.shape and bool(((x == y) | (x.isnan() & y.isnan()) if x.is_floating_point()
                                            else x == y).all())
    return a.shape == b.shape and all(eq(a.get(k), b.get(k)) for k in b.keys(True, True))


rows, references = [], {}
# quick: one thread only (the smoke runs beside other processes, e.g. a parallel test worker: a second
# thread would only oversubscribe the cores)
for threads in [1] if args.quick else sorted({1, max(args.workers)}):
    torch.set_num_threads(threads)
    out_dir = scratch / f"single_{threads}"
    out = TensorDictReplayBuffer(storage=LazyMemmapStorage(args.rows, scratch_dir=out_dir, existsok=True))
    t0 = time.perf_counter()
    aug.write_labels(src, out)
    dt = time.perf_counter() - t0
    references[threads] = out.storage[: len(out)].exclude("index")
    rows.append({"path": f"single, {threads} thread{'s' * (threads > 1)}", "workers": 0, "threads": threads,
                 "labels": aug.counts.generated, "seconds": dt, "labels_per_s": aug.counts.generated / dt,
                 "work_labels_per_s_per_worker": aug.counts.generated / dt, "overhead_s": 0.0, "merge_s": 0.0,
                 "read_bytes_per_label": folder_bytes(scratch / "src") / args.rows,
                 "written_bytes_per_label": folder_bytes(out_dir) / max(1, len(out)),
                 "identical": same(references[threads], references[1])})
torch.set_num_threads(1)
for w in args.workers:
    t0 = time.perf_counter()
    ray.init(num_cpus=w, include_dashboard=False, log_to_driver=False)
    shards = write_labels_distributed(aug, src, scratch / f"ray_{w}", num_workers=w, parts_per_worker=4,
                                      progress=not args.json)
    dt = time.perf_counter() - t0
    t1 = time.perf_counter()
    merged = shards.open()
    merge_s = time.perf_counter() - t1
    ray.shutdown()
    per_worker = defaultdict(float)
    for m in shards.manifest["parts"]:
        per_worker[m["worker"]] += m["seconds"]
    work = sum(per_worker.values())
    identical = same(merged.storage[: len(merged)].exclude("index"), references[1])  # workers run one thread
    n = shards.counts.generated
    rows.append({"path": f"ray, {w} worker{'s' * (w > 1)}", "workers": w, "threads": 1, "labels": n, "seconds": dt,
                 "labels_per_s": n / dt, "work_labels_per_s_per_worker": n / work, "overhead_s": dt - work / w,
                 "merge_s": merge_s, "read_bytes_per_label": rows[0]["read_bytes_per_label"],
                 "written_bytes_per_label": folder_bytes(scratch / f"ray_{w}" / "parts") / max(1, len(shards)),
                 "identical": identical})
for r in rows:
    print(f"{r['path']:<18} {r['labels_per_s']:>10,.0f} labels/s end to end ({r['seconds']:.1f}s), "
          f"{r['work_labels_per_s_per_worker']:>10,.0f} labels/s per worker of range work, overhead "
          f"{r['overhead_s']:.1f}s, merge {r['merge_s']:.1f}s, identical {r['identical']}")
shutil.rmtree(scratch, ignore_errors=True)
machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, ray {ray.__version__}"
print(f"machine: {machine}; {args.rows:,} rows")
if args.json:
    print(json.dumps({"machine": machine, "quick": args.quick, "rows": rows}))
