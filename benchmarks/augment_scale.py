"""Out-of-core augmentation: memmap storages of 100k, 1M and 10M Hopper-sized transitions.

    python benchmarks/augment_scale.py                    # 100k, 1M, 10M rows (needs ~4 GB of disk)
    python benchmarks/augment_scale.py --quick            # 20k and 100k rows, under a minute
    python benchmarks/augment_scale.py --sizes 100000 1000000 --json

For each size: synthetic transitions (11-dim state, 3-dim action) are written to a
``LazyMemmapStorage`` in chunks, then ``CCILAugment.write_labels`` streams the storage
chunk by chunk (progress bar) and writes the accepted labels into a second memmap
buffer. Reported: labels/s per size (the write included), its ratio to the smallest
size, and the peak resident memory of the process (model included). The dynamics
model is fitted once on 100k rows (20k with ``--quick``): the speed does not depend on the fit.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from hopper_data import synthetic_memmap_buffer  # noqa: E402
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer  # noqa: E402

from torchrl_ccil import CCILAugment  # noqa: E402

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000, 10_000_000])
p.add_argument("--quick", action="store_true")
p.add_argument("--json", action="store_true")
p.add_argument("--device", default="cpu")
p.add_argument("--technique", default="backtrack")
p.add_argument("--chunk-size", type=int, default=65536)
p.add_argument("--plot", default=None, help="write a throughput-vs-size plot (PNG) here")
p.add_argument("--scratch", default=None, help="folder for the memmap files (default: a temp dir)")
args = p.parse_args()
if args.quick:
    args.sizes = [20_000, 100_000]
dev = torch.device(args.device)
scratch = Path(args.scratch or tempfile.mkdtemp(prefix="ccil_scale_"))
def peak_rss_mb() -> float:
    """Peak resident set (VmHWM), file-backed memmap pages included."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


class AnonPeak:
    """Peak anonymous memory (RssAnon: heap, tensors, model) sampled every 20 ms while running.

    Memmap pages read or written count in RSS but are page cache the kernel can drop, so
    the process's own footprint is RssAnon; both are reported.
    """

    def __init__(self) -> None:
        self.peak, self._stop = 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def now_mb() -> float:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("RssAnon:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return float("nan")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self.now_mb())
            time.sleep(0.02)

    def __enter__(self) -> "AnonPeak":
        self.peak = self.now_mb()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.now_mb())


fit_rb = synthetic_memmap_buffer(min(20_000 if args.quick else 100_000, max(args.sizes)), scratch / "fit")
aug = CCILAugment(args.technique, epsilon=10.0, hidden_sizes=(512, 512), epochs=1 if args.quick else 2, device=dev,
                  compute_residual=False, chunk_size=args.chunk_size, progress=True).fit(fit_rb)
rows = []
for n in args.sizes:
    src = synthetic_memmap_buffer(n, scratch / f"src_{n}")
    os.sync()  # flush the freshly written source: the timing measures labelling, not the build's writeback
    out = TensorDictReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=scratch / f"out_{n}", existsok=True))
    with AnonPeak() as mem:
        t0 = time.perf_counter()
        aug.write_labels(src, out)
        dt = time.perf_counter() - t0
    rows.append({"rows": n, "labels": aug.counts.generated, "accepted": aug.counts.accepted, "seconds": dt,
                 "labels_per_s": aug.counts.generated / dt, "peak_rss_mb": peak_rss_mb(),
                 "peak_anon_mb": mem.peak, "written": len(out)})
    print(f"{n:>11,} rows: {rows[-1]['labels_per_s']:>10,.0f} labels/s ({dt:.1f}s), accepted {aug.counts.accepted:,}, "
          f"peak RSS {rows[-1]['peak_rss_mb']:,.0f} MB (anonymous {mem.peak:,.0f} MB)")
    del src, out
    shutil.rmtree(scratch / f"src_{n}", ignore_errors=True)
    shutil.rmtree(scratch / f"out_{n}", ignore_errors=True)
for r in rows:
    r["ratio_to_smallest"] = r["labels_per_s"] / rows[0]["labels_per_s"]
shutil.rmtree(scratch, ignore_errors=True)
machine = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, device {dev}"
print(f"machine: {machine}")
if args.plot:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([r["rows"] for r in rows], [r["labels_per_s"] for r in rows], "o-", label=f"{args.technique} one-step")
    ax.set_xscale("log")
    ax.set_ylim(0, 1.15 * max(r["labels_per_s"] for r in rows))
    ax.set_xlabel("transitions in LazyMemmapStorage")
    ax.set_ylabel("labels / s (memmap write included)")
    ax.set_title(machine, fontsize=7)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=150)
    print(f"plot: {args.plot}")
if args.json:
    print(json.dumps({"machine": machine, "technique": args.technique, "quick": args.quick, "rows": rows}))
