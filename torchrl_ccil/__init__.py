"""torchrl_ccil: CCIL corrective labels for behaviour cloning, as TorchRL primitives.

>>> from torchrl_ccil import CCILAugment
>>> aug = CCILAugment("backtrack", solver="one_step", epsilon=0.5)
"""

from .augment import CCIL_MASK_KEY, CORRECTIVE_KEY, CCILAugment
from .dynamics import DynamicsConfig, DynamicsModel, DynamicsReport, ResidualMLP, fit_dynamics, measure_dynamics
from .labels import LabelConfig, LabelCounts

__version__ = "0.1.0"

__all__ = [
    "CCIL_MASK_KEY",
    "CORRECTIVE_KEY",
    "CCILAugment",
    "DynamicsConfig",
    "DynamicsModel",
    "DynamicsReport",
    "LabelConfig",
    "LabelCounts",
    "ResidualMLP",
    "fit_dynamics",
    "measure_dynamics",
]
