"""The recipe's settings: one dataclass tree (``Config``), the task files, presets and flag checks.

Resolution order, saved beside the cells: dataclass defaults → the task's registry record → the task's own
``recipes/configs/<task>.json`` (the authors' settings) → ``--config`` (a variant of a row) → the preset → the
command line (``tyro``).

>>> cfg = parse_config(["--task", "pendulum", "--preset", "tiny"])
>>> cfg.bc.max_steps, cfg.labels.technique
(200, 'disturbed_action')
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from ...dynamics import DynamicsConfig
from ...labels import LabelConfig
from ..registry import TASKS, task_spec

__all__ = ["CONFIG_DIR", "LABEL_KIND", "MAX_SEED", "METHODS", "PRESETS", "BCConfig", "Config", "EvalConfig",
           "check_flags", "merge", "parse_config", "parse_width", "quick_dynamics_epochs", "resolved_defaults",
           "selected_options"]

METHODS = ("bc", "noisebc", "noisebc-matched", "ccil", "ccil-states", "ccil-isotropic", "ccil-unreg", "ccil-online",
           "ccil-filtered", "ccil-selected")
REPO = Path(__file__).resolve().parents[3]  # a source checkout: the recipes' task files, the trust selections
CONFIG_DIR = REPO / "recipes" / "configs"
SELECTION_DIR = REPO / "results" / "trust"
# which labels (Seed.labels kind) each method trains on; "online" fits the regularized model only
LABEL_KIND = {"noisebc-matched": "reg", "ccil": "reg", "ccil-states": "reg", "ccil-isotropic": "reg",
              "ccil-unreg": "unreg", "ccil-filtered": "ens", "ccil-selected": "sel", "ccil-online": "online"}
SWEPT = ("lipschitz", "L", "lam", "sigma")  # what the bound's selection chooses (paper_grid)


def selected_options(task: str, selection_file: str = "") -> dict:
    """The dynamics options the bound picked for ``task`` on a development seed (``ccil-selected``)."""
    path = Path(selection_file) if selection_file else SELECTION_DIR / f"{task}_selection.json"
    if not path.exists():
        raise SystemExit(f"ccil-selected needs {path}: run `nice -n 15 python recipes/trust/select_models.py "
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
    constant_dims: Literal["read", "ignore"] = "read"
    """observation dims that never change in the demonstrations: read (the table's protocol) or ignore (the policy
    reads them as their demonstrated value, whatever the sensor says). The policy standardizes by the demos' std
    + 1e-3, so sensor noise n on such a dim reaches the MLP ×1000, along weights the data never trained: on seven of
    the eight MetaWorld rows that noise alone (n = 0.01) takes BC from 100 % to 0 % success (soccer 77 % to 7 %);
    trained with ignore, BC keeps 100 % under the table's full disturbance on six rows, soccer 80 %, coffee-pull
    27 % (``recipes/analysis/constant_dims.py --ignore-constant-dims``; ``ConstantObservationWarning``)"""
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
    dataset: str = ""
    """your own demonstrations instead of a task's: minari:<id>, d4rl:<id> (or another TorchRL load_dataset
    prefix), a D4RL-format .hdf5 file, or a folder written by rb.dumps; evaluated on --env"""
    env: str = ""
    """with --dataset: the Gymnasium env id to evaluate on (Minari: default the env that recorded the data)"""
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
    slack_threshold: float | None = 0.5
    """with a slack model (--dynamics.lipschitz slack): no label from a row whose learned weight fell below this
    (CCILAugment's slack_threshold); None: every row makes labels, as the authors' label script"""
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
    jobs: int = 0
    """cells measured at once, each in its own single-thread process, a seed's model fit first (0: one per core;
    1: one after another in this process, as the campaign's workers run)"""
    logger: Literal["csv", "tensorboard", "wandb", "mlflow"] = "csv"
    """where the trainings' losses go (TorchRL's get_logger, under <run_dir>/logs)"""
    cells_dir: str = ""
    """default: <run_dir>/cells (a run writes into the repository's results/table/<task>/cells only when asked,
    as recipes/table/campaign.py does)"""
    run_dir: str = ""
    """default: runs/bc_ccil/<task>-<preset> (logs, label caches, selection cells)"""
    resume: bool = False
    labels_only: bool = False
    """fit each seed's models and cache its labels (and audits) in run_dir for every method that needs them, then
    stop: no BC, no cell. One process per seed (the development seed's too, passed in --seeds) fits a row's
    models side by side on separate cores; the run that measures the cells then reads them back"""
    progress: bool = True
    """progress: bars on a terminal, a line a minute per long stage elsewhere (--no-progress: only a line per
    finished stage)"""


PRESETS: dict[str, dict] = {
    "paper": {},
    # minutes on 2 cores: BC vs CCIL and the control that tells pairing from smoothing; 20k BC
    # steps (at 10k the pendulum BC was undertrained: 6 % success at n = 0, 94 % at 30k)
    # clip_label_actions: a disturbed label pairs its state with an action the env executes (the pendulum's δ = 1
    # draws 12 % of them beyond its ±3 box, which the model extrapolates); the table's configs predate the option
    "quick": {"seeds": (40,), "methods": ("bc", "ccil", "ccil-states"), "clip_label_actions": True,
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


def merge(cfg, values: dict):
    """Apply a nested dict of overrides to a (nested) dataclass; unknown keys are errors."""
    updates = {}
    for key, value in values.items():
        if key.startswith("_"):
            continue
        if not hasattr(cfg, key):
            raise SystemExit(f"unknown config key {key!r} for {type(cfg).__name__}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            value = merge(current, value)
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        updates[key] = value
    return dataclasses.replace(cfg, **updates)


def resolved_defaults(argv: list[str], config_dir: Path | str | None = None) -> Config:
    """The run's settings before its command-line flags: dataclass defaults → the task's registry record → the
    task's file → ``--config`` → the preset (``--task``, ``--preset`` and ``--config`` read from ``argv``)."""
    config_dir = Path(config_dir) if config_dir is not None else CONFIG_DIR
    task = _flag(argv, "--task", Config.task)
    preset = _flag(argv, "--preset", Config.preset)
    dataset, env = _flag(argv, "--dataset", ""), _flag(argv, "--env", "")
    if preset not in PRESETS:
        raise SystemExit(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    if env and not dataset:
        raise SystemExit("--env names the env a --dataset is evaluated on; a --task brings its own env")
    if dataset:
        if _flag(argv, "--task", ""):
            raise SystemExit("--task and --dataset: give one (a dataset is its own task, evaluated on --env)")
        base, why = _dataset_defaults(dataset, env, preset)
        print("\n".join(f"[--dataset] {line}" for line in why), flush=True)
    else:
        if task not in TASKS:
            raise SystemExit(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")
        task_file = config_dir / f"{task}.json"
        if not task_file.exists():
            raise SystemExit(f"no config for task {task!r} in {config_dir}")
        base = merge(Config(task=task, preset=preset), {"eval": {"noise": task_spec(task).eval_noise}})
        base = merge(base, json.loads(task_file.read_text()))
    variant = _flag(argv, "--config", "")
    if variant:
        if not Path(variant).is_file():
            raise SystemExit(f"--config {variant}: no such file")
        try:
            extra = json.loads(Path(variant).read_text())
        except json.JSONDecodeError as e:
            raise SystemExit(f"--config {variant}: not JSON ({e})") from None
        base = merge(base, {k: v for k, v in extra.items() if k not in ("task", "_comment")})
    return merge(base, PRESETS[preset])


def _dataset_defaults(dataset: str, env: str, preset: str) -> tuple[Config, list[str]]:
    """``--dataset``: register it as a task (checked against ``--env`` before any work) and choose its settings
    from the data (:func:`~torchrl_ccil.suite.dataset_tasks.data_defaults`), with one line of why each."""
    from ...validation import CCILError
    from ..dataset_tasks import data_defaults, dataset_task

    try:
        spec = dataset_task(dataset, env or None)
    except (CCILError, FileNotFoundError, ImportError) as e:  # one line naming the flag, no traceback
        raise SystemExit(f"--dataset {dataset}: {e}") from None
    settings, why = data_defaults(spec.demos())
    base = Config(task=spec.name, preset=preset, dataset=dataset, env=env)
    base = merge(base, {"eval": {"noise": spec.eval_noise}} | settings)
    return base, [f"task {spec.name}: {spec.description}", *why,
                  "the reference score is the data's own mean episode return (no expert to run)"]


def parse_config(argv=None, *, config_dir: Path | str | None = None, description: str = "") -> Config:
    """The run's ``Config`` from ``argv`` (default ``sys.argv[1:]``): :func:`resolved_defaults`, then the command
    line; ``config_dir`` holds the task files (default: this checkout's ``recipes/configs``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    base = resolved_defaults(argv, config_dir)
    task, preset = base.task, base.preset
    epilog = "tasks: " + ", ".join(TASKS)
    cfg = tyro.cli(Config, args=argv, default=base, description=(description + "\n\n" if description else "") + epilog)
    bad = set(cfg.methods) - set(METHODS)
    if bad:
        raise SystemExit(f"unknown method(s) {sorted(bad)}; choose from {METHODS}")
    for name in cfg.bc.hidden_candidates:
        if not all(h.isdigit() and int(h) > 0 for h in name.split("x")):
            raise SystemExit(f"--bc.hidden-candidates: {name!r} is not a width like 64x64 or 256x256x256")
    if cfg.eval.max_steps < 0:
        raise SystemExit(f"--eval.max-steps must be 0 (the task's own length) or positive, got {cfg.eval.max_steps}")
    if cfg.task != task or cfg.preset != preset or cfg.dataset != base.dataset or cfg.env != base.env:
        raise SystemExit("--task, --dataset, --env and --preset must be given once")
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
    if cfg.jobs < 0:
        raise SystemExit(f"--jobs must be 0 (one process per core) or positive, got {cfg.jobs}")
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


def parse_width(name: str) -> tuple[int, ...]:
    """``"64x64"`` → ``(64, 64)``."""
    return tuple(int(h) for h in name.split("x"))
