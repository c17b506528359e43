"""A run's cells on several cores: one single-thread process per cell, the model fits first (``--jobs``).

A small-MLP BC step gains little from a second intra-op thread (4.96 → 4.32 ms at 256×256, batch 512,
``benchmarks/RESULTS.md``), while cells are independent (each seeds its own training; labels and fits are cached
under ``--run-dir`` by everything they depend on): two cells on two cores take about the time of one. The recipe
runs itself once per cell (``--seeds s --methods m --resume --jobs 1 --threads 1``), a seed's model cells after
its fit (``--labels-only``), at most ``jobs`` at a time, and forwards each child's cell lines and warnings.
Every cell is the one the sequential run measures, bit for bit (tested).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from .config import LABEL_KIND, Config

__all__ = ["run_parallel", "without_flags"]

PER_RUN = ("--seeds", "--methods", "--jobs", "--threads", "--labels-only", "--no-labels-only", "--resume",
           "--no-resume")


def without_flags(argv: list[str], flags=PER_RUN) -> list[str]:
    """``argv`` without ``flags`` and their values (``--seeds 40 41``, ``--seeds=40``).

    Examples:
        >>> without_flags(["--task", "hopper", "--seeds", "40", "41", "--resume", "--bc.max-steps", "5"])
        ['--task', 'hopper', '--bc.max-steps', '5']
    """
    out, skipping = [], False
    for a in argv:
        if a.startswith("--"):
            skipping = a.split("=", 1)[0] in flags
            if skipping and "=" in a:
                skipping = False
                continue
        if not skipping:
            out.append(a)
    return out


def _forward(proc: subprocess.Popen, task: str, lines: list[str]) -> None:
    """Print a child's cell lines, stage lines and warnings as they come; keep all of it for a failure."""
    for line in proc.stdout:
        lines.append(line)
        keep = (line.startswith(f"  {task} s") or line.startswith("[bc_ccil] s") or "Warning" in line
                or line.startswith("[bc_ccil] evaluated"))
        if keep:
            print(line, end="", flush=True)


def run_parallel(script: Path, argv: list[str], cfg: Config, todo: list[tuple[int, str]], jobs: int) -> None:
    """Measure the cells ``todo`` (``(seed, method)``) with ``jobs`` processes of ``script``; raise on a failure."""
    base = [sys.executable, str(script), *without_flags(argv), "--resume", "--jobs", "1", "--threads", "1"]
    needs_fit = sorted({s for s, m in todo if m in LABEL_KIND})
    selecting = len(cfg.bc.hidden_candidates) > 1
    waiting: list[tuple[str, list[str], set[str]]] = []  # (name, args, the jobs it waits for)
    for seed in needs_fit:
        methods = sorted({m for s, m in todo if s == seed and m in LABEL_KIND})
        seeds = [seed, *cfg.select_seeds] if selecting else [seed]
        waiting.append((f"fit s{seed}", ["--labels-only", "--seeds", *map(str, dict.fromkeys(seeds)), "--methods",
                                         *methods], set()))
    twins = cfg.labels.technique == "backtrack"  # ccil-states is ccil's cell there (the recipe's twin_cell)
    for seed, method in sorted(todo, key=lambda sm: sm[1] in LABEL_KIND):  # model-free cells first
        after = {f"fit s{seed}"} if method in LABEL_KIND else set()
        if twins and method == "ccil-states" and (seed, "ccil") in todo:
            after.add(f"ccil s{seed}")
        waiting.append((f"{method} s{seed}", ["--seeds", str(seed), "--methods", method], after))
    print(f"[bc_ccil] {len(todo)} cells on {jobs} processes (one thread each; --jobs 1: one after another)", flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    running: dict[str, tuple[subprocess.Popen, threading.Thread, list[str]]] = {}
    finished: set[str] = set()
    while waiting or running:
        for name, args, after in list(waiting):
            if len(running) < jobs and after <= finished:
                waiting.remove((name, args, after))
                proc = subprocess.Popen(base + args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                        env=env, bufsize=1)
                lines: list[str] = []
                reader = threading.Thread(target=_forward, args=(proc, cfg.task, lines), daemon=True)
                reader.start()
                running[name] = (proc, reader, lines)
        time.sleep(0.2)
        for name, (proc, reader, lines) in list(running.items()):
            if proc.poll() is None:
                continue
            reader.join()
            del running[name]
            if proc.returncode != 0:
                for other, _, _ in running.values():
                    other.kill()
                sys.stdout.write("".join(lines))
                raise SystemExit(f"[bc_ccil] {name} failed (exit {proc.returncode}); its output is above")
            finished.add(name)
