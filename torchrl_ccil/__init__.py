"""torchrl_ccil: CCIL corrective labels for behaviour cloning, as TorchRL primitives.

>>> from torchrl_ccil import CCILAugment
>>> aug = CCILAugment("backtrack", solver="one_step", epsilon=0.5)
"""

from .augment import CCIL_LABELS_KEY, CCILAugment
from .data import TransitionKeys
from .dynamics import (
    DynamicsConfig,
    DynamicsModel,
    DynamicsReport,
    EarlyStoppingWarning,
    LargeStepWarning,
    ResidualMLP,
    fit_dynamics,
    measure_dynamics,
    select_dynamics,
)
from .labels import CCIL_MASK_KEY, CORRECTIVE_KEY, AugmentConfig, LabelConfig, LabelCounts, LabelSummary
from .labels.diagnostics import (
    ColumnsLayoutWarning,
    ConstantObservationWarning,
    ExtrapolatedActionWarning,
    ForeignTransformWarning,
    ModelSkillWarning,
    SlackCollapseWarning,
    SolverErrorWarning,
)

__version__ = "0.2.0"

__all__ = [
    "ColumnsLayoutWarning",
    "ForeignTransformWarning",
    "AugmentConfig",
    "CCIL_LABELS_KEY",
    "CCIL_MASK_KEY",
    "CORRECTIVE_KEY",
    "CCILAugment",
    "ConstantObservationWarning",
    "ExtrapolatedActionWarning",
    "ModelSkillWarning",
    "DynamicsConfig",
    "DynamicsModel",
    "DynamicsReport",
    "EarlyStoppingWarning",
    "LargeStepWarning",
    "LabelConfig",
    "LabelCounts",
    "LabelSummary",
    "ResidualMLP",
    "SlackCollapseWarning",
    "SolverErrorWarning",
    "TransitionKeys",
    "fit_dynamics",
    "measure_dynamics",
    "select_dynamics",
]
