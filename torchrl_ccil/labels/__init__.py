"""Corrective labels: batched solvers, rejection, and the paper's error bounds."""

from .bounds import BoundConstants, backtrack_bound, disturbed_action_bound
from .controls import CONTROLS, ControlPrecisionWarning, control_labels, isotropic_states, observation_scale
from .diagnosis import Diagnosis, Signal, diagnose, label_geometry
from .generate import (
    TECHNIQUES,
    LabelConfig,
    LabelCounts,
    LabelSummary,
    as_action_bounds,
    as_state_bounds,
    corrective_labels,
    label_tensordict,
    label_tensors,
)
from .layout import CCIL_KEY, CCIL_MASK_KEY, CORRECTIVE_KEY, FATES, LABEL_FIELDS, NUM_FATES, LabelField
from .novelty import LabelNovelty, label_novelty
from .offline import chunk_seed, row_ranges
from .options import AugmentConfig
from .solvers import SOLVERS, SolverResult, solve, solve_fixed_point, solve_newton, solve_one_step

__all__ = [
    "Diagnosis",
    "Signal",
    "diagnose",
    "label_geometry",
    "AugmentConfig",
    "chunk_seed",
    "row_ranges",
    "CCIL_KEY",
    "CONTROLS",
    "CCIL_MASK_KEY",
    "CORRECTIVE_KEY",
    "FATES",
    "LABEL_FIELDS",
    "NUM_FATES",
    "SOLVERS",
    "TECHNIQUES",
    "BoundConstants",
    "ControlPrecisionWarning",
    "LabelConfig",
    "LabelCounts",
    "LabelSummary",
    "LabelField",
    "LabelNovelty",
    "SolverResult",
    "as_action_bounds",
    "as_state_bounds",
    "backtrack_bound",
    "control_labels",
    "corrective_labels",
    "disturbed_action_bound",
    "isotropic_states",
    "label_novelty",
    "observation_scale",
    "label_tensordict",
    "label_tensors",
    "solve",
    "solve_fixed_point",
    "solve_newton",
    "solve_one_step",
]
