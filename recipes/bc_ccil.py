"""BC vs NoiseBC vs CCIL, with controls, on any task of the suite.

    python recipes/bc_ccil.py                                   # quick: pendulum, 1 seed, bc/ccil/ccil-states
    python recipes/bc_ccil.py --task hopper --preset quick      # any task end to end in minutes
    python recipes/bc_ccil.py --task hopper --preset paper --resume   # the table's protocol, seeds 40-49
    python recipes/bc_ccil.py --task drawer-close --preset paper --seeds 40 --methods bc ccil
    python recipes/bc_ccil.py --help                            # every option, its default and its choices

Pipeline per (task, seed): expert demonstrations (TorchRL ``Collector``, cached) → dynamics
model (``CCILAugment.fit``) → corrective labels (``CCILAugment.write_labels``), audited in
the true simulator where the task registry has its step → BC with
``torchrl.objectives.BCLoss`` for each method → evaluation over ``eval.episodes`` episodes
at each disturbance level. Methods:

- ``bc``: expert rows only. ``noisebc``: the authors' NoiseBC (a random half of each batch
  gets ``scale·U[0, 1)`` in standardized units). ``noisebc-matched``: zero-mean Gaussian
  noise on every row, fresh each batch, scaled so its mean norm equals this seed's mean
  CCIL label distance (is it just noise?).
- ``ccil``: expert rows plus accepted labels. ``ccil-states``: the same label states with
  the source transition's expert action (is it the corrective *pairing*, or smoothing?).
  ``ccil-isotropic``: each label's displacement from its source state turned to a random
  direction, same length in standardized units, with the source's expert action (is it *where*
  the label lies, or any state that near?: the control for backtrack labels, whose states-only
  twin is the label itself).
  ``ccil-unreg``: labels from an unregularized model. ``ccil-online``:
  ``rb.append_transform(CCILAugment(...))``, fresh labels in every sampled batch.
  ``ccil-filtered``: labels from an ensemble of ``filter_ensemble`` such models, without those
  where the members disagree more than at ``filter_threshold`` of the expert rows.
  ``ccil-selected``: labels from the model the paper's bound picks among its grid on a
  development seed (``results/trust/<task>_selection.json``, written by
  ``results/trust/select_models.py``), trained on each seed like ``ccil``'s.

One BC rule for every method: the policy width is chosen per method among
``bc.hidden_candidates`` on the development seeds (``select_seeds``, never the evaluation
seeds) by mean return over the evaluation noise levels; every policy squashes its action
into the env's box (tanh) and trains ``bc.max_steps`` steps on a cosine schedule (the
recipe that distilled a 3440-return Hopper expert from the same data); a held-out slice of
each method's own training rows (the same expert rows for every method, with the labels
made from them) gives the validation loss (``bc.early_stopping`` stops on it). The per-task
files in ``recipes/configs/`` hold the authors' settings (``../shared/docs/reference-facts.md``
§4); presets apply on top; the command line last. The resolved config is saved beside the cells.

Outputs: one JSON per (task, seed, method) in ``cells_dir`` (default ``<run_dir>/cells``; the campaign passes
``results/table/<task>/cells``, what ``results/table/summarize.py`` reads), each with the
settings it was measured under (``config``); logs, label caches, dynamics and policy resume
files and selection runs in ``run_dir`` (ignored by git). ``--resume`` skips finished cells, a killed
dynamics fit or BC training continues from its resume file, and a trained policy is read back. A run
whose settings differ from those of any finished cell of the row stops and names the difference: one
row, one configuration.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
# torch's OpenMP threads spin while they wait: beside other CPU-bound work that took 3.4× the CPU for the same
# training (choose_threads); sleeping threads cost one idle run 13 % and keep a busy machine's run 3× faster
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import tyro  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer  # noqa: E402
from torchrl.modules import MLP, Actor  # noqa: E402
from torchrl.objectives import BCLoss  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from torchrl_ccil import CCIL_MASK_KEY, CCILAugment  # noqa: E402
from torchrl_ccil.dynamics import SLACK_FORMULATIONS, DynamicsConfig, flush_denormals  # noqa: E402
from torchrl_ccil.dynamics.lipschitz import resolve_lipschitz_name  # noqa: E402
from torchrl_ccil.labels import LabelConfig, control_labels, label_novelty, observation_scale  # noqa: E402
from torchrl_ccil.suite import (  # noqa: E402
    TASKS,
    evaluate,  # noqa: E402
    load_demos,  # noqa: E402
    make_env,
    make_expert,  # noqa: E402
    task_spec,
)
from torchrl_ccil.suite.cells import comparable_settings  # noqa: E402
from torchrl_ccil.suite.report import (  # noqa: E402
    atomic_write_json,
    audit_labels,
    cell_line,
    code_version,
    label_geometry,
    label_scatter,
)

CONFIG_DIR = Path(__file__).parent / "configs"
warnings.filterwarnings("ignore", message="The name target_actor_network_params")  # BCLoss on an Actor: harmless
METHODS = ("bc", "noisebc", "noisebc-matched", "ccil", "ccil-states", "ccil-isotropic", "ccil-unreg", "ccil-online",
           "ccil-filtered", "ccil-selected")
SELECTION_DIR = Path(__file__).resolve().parents[1] / "results" / "trust"
# which labels (Seed.labels kind) each method trains on; "online" fits the regularized model only
LABEL_KIND = {"noisebc-matched": "reg", "ccil": "reg", "ccil-states": "reg", "ccil-isotropic": "reg",
              "ccil-unreg": "unreg", "ccil-filtered": "ens", "ccil-selected": "sel", "ccil-online": "online"}
SWEPT = ("lipschitz", "L", "lam", "sigma")  # what the bound's selection chooses (paper_grid)


def slack_formulation(lipschitz: str) -> dict:
    """``{"slack_formulation": ...}`` for the slack options whose meaning is the authors' (0.2), else ``{}``:
    caches and resume files of 0.1's ``slack`` (now ``slack_lipschitz``) are never served under the new meaning."""
    name = SLACK_FORMULATIONS.get(resolve_lipschitz_name(lipschitz))
    return {"slack_formulation": name} if name not in (None, "v0") else {}


def selected_options(task: str, selection_file: str = "") -> dict:
    """The dynamics options the bound picked for ``task`` on a development seed (``ccil-selected``)."""
    path = Path(selection_file) if selection_file else SELECTION_DIR / f"{task}_selection.json"
    if not path.exists():
        raise SystemExit(f"ccil-selected needs {path}: run `nice -n 15 python results/trust/select_models.py "
                         f"--task {task}` first (the paper's grid on a development seed).")
    best = json.loads(path.read_text())["best_options"]
    return {k: best[k] for k in SWEPT if k in best}


# ============================================================================ config
@dataclass
class BCConfig:
    """Behaviour cloning (the paper: MLP ReLU, lr 1e-3, batch 512)."""

    hidden_candidates: tuple[str, ...] = ("64x64", "256x256")
    """policy widths tried per method on the development seeds, as 64x64 (one entry: no selection)"""
    lr: float = 1e-3
    batch_size: int = 512
    max_steps: int = 30_000
    """gradient steps (the length of the cosine schedule), when epochs is 0"""
    epochs: int = 0
    """> 0: train epochs passes over the method's own training rows instead (steps = ceil(epochs·rows/batch_size)),
    the authors' d3rlpy budget, under which a method with more rows (expert + labels) trains longer"""
    schedule: Literal["cosine", "constant"] = "cosine"
    """learning rate: cosine-annealed to 0 over max_steps, or constant"""
    head: Literal["tanh", "tanh_data", "linear"] = "tanh"
    """tanh: actions squashed into the env's action box; tanh_data: into the demonstrations' own action range
    (d3rlpy's MinMaxActionScaler, fitted on the dataset), for tasks whose box is far wider than what the expert
    uses (the drone's [0, MAX_RPM] against ±2 % around hover); linear: unbounded"""
    obs_clip: float = 0.0
    """clip the standardized observation to ±obs_clip before the MLP (0: no clip; SB3's VecNormalize clips at 10):
    for data whose few rows sit tens of standard deviations out (the drone's reset rows, last RPM 0), where a
    saturated tanh head gives those rows no gradient. Measured on the drones (results/table/reading.md): at 5 the
    first action is right, but hovering policies fly off (the clip hides small-spread deviations they must
    correct), so no task's config sets it"""
    loss: Literal["l2", "l1", "smooth_l1"] = "l2"
    """BCLoss's loss_function (the held-out loss stays the MSE, in every case): l1 for demonstrations whose few
    outlying actions (a take-off transient) would carry a squared error"""
    val_fraction: float = 0.1
    """expert rows held out (with their labels): validation loss logged, and used by early_stopping"""
    eval_every: int = 500
    early_stopping: bool = False
    """stop after `patience` validation checks without improvement and keep the best checkpoint"""
    patience: int = 6
    balanced: bool = False
    """expert rows and labels half and half in each batch (the authors' "balanced")"""
    noisebc_scale: float = 1e-4
    noisebc_mode: Literal["uniform_half", "gaussian"] = "uniform_half"
    checkpoint_seconds: float = 60.0
    """a training policy's whole state is saved in the run directory at most this often (and once trained), so a
    killed run resumes each policy where it stopped, bit for bit, instead of training it again"""


@dataclass
class EvalConfig:
    """Evaluation under disturbance (the paper: 100 episodes per seed)."""

    episodes: int = 100
    noise: tuple[float, ...] = ()
    """disturbance sizes n (empty: the task's levels from the registry: n = 0, the paper's, one larger)"""
    noise_mode: Literal["mix", "gaussian"] = "mix"
    """mix: (1-n)·x + n·u on sensors and actuators (the authors')"""
    select_episodes: int = 30
    """episodes per noise level when selecting the policy width on the development seeds"""
    max_steps: int = 0
    """steps per episode (0: the task's own, as every table cell uses; fewer only for quick checks)"""


@dataclass
class Config:
    task: str = "pendulum"
    """one of the suite's tasks (see the list in --help's epilog)"""
    preset: Literal["quick", "paper", "tiny"] = "quick"
    """quick: one seed, shorter training (minutes); paper: the table's protocol; tiny: a smoke test"""
    config: str = ""
    """a JSON file of settings merged over the task's own recipes/configs/<task>.json (same keys), before the
    preset and the command line: a variant of a row (e.g. recipes/configs/f1tenth-paper-budget.json)"""
    seeds: tuple[int, ...] = tuple(range(40, 50))
    select_seeds: tuple[int, ...] = (1,)
    """development seeds for the width selection (never evaluation seeds)"""
    methods: tuple[str, ...] = ("bc", "noisebc", "noisebc-matched", "ccil", "ccil-states")
    num_trajectories: int = 0
    """0: the paper's Table 4 count"""
    demo_seed: int = 0
    """demonstrations are shared by every seed; training and evaluation vary"""
    exclude_key: str = ""
    """a bool key of the demonstrations whose rows train BC but are neither dynamics targets nor label sources
    (the drones: "is_init", each episode's first step from the reset's zeroed last-RPM inputs); empty: none"""
    dynamics: DynamicsConfig = field(default_factory=lambda: DynamicsConfig(lipschitz="sampled"))
    labels: LabelConfig = field(default_factory=lambda: LabelConfig(technique="disturbed_action", epsilon=1.0))
    bc: BCConfig = field(default_factory=BCConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    clip_label_actions: bool = False
    """clip disturbed label actions into the env's action box before the solve (CCILAugment's action_bounds): a
    label then pairs its state with the action the env executes (off by default: the table's configs predate it)"""
    bound_label_states: bool = False
    """never write a label whose state lies outside the env's observation box (CCILAugment's state_bounds; on
    MetaWorld 0.6-2.4 % of the configs' labels hold a gripper opening beyond it; off by default: the table's
    configs predate it)"""
    online_label_ratio: int = 1
    """labels per expert row in each sampled batch for ccil-online"""
    filter_ensemble: int = 5
    """ccil-filtered: K models (the task's dynamics config each, own init and bootstrap), labels from their mean"""
    filter_threshold: Literal["p50", "p90", "p95", "p99", "p100"] = "p95"
    """ccil-filtered: reject labels whose members' spread exceeds this percentile of the spread at the expert
    rows themselves (fixed before any result)"""
    selection_file: str = ""
    """ccil-selected: the bound's selection to train (default results/trust/<task>_selection.json)"""
    audit_rows: int = 20_000
    """labels executed in the true simulator per seed (a random subset)"""
    threads: int = 0
    """torch threads (0: one per core, sleeping while they wait, so a busy machine is not fought over)"""
    cells_dir: str = ""
    """default: <run_dir>/cells (a run writes into the repository's results/table/<task>/cells only when asked,
    as results/table/campaign.py does)"""
    run_dir: str = ""
    """default: runs/bc_ccil/<task>-<preset> (logs, label caches, selection cells)"""
    resume: bool = False
    labels_only: bool = False
    """fit each seed's models and cache its labels (and audits) in run_dir for every method that needs them, then
    stop: no BC, no cell. One process per seed (the development seed's too, passed in --seeds) fits a row's
    models side by side on separate cores; the run that measures the cells then reads them back"""
    progress: bool = sys.stderr.isatty()
    """progress bars (default: on a terminal); else one line per finished stage"""


PRESETS: dict[str, dict] = {
    "paper": {},
    # minutes on 2 cores: BC vs CCIL and the control that tells pairing from smoothing; 20k BC
    # steps (at 10k the pendulum BC was undertrained: 6 % success at n = 0, 94 % at 30k)
    "quick": {"seeds": (40,), "methods": ("bc", "ccil", "ccil-states"),
              "bc": {"hidden_candidates": ("256x256",), "max_steps": 20_000},
              "dynamics": {"epochs": 20}, "eval": {"episodes": 50}},
    "tiny": {"seeds": (40,), "bc": {"hidden_candidates": ("32x32",), "max_steps": 200, "eval_every": 100},
             "dynamics": {"epochs": 1, "hidden_sizes": (32, 32)},
             "eval": {"episodes": 2, "noise": (0.0,), "select_episodes": 4, "max_steps": 100},
             "num_trajectories": 2, "audit_rows": 200},
}


QUICK_DYNAMICS_UPDATES = 2_000


def quick_dynamics_epochs(cfg: Config, rows: int) -> Config:
    """--preset quick: the preset's epochs, fewer on large demo sets so the model takes ≤ 2,000 gradient steps.

    The drone's and the wall pendulum's ~250k transitions make 20 epochs ~10k steps (a quarter of an hour
    on a core before any policy trains); 2,000 steps keep every task's quick run within minutes.
    """
    per_epoch = max(1, math.ceil(rows * (1 - cfg.dynamics.val_fraction) / cfg.dynamics.batch_size))
    epochs = max(1, min(cfg.dynamics.epochs, QUICK_DYNAMICS_UPDATES // per_epoch))
    if epochs < cfg.dynamics.epochs:
        print(f"[bc_ccil] quick preset: dynamics {epochs} epochs ({epochs * per_epoch} gradient steps on {rows} "
              f"transitions) instead of {cfg.dynamics.epochs}", flush=True)
    return dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, epochs=epochs))


def _merge(cfg, values: dict):
    """Apply a nested dict of overrides to a (nested) dataclass; unknown keys are errors."""
    updates = {}
    for key, value in values.items():
        if key.startswith("_"):
            continue
        if not hasattr(cfg, key):
            raise SystemExit(f"unknown config key {key!r} for {type(cfg).__name__}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            value = _merge(current, value)
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        updates[key] = value
    return dataclasses.replace(cfg, **updates)


def parse_config(argv=None) -> Config:
    argv = list(sys.argv[1:] if argv is None else argv)
    task = _flag(argv, "--task", Config.task)
    preset = _flag(argv, "--preset", Config.preset)
    epilog = "tasks: " + ", ".join(TASKS)
    if task not in TASKS:
        raise SystemExit(f"unknown task {task!r}; {epilog}")
    if preset not in PRESETS:
        raise SystemExit(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    task_file = CONFIG_DIR / f"{task}.json"
    if not task_file.exists():
        raise SystemExit(f"no config for task {task!r} in {CONFIG_DIR}")
    # defaults → the task's registry record → the task's file → the preset → the command line, resolved here
    # and saved beside the cells
    base = _merge(Config(task=task, preset=preset), {"eval": {"noise": task_spec(task).eval_noise}})
    base = _merge(base, json.loads(task_file.read_text()))
    variant = _flag(argv, "--config", "")
    if variant:
        if not Path(variant).is_file():
            raise SystemExit(f"--config {variant}: no such file")
        try:
            extra = json.loads(Path(variant).read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"--config {variant}: not JSON ({e})") from None
        base = _merge(base, {k: v for k, v in extra.items() if k not in ("task", "_comment")})
    base = _merge(base, PRESETS[preset])
    cfg = tyro.cli(Config, args=argv, default=base, description=__doc__.split("\n")[0] + "\n\n" + epilog)
    bad = set(cfg.methods) - set(METHODS)
    if bad:
        raise SystemExit(f"unknown method(s) {sorted(bad)}; choose from {METHODS}")
    for name in cfg.bc.hidden_candidates:
        if not all(h.isdigit() and int(h) > 0 for h in name.split("x")):
            raise SystemExit(f"--bc.hidden-candidates: {name!r} is not a width like 64x64 or 256x256x256")
    if cfg.eval.max_steps < 0:
        raise SystemExit(f"--eval.max-steps must be 0 (the task's own length) or positive, got {cfg.eval.max_steps}")
    if cfg.task != task or cfg.preset != preset:
        raise SystemExit("--task and --preset must be given once")
    check_flags(cfg)
    return cfg


MAX_SEED = 4_000_000  # evaluation resets use env seeds 10_000 + 1000·seed + episode, below 2**32 for every task


def check_flags(cfg: Config) -> None:
    """Refuse, before any work, the flag values the run would fail on late or silently misread (one line each,
    naming the flag), and a task whose simulator is not installed (naming the extra)."""
    missing = task_spec(cfg.task).missing_requirement()
    if missing:
        raise SystemExit(missing)
    for flag, seeds in (("--seeds", cfg.seeds), ("--select-seeds", cfg.select_seeds)):
        if not seeds:
            raise SystemExit(f"{flag} needs at least one seed (e.g. {flag} 40)")
        bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
        if bad:
            raise SystemExit(f"{flag}: seeds are integers in 0..{MAX_SEED:,}, got {bad[0]}")
        if len(set(seeds)) != len(seeds):
            raise SystemExit(f"{flag} lists a seed twice ({sorted(s for s in set(seeds) if seeds.count(s) > 1)}): "
                             f"each seed's cells would be measured twice")
    if not cfg.methods:
        raise SystemExit("--methods needs at least one method")
    for flag, value in (("--eval.episodes", cfg.eval.episodes), ("--eval.select-episodes", cfg.eval.select_episodes),
                        ("--bc.batch-size", cfg.bc.batch_size), ("--bc.max-steps", cfg.bc.max_steps),
                        ("--bc.eval-every", cfg.bc.eval_every)):
        if value < 1:
            raise SystemExit(f"{flag} must be at least 1, got {value}")
    if cfg.bc.epochs < 0:
        raise SystemExit(f"--bc.epochs must be 0 (train --bc.max-steps steps) or positive, got {cfg.bc.epochs}")
    bad = [n for n in cfg.eval.noise if not 0.0 <= n <= 1.0]
    if bad:
        raise SystemExit(f"--eval.noise: a disturbance size n mixes (1 − n)·x + n·u, so it lies in [0, 1]; got "
                         f"{bad[0]}")
    if cfg.dynamics.checkpoint is not None:
        raise SystemExit("--dynamics.checkpoint is set by the recipe (one resume file per seed and model, under "
                         "--run-dir); give --run-dir instead")
    if "ccil-selected" in cfg.methods:
        selected_options(cfg.task, cfg.selection_file)  # a missing selection file fails now, not after the first cell
    elif cfg.selection_file and not Path(cfg.selection_file).is_file():
        raise SystemExit(f"--selection-file {cfg.selection_file}: no such file")


def _flag(argv: list[str], name: str, default: str) -> str:
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return default


# ============================================================================ pieces
class Standardize(nn.Module):
    """Fixed observation standardization inside the policy: ``(x − mean)/(std + 1e-3)`` (d3rlpy's, the authors').

    The 1e-3 matters: MetaWorld observations hold dims that are constant in the demos (unused
    object slots); with ``std`` clamped at 1e-6 instead, a disturbance of n = 3e-4 moved them
    by hundreds of standard deviations and BC fell from 100 % to 0 % success (measured).
    """

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, clip: float = 0.0):
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std + 1e-3)
        self.clip = float(clip)

    def forward(self, x):
        z = (x - self.mean) / self.std
        return z.clamp(-self.clip, self.clip) if self.clip > 0 else z


class SquashToBox(nn.Module):
    """``low + (high − low)·(tanh(z) + 1)/2``: the policy's action stays inside the env's box."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def forward(self, z):
        return self.low + (self.high - self.low) * (torch.tanh(z) + 1) / 2


def make_policy(obs_mean, obs_std, act_box, hidden, head: str, obs_clip: float = 0.0) -> Actor:
    low, high = act_box
    layers = [
        Standardize(obs_mean, obs_std, obs_clip),
        MLP(in_features=obs_mean.numel(), out_features=low.numel(), num_cells=list(hidden), activation_class=nn.ReLU),
    ]
    if head in ("tanh", "tanh_data"):
        layers.append(SquashToBox(low, high))
    return Actor(nn.Sequential(*layers), in_keys=["observation"], out_keys=["action"])


def action_box(task: str, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The env's action bounds (the demonstrations' range where the spec is unbounded)."""
    from torchrl.data import Bounded

    spec = make_env(task).full_action_spec["action"]
    if isinstance(spec, Bounded) and torch.isfinite(spec.space.low).all() and torch.isfinite(spec.space.high).all():
        return spec.space.low.float().reshape(-1), spec.space.high.float().reshape(-1)
    return action.min(0).values, action.max(0).values


def rows_buffer(td: TensorDict, batch_size: int) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(max(td.shape[0], 1)), sampler=RandomSampler(),
                                batch_size=batch_size)
    rb.extend(td)
    return rb


def bc_rows(td: TensorDict) -> TensorDict:
    """The keys BC reads, with the ("ccil", "valid") mask (expert rows: all valid)."""
    valid = td.get(CCIL_MASK_KEY) if CCIL_MASK_KEY in td.keys(True) else torch.ones(td.shape, dtype=torch.bool)
    out = td.select("observation", "action")
    out.set(CCIL_MASK_KEY, valid)
    return out


def gaussian_mean_norm(dim: int) -> float:
    """E‖z‖ for z ~ N(0, I_dim): √2·Γ((d+1)/2)/Γ(d/2)."""
    return math.sqrt(2.0) * math.exp(math.lgamma((dim + 1) / 2) - math.lgamma(dim / 2))


SAMPLE_BLOCK = 64
"""BC batches drawn per replay-buffer call (:class:`BlockSampler`; 1: one ``sample()`` per step)."""


class BlockSampler:
    """One replay buffer's batches, drawn ``block`` at a time: the same batches as one ``rb.sample()`` per step.

    Why by hand: a ``sample()`` call costs about as much as a 64×64 policy's whole step (~1 ms of
    TensorDict and sampler overhead); one call for 64 batches makes BC steps ~10 % faster here
    (64×64 and 256×256). Bit-identical: ``RandomSampler`` draws ``torch.randint`` from the global
    stream, and one draw of ``block × B`` indices equals ``block`` draws of ``B`` (tested), so the
    policies, cells and resume files are those of per-step sampling. :meth:`rng` is the stream as
    per-step sampling would leave it (for checkpoints), :meth:`rewind` restores it at the end.
    """

    def __init__(self, td: TensorDict, batch_size: int, block: int = 64):
        self.rb = rows_buffer(td, batch_size * block)  # its own sample() is one block
        self.block, self.batch = block, batch_size
        self.rows, self.pos, self.before = None, block, None

    def next(self) -> TensorDict:
        if self.pos == self.block:
            self.before = torch.get_rng_state()
            self.rows, self.pos = bc_rows(self.rb.sample()), 0
        self.pos += 1
        return self.rows[(self.pos - 1) * self.batch: self.pos * self.batch]

    def rng(self) -> torch.Tensor:
        """The global RNG state after the batches handed out so far, had each been one ``sample()``."""
        if self.before is None or self.pos == self.block:
            return torch.get_rng_state()
        now = torch.get_rng_state()
        torch.set_rng_state(self.before)
        # the draw of the batches handed out (a checkpoint's rare cost)
        torch.randint(0, len(self.rb), (self.pos * self.batch,))
        state = torch.get_rng_state()
        torch.set_rng_state(now)
        return state

    def rewind(self) -> None:
        torch.set_rng_state(self.rng())
        self.rows, self.pos, self.before = None, self.block, None


def train_bc(cfg: Config, seed, hidden, data, obs_stats, method, logger, noise=None, online=None, resume=None):
    """BCLoss for ``bc.max_steps`` steps (validation loss on ``data["val"]``); returns the policy and its record.

    ``data``: {"train": TensorDict, "val": TensorDict} of bc_rows (``train`` may hold
    ``is_corrective`` for the balanced mix); ``noise(batch, g)`` perturbs sampled
    observations; ``online``: a replay buffer with ``CCILAugment`` appended (ccil-online).
    ``resume``: a file (named by everything the policy depends on) where the training state is saved every
    ``bc.checkpoint_seconds`` and the trained policy at the end: a killed run continues from it bit for bit
    (model, Adam, schedule, every random stream), a finished one is read back without training.
    """
    torch.manual_seed(seed)
    mean, std, box, data_range = obs_stats
    if cfg.bc.head == "tanh_data":  # the demonstrations' range, inside the env's box
        box = tuple(d.clamp(box[0], box[1]) for d in data_range)
    policy = make_policy(mean, std, box, hidden, cfg.bc.head, cfg.bc.obs_clip)
    loss_fn = BCLoss(policy, loss_function=None if cfg.bc.loss == "l2" else cfg.bc.loss)  # None: BCLoss's own l2
    loss_fn.loss_mask_key = CCIL_MASK_KEY
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.bc.lr)
    bs = cfg.bc.batch_size
    train = data["train"]
    # the budget: a fixed number of steps, or (bc.epochs) passes over this method's own rows
    total = cfg.bc.max_steps if cfg.bc.epochs == 0 else math.ceil(cfg.bc.epochs * train.shape[0] / bs)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, total) if cfg.bc.schedule == "cosine" else None
    g = torch.Generator().manual_seed(seed)
    blocks = None
    if cfg.bc.balanced and "is_corrective" in train.keys():
        corrective = train["is_corrective"]
        pools = [rows_buffer(bc_rows(train[~corrective]), bs // 2),
                 rows_buffer(bc_rows(train[corrective]), bs - bs // 2)]
    elif online is None:
        blocks = BlockSampler(bc_rows(train), bs, SAMPLE_BLOCK)
    val = data["val"]

    def val_loss() -> float:
        with torch.no_grad():
            err = ((policy(val.select("observation"))["action"] - val["action"]) ** 2).mean(-1)
            mask = val.get(CCIL_MASK_KEY).float()
            return float((err * mask).sum() / mask.sum().clamp_min(1))

    best, best_state, best_step, bad, start = math.inf, None, 0, 0, 0
    transform = online.transform if online is not None else None  # the online labels' own random stream

    def training_state(next_step: int, done: bool = False) -> dict:
        state = {"policy": policy.state_dict(), "step": next_step, "done": done, "best": best, "best_step": best_step,
                 "bad": bad, "best_state": None}
        if not done:  # what the rest of the run draws from (a trained policy is already its best state)
            state |= {"best_state": best_state, "optim": optim.state_dict(),
                      "sched": sched.state_dict() if sched else None,
                      "rng": blocks.rng() if blocks else torch.get_rng_state(), "g": g.get_state(),
                      "online": transform.state_dict() if transform is not None else None}
        return state

    def save(state: dict) -> None:
        resume.parent.mkdir(parents=True, exist_ok=True)
        tmp = resume.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, resume)

    saved = torch.load(resume, weights_only=True) if resume is not None and resume.exists() else None  # our file
    if saved is not None:
        policy.load_state_dict(saved["policy"])
        best, best_step, bad, best_state, start = (saved[k] for k in ("best", "best_step", "bad", "best_state",
                                                                      "step"))
        if saved["done"]:
            return policy, json.loads(saved["record"])
        optim.load_state_dict(saved["optim"])
        if sched is not None:
            sched.load_state_dict(saved["sched"])
        torch.set_rng_state(saved["rng"])  # the stream as per-batch sampling leaves it after ``start`` batches
        g.set_state(saved["g"])
        if transform is not None:
            transform.load_state_dict(saved["online"])
    last_save = time.monotonic()
    step = start - 1
    bar = tqdm(range(start, total), desc=f"bc {method} s{seed}", disable=not cfg.progress, leave=False,
               initial=start, total=total)
    for step in bar:
        if online is not None:
            batch = bc_rows(online.sample().reshape(-1))  # [B, 1 + k] → rows; rejected labels masked
        else:
            batch = blocks.next() if blocks else torch.cat([bc_rows(p.sample()) for p in pools], 0)
        if noise is not None:
            batch.set("observation", noise(batch["observation"], g))
        loss = loss_fn(batch)["loss_bc"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        if sched is not None:
            sched.step()
        if (step + 1) % cfg.bc.eval_every == 0 or step + 1 == total:
            v = val_loss()
            logger.log_scalar("bc/val_loss", v, step=step)
            logger.log_scalar("bc/loss", loss.item(), step=step)
            if v < best:
                best, best_step, bad = v, step + 1, 0
                if cfg.bc.early_stopping:
                    best_state = {k: t.clone() for k, t in policy.state_dict().items()}
            elif cfg.bc.early_stopping:
                bad += 1
                if bad >= cfg.bc.patience:
                    break
        if resume is not None and time.monotonic() - last_save >= cfg.bc.checkpoint_seconds:
            save(training_state(step + 1))
            last_save = time.monotonic()
    if blocks:
        blocks.rewind()  # leave the global stream where per-batch sampling leaves it: later draws are unchanged
    if best_state is not None:
        policy.load_state_dict(best_state)
    final = val_loss()
    record = {"hidden": list(hidden), "steps_run": step + 1, "best_step": best_step if best_state else step + 1,
              "best_val_loss": best, "final_val_loss": final}
    if resume is not None:  # the trained policy: a run killed while evaluating it does not train it again
        save(training_state(step + 1, done=True) | {"record": json.dumps(record)})
    return policy, record


def run_eval(cfg: Config, policy, seed: int, episodes: int, partial: Path | None = None) -> dict:
    """Each noise level's evaluation; with ``partial`` (a file beside the policy's resume file) every finished
    level is kept there, so a run killed mid-evaluation evaluates only the levels it had not finished."""
    out = json.loads(partial.read_text()) if partial is not None and partial.exists() else {}
    for n in cfg.eval.noise:
        if str(n) in out:
            continue
        # evaluation seeds never overlap: seed s runs reset seeds 10_000 + 1000·s + [0, episodes)
        res = evaluate(policy, cfg.task, episodes=episodes, seed=10_000 + 1000 * seed, obs_noise=n, act_noise=n,
                       noise_mode=cfg.eval.noise_mode, max_steps=cfg.eval.max_steps or None)
        out[str(n)] = res.to_dict() | {"returns": [round(r, 3) for r in res.returns.tolist()]}
        if partial is not None:
            atomic_write_json(partial, out)
    return {str(n): out[str(n)] for n in cfg.eval.noise}


def expert_transitions(cfg: Config, progress: bool = False) -> TensorDict:
    """The task's demonstrations (``cfg.num_trajectories``, ``cfg.demo_seed``) as one TensorDict of the keys the
    recipe reads, copied out of the storage."""
    rb = load_demos(cfg.task, cfg.num_trajectories or None, seed=cfg.demo_seed, allow_pickle=True, progress=progress)
    expert = rb.storage[: len(rb.storage)]
    if cfg.exclude_key and cfg.exclude_key not in expert.keys(True):
        raise SystemExit(f"exclude_key {cfg.exclude_key!r} is not in {cfg.task}'s demonstrations "
                         f"(keys: {sorted(map(str, expert.keys(True, True)))}).")
    return expert.select(*[k for k in ("observation", "action", ("next", "observation"), ("next", "done"),
                                       ("next", "terminated"), ("next", "truncated"), "episode",
                                       cfg.exclude_key or None)
                           if k is not None and k in expert.keys(True)]).clone()


def demos_digest(expert: TensorDict) -> str:
    """The demonstrations' content (sha1): what every cache and resume file built from them is keyed by."""
    h = hashlib.sha1()
    for key in ("observation", "action", ("next", "observation"), ("next", "done")):
        h.update(expert[key].contiguous().numpy().tobytes())
    return h.hexdigest()


# ============================================================================ one seed
class Seed:
    """Everything one seed's cells share: the held-out split, the labels (built once), the models."""

    def __init__(self, cfg: Config, seed: int, expert: TensorDict, run_dir: Path, figure_dir: Path):
        self.cfg, self.seed, self.expert, self.run_dir, self.figure_dir = cfg, seed, expert, run_dir, figure_dir
        n = expert.shape[0]
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        self.is_val = torch.zeros(n, dtype=torch.bool)
        self.is_val[perm[: int(round(cfg.bc.val_fraction * n))]] = True
        obs = expert["observation"]
        act = expert["action"].float()
        self.obs_stats = (obs.mean(0), obs.std(0), action_box(cfg.task, expert["action"]),
                          (act.min(0).values, act.max(0).values))  # the box, and the demonstrations' own range
        self._labels: dict[str, tuple[TensorDict, dict]] = {}
        self._augs: dict[str, CCILAugment] = {}
        self.demo_digest = demos_digest(expert)  # caches built from other demonstrations are never served

    def label_action_bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The env's action box for CCILAugment(action_bounds=...) when ``clip_label_actions`` is set."""
        return self.obs_stats[2] if self.cfg.clip_label_actions else None

    def label_state_bounds(self):
        """The env's observation spec for CCILAugment(state_bounds=...) when ``bound_label_states`` is set."""
        if not self.cfg.bound_label_states:
            return None
        spec = make_env(self.cfg.task).observation_spec["observation"]
        return spec if hasattr(spec.space, "low") else None  # no box: nothing to bound

    def expert_rows(self) -> dict:
        e = bc_rows(self.expert)
        return {"train": e[~self.is_val], "val": e[self.is_val]}

    def augmenter(self, kind: str) -> CCILAugment:
        cfg = self.cfg
        if kind not in self._augs:
            dyn = dataclasses.asdict(cfg.dynamics)
            for k in ("seed", "progress", "device"):
                dyn.pop(k)
            if kind == "unreg":
                dyn["lipschitz"] = "none"
            if kind == "sel":  # ccil-selected: the bound's choice among the paper's grid
                dyn.update(selected_options(cfg.task, cfg.selection_file))
            labels = dataclasses.asdict(cfg.labels)
            if kind == "ens":  # ccil-filtered: an ensemble of the same model, labels filtered by its spread
                dyn["ensemble"] = cfg.filter_ensemble
                labels["max_disagreement"] = cfg.filter_threshold
            # a killed fit resumes from its own file (named by everything it depends on) instead of starting over
            # (new demonstrations: a new file, not an error)
            keyed = {k: v for k, v in dyn.items() if not (k == "val_metric" and v == "mse")}  # added later
            if cfg.exclude_key:  # added later too: in the name only when set
                keyed["exclude_key"] = cfg.exclude_key
            keyed.update(slack_formulation(dyn["lipschitz"]))
            digest = hashlib.sha1(json.dumps([keyed, self.demo_digest], sort_keys=True,
                                             default=str).encode()).hexdigest()[:10]
            dyn["checkpoint"] = str(self.run_dir / "dynamics" / f"{cfg.task}_s{self.seed}_{kind}_{digest}.pt")
            logger = CSVLogger(f"dynamics_{kind}_s{self.seed}", log_dir=str(self.run_dir / "logs"))
            aug = CCILAugment(**labels, seed=self.seed, progress=cfg.progress, logger=logger,
                              device=cfg.dynamics.device, exclude_key=cfg.exclude_key or None,
                              action_bounds=self.label_action_bounds(), state_bounds=self.label_state_bounds(),
                              **dyn)
            t0 = time.perf_counter()
            self._augs[kind] = aug.fit(rows_buffer(self.expert, 512))
            print(f"[bc_ccil] s{self.seed} dynamics ({kind}): {time.perf_counter() - t0:.0f}s, "
                  f"val ε p50 {aug.report.val_error['p50']:.3g}", flush=True)
        return self._augs[kind]

    def labels(self, kind: str) -> tuple[TensorDict, dict]:
        """Accepted labels of the regularized ("reg") or unregularized model, and their record."""
        if kind in self._labels:
            return self._labels[kind]
        # keyed by everything the labels depend on, so a changed config never reads stale labels
        dyn, lab = dataclasses.asdict(self.cfg.dynamics), dataclasses.asdict(self.cfg.labels)
        # options added later, at their defaults, leave the key as it was (caches of earlier runs stay valid)
        if dyn.get("ensemble") == 1:
            dyn.pop("ensemble")
        if dyn.get("val_metric") == "mse":
            dyn.pop("val_metric")
        dyn.pop("checkpoint"), dyn.pop("checkpoint_seconds")  # where a fit resumes from, not what it learns
        if lab.get("max_disagreement") is None:
            lab.pop("max_disagreement")
        parts = [dyn, lab, self.cfg.num_trajectories, self.cfg.demo_seed, self.cfg.audit_rows]
        if self.cfg.exclude_key:
            parts.append({"exclude_key": self.cfg.exclude_key})
        if slack_formulation(self.cfg.dynamics.lipschitz):  # "slack" changed meaning in 0.2: no stale cache
            parts.append(slack_formulation(self.cfg.dynamics.lipschitz))
        if kind == "ens":
            parts.append([self.cfg.filter_ensemble, self.cfg.filter_threshold])
        if self.cfg.clip_label_actions:  # in the key only when set: earlier caches stay valid
            parts.append({"clip_label_actions": True})
        if self.cfg.bound_label_states:
            parts.append({"bound_label_states": True})
        if kind == "sel":
            parts.append(selected_options(self.cfg.task, self.cfg.selection_file))
        key = json.dumps(parts, sort_keys=True)
        digest = hashlib.sha1(key.encode()).hexdigest()[:10]
        path = self.run_dir / "labels" / f"{self.cfg.task}_s{self.seed}_{kind}_{digest}.pt"
        saved = torch.load(path, weights_only=True) if path.exists() else None  # our own file: plain tensors
        if saved is not None and saved.get("demos", self.demo_digest) != self.demo_digest:
            # built from other demonstrations (a retrained expert's): rebuilt, never served. Files written before
            # the digest was kept have none; their demonstrations were checked unchanged when it was added.
            print(f"[bc_ccil] {path.name} was built from other demonstrations: rebuilding it", flush=True)
            saved = None
        if saved is not None:
            labels = TensorDict.from_dict(saved["labels"], batch_size=[int(saved["rows"])])
            info = json.loads(saved["info"])
        else:
            aug = self.augmenter(kind)
            t0 = time.perf_counter()
            written = aug.write_labels(rows_buffer(self.expert, 512), progress=self.cfg.progress).storage
            labels = written[: len(written)] if len(written) else TensorDict({}, batch_size=[0])
            info = {"dynamics": {k: v for k, v in aug.report.to_dict().items() if k != "history"},
                    "label_counts": aug.counts.to_dict(), "label_summary": aug.label_summary.to_dict(),
                    "label_seconds": time.perf_counter() - t0}
            info["audit"] = audit_labels(self.cfg.task, labels, self.expert, self.cfg.audit_rows, seed=self.seed)
            figure = self.figure_dir / f"labels_{kind}.png"
            if not figure.exists():  # one picture per task and model (the first seed to get there), beside the cells
                label_scatter(self.cfg.task, self.expert, labels, figure,
                              title=f"{self.cfg.task} seed {self.seed}: {kind} model's labels (cf. Fig. 3b)")
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            torch.save({"labels": labels.to_dict(), "rows": labels.shape[0], "info": json.dumps(info),
                        "demos": self.demo_digest}, tmp)
            os.replace(tmp, path)
        info["geometry"] = label_geometry(labels, self.expert)  # afresh: older caches get fields added since
        # what the labels add to the demonstrations: reach (distance to the nearest row) and a different answer
        info["novelty"] = label_novelty(labels, self.expert, seed=self.seed).to_dict() if labels.shape[0] else {}
        self._labels[kind] = (labels, info)
        return labels, info

    def label_rows(self, kind: str, states_only: bool = False, isotropic: bool = False) -> dict:
        """Expert rows plus labels, split by the source row's held-out flag; ``states_only`` / ``isotropic``: the
        labels' control of that name instead (``torchrl_ccil.labels.control_labels``)."""
        labels, _ = self.labels(kind)
        self.isotropic_summary = {"rows": 0}
        if labels.shape[0] == 0:
            rows = self.expert_rows()
            return rows
        lab = bc_rows(labels)
        src = labels["ccil", "source_index"].reshape(-1)
        if states_only or isotropic:
            std = observation_scale(self.expert)
            ctl = control_labels(labels, self.expert, "isotropic" if isotropic else "states", seed=self.seed, std=std)
            if isotropic:  # what the control keeps (the length) and what it changes (the direction)
                source, scale = self.expert["observation"][src], torch.where(std > 0, std, torch.ones_like(std))
                was, now = (lab["observation"] - source) / scale, (ctl["observation"] - source) / scale
                self.isotropic_summary = {
                    "rows": int(src.numel()), "mean_length_std": float(now.norm(dim=-1).mean()),
                    "label_mean_length_std": float(was.norm(dim=-1).mean()),
                    "cosine_with_label_median": float(torch.nn.functional.cosine_similarity(was, now, -1).median())}
            lab.set("observation", ctl["observation"])
            lab.set("action", ctl["action"])
        lab.set("is_corrective", torch.ones(lab.shape, dtype=torch.bool))
        e = bc_rows(self.expert)
        e.set("is_corrective", torch.zeros(e.shape, dtype=torch.bool))
        val_lab = self.is_val[src]
        return {"train": torch.cat([e[~self.is_val], lab[~val_lab]], 0),
                "val": torch.cat([e[self.is_val], lab[val_lab]], 0)}

    def bc_resume(self, method: str, hidden) -> Path:
        """Where one policy's training resumes from: named by everything it depends on (settings, seed, method,
        width, demonstrations), so a file of another configuration is never read."""
        settings = measured_config(dataclasses.asdict(self.cfg))
        if settings.get("dynamics.val_metric") == "mse":  # added later: at its default the name stays as it was
            settings.pop("dynamics.val_metric")
        key = json.dumps([settings, method, self.seed, list(hidden), self.demo_digest], sort_keys=True, default=str)
        digest = hashlib.sha1(key.encode()).hexdigest()[:10]
        return self.run_dir / "bc" / f"{self.cfg.task}_s{self.seed}_{method}_{'x'.join(map(str, hidden))}_{digest}.pt"

    def run(self, method: str, hidden, logger):
        """Train one method's policy; returns (policy, record)."""
        cfg, extra = self.cfg, {}
        resume = self.bc_resume(method, hidden)
        if method in ("bc", "noisebc", "noisebc-matched"):
            data, noise = self.expert_rows(), None
            std = self.obs_stats[1].clamp_min(1e-6)
            if method == "noisebc":
                if cfg.bc.noisebc_mode == "uniform_half":  # the authors': half the batch, scale·U[0,1) in std units
                    def noise(x, g):
                        half = torch.rand(x.shape[0], 1, generator=g) < 0.5
                        return x + cfg.bc.noisebc_scale * torch.rand(x.shape, generator=g) * std * half
                else:
                    def noise(x, g):
                        return x + cfg.bc.noisebc_scale * torch.randn(x.shape, generator=g) * std
            elif method == "noisebc-matched":  # mean ‖noise‖ = this seed's mean CCIL label distance
                labels, _ = self.labels("reg")
                dist = float(labels["ccil", "distance"].mean()) if labels.shape[0] else 0.0
                scale = dist / gaussian_mean_norm(self.expert["observation"].shape[-1])
                extra["noise_std"], extra["matched_distance"] = scale, dist

                def noise(x, g):
                    return x + scale * torch.randn(x.shape, generator=g)
            policy, rec = train_bc(cfg, self.seed, hidden, data, self.obs_stats, method, logger, noise=noise,
                                   resume=resume)
        elif method == "ccil-online":
            aug = self.augmenter("reg")
            online_aug = CCILAugment(**dataclasses.asdict(cfg.labels), dynamics=aug.dynamics, seed=self.seed,
                                     label_ratio=cfg.online_label_ratio, progress=False,
                                     action_bounds=self.label_action_bounds(),
                                     state_bounds=self.label_state_bounds(),
                                     cache_labels=cfg.labels.technique == "backtrack")
            data = self.expert_rows()
            rb = rows_buffer(self.expert[~self.is_val], cfg.bc.batch_size // (1 + cfg.online_label_ratio))
            online_aug.fit(rb)  # a given model: measures its ε and constants on the training rows
            rb.append_transform(online_aug)
            policy, rec = train_bc(cfg, self.seed, hidden, data, self.obs_stats, method, logger, online=rb,
                                   resume=resume)
            extra["sample_counts"] = online_aug.sample_counts.to_dict()
        else:
            kind = LABEL_KIND[method]
            data = self.label_rows(kind, states_only=method == "ccil-states", isotropic=method == "ccil-isotropic")
            policy, rec = train_bc(cfg, self.seed, hidden, data, self.obs_stats, method, logger, resume=resume)
            _, info = self.labels(kind)
            if method == "ccil-isotropic":  # not the labels' own states: their audit, geometry and novelty don't apply
                info = {k: v for k, v in info.items() if k not in ("audit", "geometry", "novelty")}
                info["isotropic"] = self.isotropic_summary
            extra.update(info)
        rec["train_rows"] = int(data["train"].shape[0])
        return policy, rec | extra


# ============================================================================ run
def select_width(cfg: Config, method: str, seeds: dict, expert, run_dir: Path, select_dir: Path):
    """The policy width for ``method``: best mean return on the development seeds (cells kept in ``select_dir``)."""
    current = measured_config(dataclasses.asdict(cfg))
    if len(cfg.bc.hidden_candidates) == 1:
        return parse_width(cfg.bc.hidden_candidates[0]), {}
    scores = {}
    for name in cfg.bc.hidden_candidates:
        hidden, vals = parse_width(name), []
        for s in cfg.select_seeds:
            path = select_dir / f"{cfg.task}_s{s}_{method}_{name}.json"
            if path.exists():
                cell = json.loads(path.read_text())
            else:
                seed = seeds.setdefault(s, Seed(cfg, s, expert, run_dir, select_dir.parent))
                logger = CSVLogger(f"select_{method}_{name}_s{s}", log_dir=str(run_dir / "logs"))
                policy, rec = seed.run(method, hidden, logger)
                kept = ("hidden", "steps_run", "best_step", "best_val_loss")
                partial = seed.bc_resume(method, hidden).with_suffix(f".eval{cfg.eval.select_episodes}.json")
                cell = {"task": cfg.task, "seed": s, "method": method,
                        "eval": run_eval(cfg, policy, s, cfg.eval.select_episodes, partial),
                        "bc": {k: v for k, v in rec.items() if k in kept}, "config": current}
                atomic_write_json(path, cell)
            vals.append(sum(v["return_mean"] for v in cell["eval"].values()) / len(cell["eval"]))
        scores[name] = sum(vals) / len(vals)
    best = max(scores, key=scores.get)
    return parse_width(best), {"scores": scores, "seeds": list(cfg.select_seeds)}


# where and how a run goes, not what it measures: a cell stays valid when only these change
RUN_ONLY = frozenset({"seeds", "methods", "threads", "cells_dir", "run_dir", "resume", "labels_only", "progress",
                      "config",
                      "dynamics.progress", "dynamics.device", "dynamics.chunk_size", "dynamics.max_in_memory_bytes",
                      "dynamics.checkpoint", "dynamics.checkpoint_seconds", "bc.checkpoint_seconds"})


class ConfigChanged(RuntimeError):
    """A finished cell was measured under other settings than the run resuming it."""


def measured_config(config: dict) -> dict:
    """The flattened settings a cell's numbers depend on (``bc.max_steps``, ``labels.delta``, ...)."""
    flat = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" not in RUN_ONLY:
                flat[f"{prefix}{k}"] = v
    walk(config, "")
    # added later: at their defaults every name and settings hash stays as it was
    for key, default in (("exclude_key", ""), ("bc.loss", "l2"), ("bc.obs_clip", 0.0), ("clip_label_actions", False),
                         ("bound_label_states", False), ("eval.max_steps", 0), ("bc.epochs", 0)):
        if flat.get(key) == default:
            flat.pop(key)
    return json.loads(json.dumps(flat))  # tuples as lists, as a cell reads back


def check_same_config(path: Path, saved: dict | None, current: dict) -> None:
    """Refuse to reuse a cell measured under other settings (options added since, absent from ``saved``, keep
    their old behaviour at their defaults, so they do not count)."""
    if saved is None:
        return
    changed = [f"{k}: {saved[k]!r} then, {current[k]!r} now" for k in sorted(saved.keys() & current.keys())
               if saved[k] != current[k]]
    if changed:
        raise ConfigChanged(
            f"{path} was measured under other settings ({'; '.join(changed)}). Cells of two configurations never "
            f"share a row: move the old cells out of {path.parent} (or give this configuration its own --cells-dir), "
            f"or restore the old settings to resume."
        )


def parse_width(name: str) -> tuple[int, ...]:
    return tuple(int(h) for h in name.split("x"))


def choose_threads(requested: int) -> tuple[int, str]:
    """``(torch threads, why)``: ``requested`` if given, else one per core, whose OpenMP threads sleep while they
    wait (``OMP_WAIT_POLICY=PASSIVE``, set before torch is imported) instead of spinning against other work.

    Measured (benchmarks/RESULTS.md, "threads beside other work"): a 256×256 BC step with 2 threads takes 4.2 ms
    idle and 20.1 ms beside two CPU-bound processes with torch's spinning threads (3.4× the CPU time for the same
    work), 6.7 ms with them sleeping, 9.0 ms with one thread.
    """
    if requested:
        return requested, "--threads"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores, f"one per core; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}: --threads N to choose"


# subnormal floats flushed to zero for the whole run, BC too (and the caller's mode restored after it): weights
# that decay into that range made CPU training several times slower (torchrl_ccil/dynamics/denormals.py)
@flush_denormals()
def main(argv=None) -> list[dict]:
    cfg = parse_config(argv)
    threads, why = choose_threads(cfg.threads)
    torch.set_num_threads(threads)
    print(f"[bc_ccil] {threads} torch thread{'s' * (threads > 1)} ({why})", flush=True)
    run_dir = Path(cfg.run_dir or f"runs/bc_ccil/{cfg.task}-{cfg.preset}")
    cells_dir = Path(cfg.cells_dir or run_dir / "cells")
    run_dir.mkdir(parents=True, exist_ok=True)
    cells_dir.mkdir(parents=True, exist_ok=True)
    print(f"[bc_ccil] task {cfg.task}, preset {cfg.preset}, seeds {list(cfg.seeds)}, methods {list(cfg.methods)}; "
          f"cells in {cells_dir}", flush=True)
    if cfg.preset != "paper":
        cut = f" of {cfg.eval.max_steps} steps (not the task's whole episode)" if cfg.eval.max_steps else ""
        print(f"[bc_ccil] {cfg.preset} preset: BC trains {cfg.bc.max_steps} steps and {cfg.eval.episodes} "
              f"episodes{cut} per level; the table's protocol (--preset paper: 30,000 steps, width selected per "
              f"method) trains BC to its best, see results/table.md", flush=True)
    expert = expert_transitions(cfg, progress=cfg.progress)
    expert_path = cells_dir.parent / "expert.json"
    if not expert_path.exists() or not cfg.resume:
        ev = run_eval(cfg, make_expert(cfg.task), 0, cfg.eval.episodes)
        atomic_write_json(expert_path, {"task": cfg.task, "eval": ev, "demo_transitions": expert.shape[0]})
    print(f"[bc_ccil] {expert.shape[0]} expert transitions", flush=True)
    given = list(sys.argv[1:] if argv is None else argv)
    if cfg.preset == "quick" and not any(a.startswith("--dynamics.epochs") for a in given):  # a given count wins
        cfg = quick_dynamics_epochs(cfg, expert.shape[0])
    current = measured_config(dataclasses.asdict(cfg))
    beside = cells_dir.parent / "config.json"
    # cells written before cells recorded their settings were measured under the config.json beside them
    legacy = measured_config(json.loads(beside.read_text())) if beside.exists() else None
    # every cell the row keeps, whichever seeds this run covers (a campaign runs one at a time), and the width
    # selection's cells (always reused); only the cells this run measures afresh may differ
    rewritten = set() if cfg.resume else {cells_dir / f"{cfg.task}_s{s}_{m}.json"
                                          for s in cfg.seeds for m in cfg.methods}
    for path in sorted([*cells_dir.glob("*.json"), *(cells_dir.parent / "select").glob("*.json")]):
        if path not in rewritten:
            cell = json.loads(path.read_text())
            saved = cell.get("config", legacy)
            method = cell.get("method")  # a BC cell depends on no model or label setting, ccil-unreg on no
            # Lipschitz option, only noisebc on NoiseBC's scale (torchrl_ccil.suite.cells)
            check_same_config(path, None if saved is None else comparable_settings(method, saved),
                              comparable_settings(method, current))
    atomic_write_json(run_dir / "config.json", dataclasses.asdict(cfg))
    code = code_version(Path(__file__).resolve().parent)  # the checkout this recipe runs from (a frozen worktree)
    seeds: dict[int, Seed] = {}
    widths = {}
    cells = []
    if cfg.labels_only:
        kinds = list(dict.fromkeys(LABEL_KIND[m] for m in cfg.methods if m in LABEL_KIND))
        for seed in cfg.seeds:
            state = Seed(cfg, seed, expert, run_dir, cells_dir.parent)
            for kind in kinds:
                if kind == "online":  # fresh labels every batch: only its model is fitted ahead
                    state.augmenter("reg")
                    continue
                labels, _ = state.labels(kind)
                print(f"[bc_ccil] s{seed} labels ({kind}): {labels.shape[0]} cached in {run_dir / 'labels'}",
                      flush=True)
        return []
    todo = [(s, m) for s in cfg.seeds for m in cfg.methods]
    for seed, method in tqdm(todo, desc="cells", disable=not cfg.progress):
        path = cells_dir / f"{cfg.task}_s{seed}_{method}.json"
        if cfg.resume and path.exists():
            cells.append(json.loads(path.read_text()))
            continue
        twin = cells_dir / f"{cfg.task}_s{seed}_ccil.json"
        if method == "ccil-states" and cfg.labels.technique == "backtrack" and twin.exists():
            # a backtrack label already carries its source row's expert action: the states-only
            # control trains on exactly ccil's rows (measured bit-identical on Hopper), so reuse it
            twin_cell = json.loads(twin.read_text())
            cell = twin_cell | {"method": method, "identical_to": "ccil", "seconds": 0.0,  # a copy costs nothing
                                "why": "backtrack labels carry the source row's expert action"}
            atomic_write_json(path, cell)
            cells.append(cell)
            print(cell_line(cell) + f" (= ccil's cell, measured in {twin_cell.get('seconds', 0):.0f}s: backtrack "
                  "labels carry the expert action)", flush=True)
            continue
        if method not in widths:
            widths[method] = select_width(cfg, method, seeds, expert, run_dir, cells_dir.parent / "select")
        hidden, selection = widths[method]
        t0 = time.perf_counter()
        state = seeds.setdefault(seed, Seed(cfg, seed, expert, run_dir, cells_dir.parent))
        logger = CSVLogger(f"{method}_s{seed}", log_dir=str(run_dir / "logs"))
        policy, rec = state.run(method, hidden, logger)
        partial = state.bc_resume(method, hidden).with_suffix(f".eval{cfg.eval.episodes}.json")
        cell = {"task": cfg.task, "seed": seed, "method": method, "preset": cfg.preset,
                "eval": run_eval(cfg, policy, seed, cfg.eval.episodes, partial)}
        cell |= {k: rec.pop(k) for k in ("dynamics", "label_counts", "label_summary", "audit", "geometry", "novelty",
                                         "label_seconds", "isotropic") if k in rec}
        cell["bc"] = rec | {"selection": selection}
        cell["seconds"] = time.perf_counter() - t0
        cell["config"] = current  # what these numbers were measured under, checked when a run resumes
        cell["code"] = code
        atomic_write_json(path, cell)
        atomic_write_json(beside, dataclasses.asdict(cfg) | {"run_dir": "", "progress": None})
        cells.append(cell)
        print(cell_line(cell), flush=True)
        for s in [s for s in seeds if s != seed and s not in cfg.select_seeds]:
            del seeds[s]  # one seed's labels and models in memory at a time
    return cells


if __name__ == "__main__":
    main()
