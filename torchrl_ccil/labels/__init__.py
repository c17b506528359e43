"""Corrective labels: batched solvers, rejection, and the paper's error bounds."""

from .bounds import BoundConstants, backtrack_bound, disturbed_action_bound
from .generate import TECHNIQUES, LabelConfig, LabelCounts, corrective_labels
from .solvers import SOLVERS, SolverResult, solve, solve_fixed_point, solve_newton, solve_one_step

__all__ = [
    "SOLVERS",
    "TECHNIQUES",
    "BoundConstants",
    "LabelConfig",
    "LabelCounts",
    "SolverResult",
    "backtrack_bound",
    "corrective_labels",
    "disturbed_action_bound",
    "solve",
    "solve_fixed_point",
    "solve_newton",
    "solve_one_step",
]
