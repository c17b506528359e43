"""The pieces ``recipes/bc_ccil.py`` is made of: BC vs NoiseBC vs CCIL, with controls, on any task of the suite.

The recipe reads top to bottom (config → demonstrations → models and labels → policies → evaluation → cells);
what it calls lives here, importable by the scripts that make and read the results table
(``recipes/table/``, ``recipes/analysis/``):

- :mod:`.config`: the settings (``Config``, ``BCConfig``, ``EvalConfig``), task files, presets, flag checks;
- :mod:`.policy`: the BC policy (standardization, ``MLP``, tanh head into the action box);
- :mod:`.bc`: ``BCLoss`` training (resumable bit for bit) and evaluation at each disturbance level;
- :mod:`.seed`: one seed's held-out split, models, labels and each method's training rows;
- :mod:`.cells`: what a cell was measured under, fingerprints (schema-versioned) and the one-configuration check;
- :mod:`.runtime`: threads and denormals.
"""

from .bc import BlockSampler, bc_rows, reference_eval, rows_buffer, run_eval, train_bc
from .cells import (
    FINGERPRINT_SCHEMA,
    RUN_ONLY,
    ConfigChanged,
    check_row,
    check_same_config,
    check_same_demos,
    comparable_settings,
    fingerprint,
    measured_config,
)
from .config import (
    CONFIG_DIR,
    LABEL_KIND,
    METHODS,
    PRESETS,
    BCConfig,
    Config,
    EvalConfig,
    check_flags,
    parse_config,
    parse_width,
    quick_dynamics_epochs,
    selected_options,
)
from .help import compact_help, parse_cli
from .parallel import run_parallel, without_flags
from .policy import SquashToBox, Standardize, action_box, make_policy
from .runtime import choose_threads, estimate_minutes, make_logger
from .seed import Seed, demos_digest, expert_transitions, select_width

__all__ = [
    "CONFIG_DIR",
    "FINGERPRINT_SCHEMA",
    "LABEL_KIND",
    "METHODS",
    "PRESETS",
    "RUN_ONLY",
    "BCConfig",
    "BlockSampler",
    "Config",
    "ConfigChanged",
    "EvalConfig",
    "Seed",
    "SquashToBox",
    "Standardize",
    "action_box",
    "bc_rows",
    "reference_eval",
    "run_parallel",
    "without_flags",
    "check_flags",
    "check_row",
    "check_same_config",
    "check_same_demos",
    "choose_threads",
    "compact_help",
    "comparable_settings",
    "demos_digest",
    "estimate_minutes",
    "expert_transitions",
    "fingerprint",
    "make_logger",
    "make_policy",
    "measured_config",
    "parse_cli",
    "parse_config",
    "parse_width",
    "quick_dynamics_epochs",
    "rows_buffer",
    "run_eval",
    "select_width",
    "selected_options",
    "train_bc",
]
