"""What the recipes and the results summarizers share: atomic cell files, label audits, one-line reports.

The label audit is the paper's Q1 on any task whose simulator state can be set from an
observation (the task registry's ``ground_truth``): each accepted label's action is run
from the label's state in the true simulator, and the landing point is compared with the
state the label promised.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ccil.suite.envs import pendulum
    >>> s = torch.tensor([[0.0, -1.0, 0.0]]).repeat(8, 1); a = torch.zeros(8, 1)
    >>> expert = TensorDict(observation=s, action=a, batch_size=[8],
    ...                     next=TensorDict(observation=pendulum.transition(s, a), batch_size=[8]))
    >>> labels = expert.clone()
    >>> labels["ccil", "bound"], labels["ccil", "distance"] = torch.full((8,), 0.1), torch.zeros(8)
    >>> audit = audit_labels("pendulum", labels, expert)
    >>> audit["within_bound"], audit["gap_mean"] < 1e-6
    (1.0, True)
"""

from __future__ import annotations

import os
import platform
import subprocess
from functools import lru_cache
from pathlib import Path

import torch
from tensordict import TensorDictBase

from ..data.cache import atomic_write_json
from ..labels.diagnosis import label_geometry  # noqa: F401  (here for its old callers)
from .registry import task_spec

__all__ = ["atomic_write_json", "audit_labels", "cell_line", "code_version", "label_gaps", "label_geometry",
           "label_scatter", "simulator_versions", "summary_lines"]


@lru_cache(maxsize=4)
def _ground_truth(task: str):
    return task_spec(task).ground_truth()


def _stats(x: torch.Tensor) -> dict[str, float]:
    if x.numel() == 0:
        return {"mean": float("nan"), "p50": float("nan"), "p90": float("nan")}
    q = torch.quantile(x.double(), torch.tensor([0.5, 0.9], dtype=torch.float64))
    return {"mean": float(x.double().mean()), "p50": float(q[0]), "p90": float(q[1])}


@torch.no_grad()
def label_gaps(step, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row ``‖step(s, a) − s_target‖`` in the true simulator, and which rows it covers.

    ``step`` is a task's ground truth (``TaskSpec.ground_truth()``); rows whose state the
    observation does not determine (``step.unclipped`` False) are left out: the mask says which.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ccil.suite.envs import pendulum
        >>> s, a = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.5]]), torch.zeros(2, 1)
        >>> td = TensorDict(observation=s, action=a, batch_size=[2],
        ...                 next=TensorDict(observation=pendulum.transition(s, a), batch_size=[2]))
        >>> gap, covered = label_gaps(lambda o, u: pendulum.transition(o, u), td)
        >>> float(gap.max()), covered.tolist()
        (0.0, [True, True])
    """
    obs, act = td["observation"], td["action"]
    keep = step.unclipped(obs) if hasattr(step, "unclipped") else torch.ones(obs.shape[0], dtype=torch.bool)
    landed = step(obs[keep], act[keep])
    return (landed - td["next", "observation"][keep]).norm(dim=-1), keep


def audit_labels(task: str, labels: TensorDictBase, expert: TensorDictBase, max_rows: int = 20_000,
                 *, seed: int = 0) -> dict:
    """Execute accepted labels in the task's true simulator: gap to the intended state, bound, floor.

    Returns ``{"available": False, "reason": ...}`` where the task has no ground-truth step.
    Otherwise, on up to ``max_rows`` random labels (and as many expert transitions): the gap
    ``‖step(s_G, a) − s_target‖`` (mean, p50, p90), the fraction within the label's bound,
    the bound's tightness (mean bound ÷ mean gap), the same gap for expert transitions
    (``floor_*``: simulator vs data), and the gap-to-floor ratio at the median. Rows whose
    state the observation does not determine (clipped velocities) are skipped and counted.
    """
    spec = task_spec(task)
    if spec.ground_truth is None:
        return {"available": False, "reason": spec.no_ground_truth_reason or "no ground-truth step for this task"}
    step = _ground_truth(task)
    g = torch.Generator().manual_seed(seed)
    out: dict = {"available": True}

    def sample(td: TensorDictBase) -> TensorDictBase:
        n = td.shape[0]
        return td[torch.randperm(n, generator=g)[:max_rows]] if n > max_rows else td

    def gaps(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        return label_gaps(step, td)

    ex = sample(expert)
    floor, kept = gaps(ex)
    out |= {f"floor_{k}": v for k, v in _stats(floor).items()}
    out["floor_rows"] = int(kept.sum())
    if labels.shape[0] == 0:
        return out | {"labels": 0}
    lab = sample(labels)
    gap, kept = gaps(lab)
    bound = lab["ccil", "bound"].reshape(-1)[kept]
    out |= {"labels": int(kept.sum()), "skipped_unobservable": int((~kept).sum())}
    out |= {f"gap_{k}": v for k, v in _stats(gap).items()}
    out["bound_mean"] = float(bound.double().mean()) if bound.numel() else float("nan")
    out["within_bound"] = float((gap <= bound).double().mean()) if bound.numel() else float("nan")
    out["tightness"] = out["bound_mean"] / out["gap_mean"] if out["gap_mean"] > 0 else None
    # an exact simulator (no floor): no ratio
    out["gap_over_floor_p50"] = out["gap_p50"] / out["floor_p50"] if out["floor_p50"] > 0 else None
    out["distance_mean"] = float(lab["ccil", "distance"].reshape(-1)[kept].double().mean())
    return out


def code_version(root: str | Path) -> dict:
    """The code a result was measured with: the git commit of ``root`` (``dirty`` if tracked files differ
    from it) and the versions of the packages the numbers depend on. ``commit`` is None outside a git
    checkout. A row whose cells come from several commits is then visible (a change that moves numbers
    also comes with a config option, which the recipe checks; this records the rest).

    Examples:
        >>> sorted(code_version("."))
        ['commit', 'dirty', 'machine', 'simulators', 'tensordict', 'torch', 'torchrl', 'torchrl_ccil']
    """
    import tensordict
    import torchrl

    import torchrl_ccil

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status),
            "torchrl_ccil": torchrl_ccil.__version__, "torch": torch.__version__, "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__, "simulators": simulator_versions(), "machine": machine()}


def machine() -> dict[str, str]:
    """The processor a result was computed on: its architecture, model name and the vector instructions torch's
    CPU kernels use (``AVX2``, ``AVX512``, ...). Float rounding, and with it a long training's trajectory, can
    differ between kernels, so two cells of one configuration that differ bit for bit may differ for this alone.

    Examples:
        >>> sorted(machine())
        ['arch', 'cpu', 'torch_cpu_capability']
    """
    cpu = platform.processor() or ""
    try:  # Linux: the model name the kernel reports (platform.processor() is often empty there)
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"arch": platform.machine(), "cpu": cpu, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


SIMULATORS = ("mujoco", "gymnasium", "metaworld", "dm-control", "numpy", "scipy")


def simulator_versions() -> dict[str, str | None]:
    """The installed versions of the packages the simulators' numbers depend on (``None``: not installed), read
    from the package metadata without importing them. Two cells of one row that differ here may differ for it
    (measured: four of the table's old cells did not reproduce from the current inputs,
    ``results/table/reproduced.json``).

    Examples:
        >>> sorted(simulator_versions())
        ['dm-control', 'gymnasium', 'metaworld', 'mujoco', 'numpy', 'scipy']
    """
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in SIMULATORS:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def cell_line(cell: dict) -> str:
    """One line per finished cell: return (success) at each noise level, time."""
    parts = []
    for n, ev in cell["eval"].items():
        s = "" if ev.get("success_rate") is None else f" ({100 * ev['success_rate']:.0f}%)"
        parts.append(f"n={n}: {ev['return_mean']:.1f}{s}")
    bc = cell.get("bc", {})
    width = "x".join(map(str, bc.get("hidden", [])))
    return (f"  {cell['task']} s{cell['seed']} {cell['method']:>15}: " + ", ".join(parts)
            + f" [bc {width}, {bc.get('best_step', '?')} steps] ({cell.get('seconds', 0):.0f}s)")


def summary_lines(cells: list[dict], expert: dict | None, noise_mode: str = "mix") -> list[str]:
    """The run's result at a glance: every method at every noise level (mean over this run's seeds of each seed's
    mean return, success rate in parentheses where the task has one), the expert's score beside it, and what the
    noise level means.

    Examples:
        >>> cell = {"method": "bc", "seed": 40, "eval": {"0.0": {"return_mean": -200.0, "success_rate": 1.0}}}
        >>> expert = {"eval": {"0.0": {"return_mean": -150.0, "success_rate": 1.0}}}
        >>> for line in summary_lines([cell], expert)[1:5]:
        ...     print(line)
        | method | n = 0.0 |
        |---|---|
        | expert | -150.0 (100 %) |
        | bc | -200.0 (100 %) |
    """
    if not cells:
        return []
    levels = list(cells[0]["eval"])
    seeds = sorted({c["seed"] for c in cells})

    def score(evals: list[dict]) -> str:
        ret = sum(e["return_mean"] for e in evals) / len(evals)
        rates = [e["success_rate"] for e in evals if e.get("success_rate") is not None]
        return f"{ret:.1f}" + (f" ({100 * sum(rates) / len(rates):.0f} %)" if rates else "")

    rows = []
    if expert:
        name = expert.get("label", "expert")  # "data": a dataset's own returns
        rows.append(f"| {name} | " + " | ".join(score([expert["eval"][n]]) if n in expert.get("eval", {}) else "–"
                                              for n in levels) + " |")
    for method in dict.fromkeys(c["method"] for c in cells):
        mine = [c for c in cells if c["method"] == method]
        rows.append(f"| {method} | " + " | ".join(score([c["eval"][n] for c in mine if n in c["eval"]])
                                                 for n in levels) + " |")
    how = ("each observation and action is replaced by (1 − n)·x + n·u, u uniform in its range" if noise_mode == "mix"
           else "Gaussian noise of std n on each observation and action")
    return ([f"Mean return per episode (success rate) over seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}, "
             f"at each disturbance n ({how}):", f"| method | {' | '.join(f'n = {n}' for n in levels)} |",
             f"|{'---|' * (len(levels) + 1)}"] + rows)


def label_scatter(task: str, expert: TensorDictBase, labels: TensorDictBase, path: str | os.PathLike,
                  *, max_points: int = 5000, title: str = "") -> bool:
    """Where the labels are, in three panels: expert and label states on the task's two plot axes (the paper's
    Fig. 3b), a zoom around one expert state with arrows from each label's source state to the label (offsets
    are often a hundredth of the plot's width, invisible at full scale), and the labels' distances.

    The axes come from the task registry (``TaskSpec.scatter``); ``labels["ccil", "source_index"]`` indexes
    ``expert``'s rows. Returns ``False`` (and writes nothing) without matplotlib or for a task without plot axes.
    """
    spec = task_spec(task)
    if spec.scatter is None:
        return False
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Rectangle
    except ImportError:
        return False
    g = torch.Generator().manual_seed(0)

    def pick(td):
        n = td.shape[0]
        return td[torch.randperm(n, generator=g)[:max_points]] if n > max_points else td

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ex_x, ex_y = (torch.as_tensor(v) for v in spec.scatter(pick(expert)["observation"]))
    axes[0].scatter(ex_x, ex_y, s=1, c="tab:blue", label="expert states")
    x_label, y_label = spec.scatter_labels
    if labels.shape[0]:
        lab = pick(labels)
        lx, ly = (torch.as_tensor(v) for v in spec.scatter(lab["observation"]))
        axes[0].scatter(lx, ly, s=1, c="tab:red", alpha=0.5, label="label states")
    if labels.shape[0] and ("ccil", "source_index") in labels.keys(True):
        # the zoom, over every label (not the plotted sample): around the source of a label with a typical offset
        # (the 75th percentile on the plot's axes), a few offsets wide, so that the arrows show
        zx, zy = (torch.as_tensor(v) for v in spec.scatter(labels["observation"]))
        src = labels["ccil", "source_index"].reshape(-1).long().clamp(0, expert.shape[0] - 1)
        sx, sy = (torch.as_tensor(v) for v in spec.scatter(expert["observation"][src]))
        dx, dy = zx - sx, zy - sy
        length = (dx ** 2 + dy ** 2).sqrt()
        i = int(torch.argsort(length)[int(0.75 * (length.numel() - 1))])
        half = max(3 * float(length[i]), 1e-9)
        near = ((sx - sx[i]).abs() < half) & ((sy - sy[i]).abs() < half)
        near = near.nonzero().flatten()[:300]
        box = dict(x=float(sx[i]) - half, y=float(sy[i]) - half, w=2 * half)
        axes[0].add_patch(Rectangle((box["x"], box["y"]), box["w"], box["w"], fill=False, ec="black", lw=1))
        axes[0].scatter([float(sx[i])], [float(sy[i])], s=60, marker="x", c="black")
        axes[1].scatter(sx[near], sy[near], s=12, c="tab:blue", label="source (expert) state")
        axes[1].quiver(sx[near], sy[near], dx[near], dy[near], angles="xy", scale_units="xy", scale=1, width=0.004,
                       color="tab:red", label="to its label state")
        axes[1].set_xlim(box["x"], box["x"] + box["w"])
        axes[1].set_ylim(box["y"], box["y"] + box["w"])
        axes[1].legend(loc="upper right", fontsize=8)
    if labels.shape[0]:
        # float64: 60 float32 bin edges cannot be told apart when every distance agrees to ~1e-6 (numpy raises
        # "Too many bins for data range"), which a tiny model's labels do
        axes[2].hist(lab["ccil", "distance"].reshape(-1).double().numpy(), bins=60, color="tab:red")
        axes[2].set_yscale("log")
    for ax in axes[:2]:
        ax.set_xlabel(x_label)
        ax.set_ylabel(y_label)
    axes[0].legend(markerscale=8, loc="upper right", fontsize=8)
    axes[0].set_title("labels beside the expert's states (×: the zoom)")
    axes[1].set_title("zoom: each label's offset from its source state")
    axes[2].set_xlabel("label offset ‖s_G − s_t‖ (observation units)")
    axes[2].set_ylabel("labels (log scale)")
    axes[2].set_title("how far the labels are from their states")
    fig.suptitle(title or f"{task}: corrective labels")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True
