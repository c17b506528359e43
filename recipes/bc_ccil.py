"""BC vs NoiseBC vs CCIL (vs CCIL with an unregularized model) on the paper's pendulum tasks.

    python recipes/bc_ccil.py                                  # quick preset: pendulum, 3 seeds, minutes on 2 cores
    python recipes/bc_ccil.py --preset paper --seeds 40 41 42 43 44 45 46 47 48 49
    python recipes/bc_ccil.py --task pendulum-wall --preset paper --resume
    python recipes/bc_ccil.py --bc_steps 2000 --eval_episodes 20   # any config field can be overridden

Pipeline per (task, seed): expert demonstrations (TorchRL Collector, cached) → dynamics
model (``CCILAugment.fit``) → corrective labels (``CCILAugment.write_labels``) → BC with
``torchrl.objectives.BCLoss`` → evaluation over ``eval_episodes`` episodes at each
disturbance level. Every (task, seed, method) cell is saved as JSON as soon as it is
done, so ``--resume`` skips finished cells. Outputs in ``run_dir``: ``results.md``,
``results.json``, ``config.json`` (the resolved config), plots, CSV logs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.modules import MLP, Actor  # noqa: E402
from torchrl.objectives import BCLoss  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from torchrl_ccil import CCIL_MASK_KEY, CCILAugment  # noqa: E402
from torchrl_ccil.data import load_demos  # noqa: E402
from torchrl_ccil.envs import pendulum  # noqa: E402
from torchrl_ccil.evaluation import evaluate  # noqa: E402
from torchrl_ccil.experts import make_expert  # noqa: E402

CONFIG_DIR = Path(__file__).parent / "configs"
warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")  # we pass the batch size to sample()
warnings.filterwarnings("ignore", message="The name target_actor_network_params")
METHODS = ("bc", "noisebc", "ccil", "ccil-unreg")


# ============================================================================ config
@dataclass
class Config:
    task: str = "pendulum"
    preset: str = "quick"  # "quick": fewer seeds/epochs/steps so the default run takes minutes; "paper": the config as is
    seeds: list[int] = field(default_factory=lambda: list(range(40, 50)))
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    num_trajectories: int = 0  # 0: the paper's Table 4 count
    demo_seed: int = 0  # demonstrations are shared by every seed; training and evaluation vary
    # dynamics model (CCILAugment options)
    hidden_sizes: list[int] = field(default_factory=lambda: [512, 512])
    lipschitz: str = "sampled"
    L: float = 2.0
    lam: float = 1e-3
    sigma: float = 3e-4
    slack_weight: float = 1.0
    dyn_epochs: int = 100
    dyn_batch_size: int = 512
    # labels
    technique: str = "disturbed_action"
    solver: str = "one_step"
    num_labels: int = 20
    delta: float = 1e-5
    epsilon: float = 1.0
    balanced: bool = False  # sample expert and labels half and half (the authors' "balanced")
    # behaviour cloning (the paper: MLP 64x64 ReLU, lr 1e-3, batch 512)
    bc_hidden: list[int] = field(default_factory=lambda: [64, 64])
    bc_lr: float = 1e-3
    bc_batch_size: int = 512
    bc_steps: int = 10_000  # the same number of gradient steps for every method
    noisebc_scale: float = 1e-4
    noisebc_mode: str = "uniform_half"  # the authors': a random half of each batch gets scale·U[0,1) (standardized obs); or "gaussian"
    # evaluation
    eval_episodes: int = 100
    eval_noise: list[float] = field(default_factory=lambda: [0.0, 0.01, 0.03])
    noise_mode: str = "mix"  # (1-n)·x + n·u, the authors' semantics
    # bookkeeping
    run_dir: str = ""
    resume: bool = False
    progress: bool = True


QUICK = {"seeds": [40, 41, 42], "dyn_epochs": 20, "bc_steps": 3000}


def parse_config(argv=None) -> Config:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--task", default="pendulum")
    pre.add_argument("--preset", default="quick", choices=["quick", "paper"])
    known, _ = pre.parse_known_args(argv)
    values = dataclasses.asdict(Config())
    task_file = CONFIG_DIR / f"{known.task}.json"
    if not task_file.exists():
        raise SystemExit(f"no config for task {known.task!r} in {CONFIG_DIR}")
    values.update({k: v for k, v in json.loads(task_file.read_text()).items() if not k.startswith("_")})
    if known.preset == "quick":
        values.update(QUICK)
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Config):
        default = values[f.name]
        if isinstance(default, bool):
            p.add_argument(f"--{f.name}", type=lambda s: s.lower() in ("1", "true", "yes"), default=default)
            if f.name in ("resume",):
                p.add_argument(f"--no-{f.name}", dest=f.name, action="store_false")
        elif isinstance(default, list):
            kind = type(default[0]) if default else str
            p.add_argument(f"--{f.name}", type=kind, nargs="+", default=default)
        else:
            p.add_argument(f"--{f.name}", type=type(default), default=default)
    args = p.parse_args(argv)
    cfg = Config(**vars(args))
    cfg.run_dir = cfg.run_dir or f"runs/bc_ccil/{cfg.task}-{cfg.preset}"
    bad = set(cfg.methods) - set(METHODS)
    if bad:
        raise SystemExit(f"unknown method(s) {sorted(bad)}; choose from {METHODS}")
    return cfg


# ============================================================================ pieces
class Standardize(nn.Module):
    """Fixed observation standardization inside the policy (fitted on the expert data)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std.clamp_min(1e-6))

    def forward(self, x):
        return (x - self.mean) / self.std


def make_policy(obs_mean, obs_std, act_dim, hidden) -> Actor:
    net = nn.Sequential(
        Standardize(obs_mean, obs_std),
        MLP(in_features=obs_mean.numel(), out_features=act_dim, num_cells=list(hidden), activation_class=nn.ReLU),
    )
    return Actor(net, in_keys=["observation"], out_keys=["action"])


def train_bc(cfg, seed, expert_rb, label_rb, obs_std, method, logger) -> Actor:
    """BC with BCLoss for cfg.bc_steps steps; labels (if any) masked by ("ccil", "valid")."""
    torch.manual_seed(seed)
    expert = expert_rb.storage[:]
    obs = expert["observation"]
    policy = make_policy(obs.mean(0), obs.std(0), expert["action"].shape[-1], cfg.bc_hidden)
    loss_fn = BCLoss(policy)
    loss_fn.loss_mask_key = CCIL_MASK_KEY
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.bc_lr)
    g = torch.Generator().manual_seed(seed)

    def draw(rb, n):  # the keys BC needs; expert rows are always valid
        b = rb.sample(n)
        valid = b.get(CCIL_MASK_KEY) if CCIL_MASK_KEY in b.keys(True) else torch.ones(b.shape, dtype=torch.bool)
        out = b.select("observation", "action")
        out.set(CCIL_MASK_KEY, valid)
        return out

    bar = tqdm(range(cfg.bc_steps), desc=f"bc {method} s{seed}", disable=not cfg.progress, leave=False)
    for step in bar:
        if label_rb is None:
            batch = draw(expert_rb, cfg.bc_batch_size)
        elif cfg.balanced:  # expert and labels weigh alike
            half = cfg.bc_batch_size // 2
            batch = torch.cat([draw(expert_rb, half), draw(label_rb, cfg.bc_batch_size - half)], 0)
        else:  # one pool: expert rows and labels treated alike
            batch = draw(label_rb, cfg.bc_batch_size)
        if method == "noisebc":
            x = batch["observation"]
            if cfg.noisebc_mode == "uniform_half":  # the authors' NoiseBC: half the batch, scale·U[0,1) in std units
                half = torch.rand(x.shape[0], 1, generator=g) < 0.5
                noise = cfg.noisebc_scale * torch.rand(x.shape, generator=g) * obs_std * half
            else:
                noise = cfg.noisebc_scale * torch.randn(x.shape, generator=g) * obs_std
            batch.set("observation", x + noise)
        loss = loss_fn(batch)["loss_bc"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        if step % 200 == 0:
            logger.log_scalar("bc/loss", loss.item(), step=step)
    return policy


def audit_labels(labels: TensorDict, wall: bool) -> dict:
    """Paper's Q1: execute each accepted label in the true dynamics; how far from the intended state?"""
    if labels.numel() == 0:
        return {"labels": 0}
    landed = pendulum.transition(labels["observation"], labels["action"], wall=wall)
    gap = (landed - labels["next", "observation"]).norm(dim=-1)
    bound = labels["ccil", "bound"]
    q = torch.quantile(gap, torch.tensor([0.5, 0.9, 0.99]))
    return {
        "labels": labels.numel(),
        "gap_mean": gap.mean().item(), "gap_p50": q[0].item(), "gap_p90": q[1].item(), "gap_p99": q[2].item(),
        "bound_mean": bound.mean().item(), "within_bound": (gap <= bound).float().mean().item(),
        "distance_mean": labels["ccil", "distance"].mean().item(),
    }


# ============================================================================ run
def run_cell(cfg, seed, method, expert_rb, obs_std, run_dir) -> dict:
    t0 = time.perf_counter()
    logger = CSVLogger(f"{method}_s{seed}", log_dir=str(run_dir / "logs"))  # CSV per cell: <cell>/scalars/*.csv
    out = {"task": cfg.task, "seed": seed, "method": method}
    label_rb = None
    if method.startswith("ccil"):
        aug = CCILAugment(
            cfg.technique, solver=cfg.solver, epsilon=cfg.epsilon, num_labels=cfg.num_labels, delta=cfg.delta,
            hidden_sizes=tuple(cfg.hidden_sizes), lipschitz="none" if method == "ccil-unreg" else cfg.lipschitz,
            L=cfg.L, lam=cfg.lam, sigma=cfg.sigma, slack_weight=cfg.slack_weight, epochs=cfg.dyn_epochs,
            batch_size=cfg.dyn_batch_size, seed=seed, progress=cfg.progress, logger=logger,
        ).fit(expert_rb)
        # offline augmentation: one fixed buffer of labels (plus the expert rows unless balanced),
        # every row carrying the ("ccil", "valid") mask BCLoss reads
        label_rb = aug.write_labels(expert_rb, include_expert=not cfg.balanced, progress=cfg.progress)
        labels = label_rb.storage[:]
        labels = labels[labels["is_corrective"]] if labels.numel() else labels
        out["dynamics"] = {k: v for k, v in aug.report.to_dict().items() if k != "history"}
        out["label_counts"] = aug.counts.to_dict()
        out["q1"] = audit_labels(labels, wall=cfg.task == "pendulum-wall")
        if seed == cfg.seeds[0]:  # keep a sample of labels for the figures
            keep = labels[torch.randperm(labels.numel(), generator=torch.Generator().manual_seed(0))[:5000]]
            torch.save({k: keep[k] for k in ("observation", "action")} | {"distance": keep["ccil", "distance"]},
                       run_dir / f"labels_{method}_s{seed}.pt")
    policy = train_bc(cfg, seed, expert_rb, label_rb, obs_std, method, logger)
    out["eval"] = {}
    for n in cfg.eval_noise:
        res = evaluate(policy, cfg.task, episodes=cfg.eval_episodes, seed=10_000 + seed, obs_noise=n,
                       act_noise=n, noise_mode=cfg.noise_mode)
        out["eval"][str(n)] = res.to_dict()
    out["seconds"] = time.perf_counter() - t0
    return out


def main(argv=None) -> dict:
    cfg = parse_config(argv)
    run_dir = Path(cfg.run_dir)
    (run_dir / "cells").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1))
    print(f"[bc_ccil] task {cfg.task}, preset {cfg.preset}, seeds {cfg.seeds}, methods {cfg.methods}")
    if cfg.preset == "quick":
        print(f"[bc_ccil] quick preset: {QUICK} (use --preset paper for the paper's settings)")
    expert_rb = load_demos(cfg.task, cfg.num_trajectories or None, seed=cfg.demo_seed, batch_size=cfg.bc_batch_size)
    obs_std = expert_rb.storage[:]["observation"].std(0)
    expert_eval = {str(n): evaluate(make_expert(cfg.task), cfg.task, episodes=cfg.eval_episodes, seed=10_000,
                                    obs_noise=n, act_noise=n, noise_mode=cfg.noise_mode).to_dict() for n in cfg.eval_noise}
    cells = []
    todo = [(s, m) for s in cfg.seeds for m in cfg.methods]
    for seed, method in tqdm(todo, desc="cells", disable=not cfg.progress):
        path = run_dir / "cells" / f"{cfg.task}_s{seed}_{method}.json"
        if cfg.resume and path.exists():
            cells.append(json.loads(path.read_text()))
            continue
        cell = run_cell(cfg, seed, method, expert_rb, obs_std, run_dir)
        path.write_text(json.dumps(cell, indent=1))
        cells.append(cell)
        ev = cell["eval"][str(cfg.eval_noise[0])]
        print(f"  seed {seed} {method:>10}: return {ev['return_mean']:.1f} success {ev['success_rate']:.2f} "
              f"({cell['seconds']:.0f}s)")
    summary = summarize(cfg, cells, expert_eval, argv)
    (run_dir / "results.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "expert": expert_eval,
                                                       "summary": summary, "cells": cells}, indent=1))
    (run_dir / "results.md").write_text(markdown(cfg, summary, expert_eval, argv))
    plots(cfg, summary, expert_rb, run_dir)
    print((run_dir / "results.md").read_text())
    return summary


# ============================================================================ report
def summarize(cfg, cells, expert_eval, argv) -> dict:
    summary = {"returns": {}, "success": {}, "q1": {}}
    for method in cfg.methods:
        mine = [c for c in cells if c["method"] == method]
        for n in cfg.eval_noise:
            per_seed = np.array([c["eval"][str(n)]["return_mean"] for c in mine])
            succ = np.array([c["eval"][str(n)]["success_rate"] for c in mine])
            summary["returns"].setdefault(method, {})[str(n)] = [per_seed.mean(), per_seed.std(), len(per_seed)]
            summary["success"].setdefault(method, {})[str(n)] = [succ.mean(), succ.std()]
        if method.startswith("ccil"):
            qs = [c["q1"] for c in mine if c.get("q1", {}).get("labels")]
            if qs:
                summary["q1"][method] = {k: float(np.mean([q[k] for q in qs])) for k in qs[0]}
                summary["q1"][method]["accept_rate"] = float(np.mean(
                    [c["label_counts"]["accepted"] / max(c["label_counts"]["generated"], 1) for c in mine]))
    return summary


def markdown(cfg, summary, expert_eval, argv) -> str:
    cmd = "python recipes/bc_ccil.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [
        f"# {cfg.task}: BC vs NoiseBC vs CCIL",
        "",
        f"Command: `{cmd.strip()}`  ",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}  ",
        f"Preset: {cfg.preset}; seeds {cfg.seeds}; {cfg.eval_episodes} episodes per seed and noise level; "
        f"BC {cfg.bc_steps} steps for every method; dynamics {cfg.lipschitz} (L={cfg.L}, λ={cfg.lam}, σ={cfg.sigma}), "
        f"{cfg.dyn_epochs} epochs; labels {cfg.technique}/{cfg.solver}, {cfg.num_labels} per transition, "
        f"δ={cfg.delta}, ε={cfg.epsilon}, balanced={cfg.balanced}; disturbance {cfg.noise_mode} with the same n "
        f"on sensors and actuators.",
        "",
        "Returns: mean ± std over seeds of each seed's mean episode return (success rate: upright for the final 2 s).",
        "",
        "| method | " + " | ".join(f"n = {n}" for n in cfg.eval_noise) + " |",
        "|---|" + "---|" * len(cfg.eval_noise),
        "| expert | " + " | ".join(
            f"{expert_eval[str(n)]['return_mean']:.1f} ({100 * expert_eval[str(n)]['success_rate']:.0f}%)"
            for n in cfg.eval_noise) + " |",
    ]
    for method in cfg.methods:
        row = []
        for n in cfg.eval_noise:
            m, s, _ = summary["returns"][method][str(n)]
            sr, _ = summary["success"][method][str(n)]
            row.append(f"{m:.1f} ± {s:.1f} ({100 * sr:.0f}%)")
        lines.append(f"| {method} | " + " | ".join(row) + " |")
    if summary["q1"]:
        lines += ["", "Label quality against the true dynamics (the paper's Q1: mean gap 0.02367, bound 0.065):", "",
                  "| model | labels/seed | accepted | mean gap | p90 gap | mean bound | within bound | mean ‖s_G − s_t‖ |",
                  "|---|---|---|---|---|---|---|---|"]
        for method, q in summary["q1"].items():
            lines.append(f"| {method} | {q['labels']:.0f} | {100 * q['accept_rate']:.1f}% | {q['gap_mean']:.2e} | "
                         f"{q['gap_p90']:.2e} | {q['bound_mean']:.2e} | {100 * q['within_bound']:.1f}% | "
                         f"{q['distance_mean']:.2e} |")
    return "\n".join(lines) + "\n"


def plots(cfg, summary, expert_rb, run_dir) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("[bc_ccil] matplotlib not installed: no plots (pip install -e '.[recipes]')")
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / len(cfg.methods)
    for i, method in enumerate(cfg.methods):
        ms = [summary["returns"][method][str(n)] for n in cfg.eval_noise]
        ax.bar(np.arange(len(cfg.eval_noise)) + i * width, [m[0] for m in ms], width, yerr=[m[1] for m in ms],
               capsize=3, label=method)
    ax.set_xticks(np.arange(len(cfg.eval_noise)) + width * (len(cfg.methods) - 1) / 2)
    ax.set_xticklabels([f"n={n}" for n in cfg.eval_noise])
    ax.set_ylabel("return (mean ± std over seeds)")
    ax.set_title(f"{cfg.task}: {len(cfg.seeds)} seeds × {cfg.eval_episodes} episodes")
    ax.legend(bbox_to_anchor=(1.02, 1), loc="upper left", fontsize=8)  # outside: bars fill the axes
    fig.tight_layout()
    fig.savefig(run_dir / "returns.png", dpi=120)
    plt.close(fig)
    expert = expert_rb.storage[:]
    th = pendulum.angle(expert["observation"])
    for method in [m for m in cfg.methods if m.startswith("ccil")]:
        path = run_dir / f"labels_{method}_s{cfg.seeds[0]}.pt"
        if not path.exists():
            continue
        lab = torch.load(path, weights_only=True)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        axes[0].scatter(th, expert["observation"][:, 2], s=1, c="tab:blue", label="expert states")
        axes[0].scatter(pendulum.angle(lab["observation"]), lab["observation"][:, 2], s=1, c="tab:red",
                        alpha=0.5, label="generated states")
        axes[0].set_xlabel("θ (rad, π = upright)")
        axes[0].set_ylabel("θ̇ (rad/s)")
        axes[0].legend(markerscale=8)
        axes[0].set_title(f"{method} labels (cf. paper Fig. 3b)")
        axes[1].hist(lab["distance"].numpy(), bins=60)
        axes[1].set_xlabel("‖s_G − s_t‖")
        axes[1].set_yscale("log")
        axes[1].set_title("label distances")
        fig.tight_layout()
        fig.savefig(run_dir / f"labels_{method}.png", dpi=120)
        plt.close(fig)


if __name__ == "__main__":
    main()
