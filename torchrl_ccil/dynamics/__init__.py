"""Dynamics models: the residual model, Lipschitz regularizers, training and measurement."""

from .ddp import fit_dynamics_ddp
from .denormals import flush_denormals, zero_subnormals
from .ensemble import EnsembleResidualMLP
from .functional import ResidualFunction, as_residual_function, batched_jacobian
from .lipschitz import (
    LIPSCHITZ_OPTIONS,
    JacobianPenalty,
    LearnedSlack,
    LipschitzConfig,
    LipschitzParams,
    LipschitzRegularizer,
    NoRegularizer,
    SampledPenalty,
    SampledSlackPenalty,
    SlackPenalty,
    SlackWeights,
    SpectralClamp,
    SpectralRegularizer,
    make_regularizer,
)
from .model import DynamicsModel, ResidualMLP
from .report import DynamicsReport, measure_dynamics
from .selection import SelectionResult, batchable, bound_objective, fit_candidates, paper_grid, select_dynamics
from .training import DynamicsConfig, EarlyStoppingWarning, LargeStepWarning, bake_parametrizations, fit_dynamics
from .transition_tensors import StorageTransitions, TransitionTensors, load_transitions

__all__ = [
    "LIPSCHITZ_OPTIONS",
    "DynamicsConfig",
    "DynamicsModel",
    "DynamicsReport",
    "EarlyStoppingWarning",
    "LargeStepWarning",
    "EnsembleResidualMLP",
    "JacobianPenalty",
    "LearnedSlack",
    "LipschitzConfig",
    "LipschitzParams",
    "LipschitzRegularizer",
    "NoRegularizer",
    "ResidualFunction",
    "ResidualMLP",
    "SampledPenalty",
    "SampledSlackPenalty",
    "SelectionResult",
    "SlackPenalty",
    "SlackWeights",
    "SpectralClamp",
    "SpectralRegularizer",
    "StorageTransitions",
    "TransitionTensors",
    "as_residual_function",
    "bake_parametrizations",
    "batched_jacobian",
    "bound_objective",
    "fit_dynamics",
    "flush_denormals",
    "zero_subnormals",
    "fit_dynamics_ddp",
    "load_transitions",
    "measure_dynamics",
    "make_regularizer",
    "paper_grid",
    "batchable",
    "fit_candidates",
    "select_dynamics",
]
