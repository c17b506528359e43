"""A fitted model's architecture and report as plain state (tensors, numbers, strings, lists), and back.

What ``CCILAugment.state_dict()`` carries besides the model's tensors, so that an unfitted augmenter in another
process rebuilds the fitted one with no pickle: ``torch.load(..., weights_only=True)`` reads all of it.
"""

from __future__ import annotations

import torch

from .ensemble import EnsembleResidualMLP
from .lipschitz import LearnedSlack, LipschitzConfig, make_regularizer
from .model import ACTIVATIONS, DynamicsModel, ResidualMLP
from .report import DynamicsReport

__all__ = ["build_model", "model_spec", "report_from_state", "report_state"]


def model_spec(dynamics) -> dict | None:
    """The architecture of one of torchrl_ccil's own models (``None`` for a user's module)."""
    if not isinstance(dynamics, DynamicsModel):
        return None
    net = dynamics.residual_net
    activation = next((k for k, v in ACTIVATIONS.items() if v is net.activation_class), None)
    return {"obs_dim": net.obs_dim, "action_dim": net.action_dim, "hidden_sizes": list(net.hidden_sizes),
            "activation": activation, "ensemble": getattr(net, "size", 1)}


def build_model(spec: dict, keys) -> DynamicsModel:
    """An untrained model of the architecture ``spec`` (:func:`model_spec`), reading and writing ``keys``."""
    arch = dict(hidden_sizes=spec["hidden_sizes"], activation=spec["activation"] or "relu")
    k = spec.get("ensemble", 1)
    net = (EnsembleResidualMLP(spec["obs_dim"], spec["action_dim"], size=k, **arch) if k > 1
           else ResidualMLP(spec["obs_dim"], spec["action_dim"], **arch))
    return DynamicsModel(net, keys=keys)


def report_state(report: DynamicsReport) -> dict:
    """The report, and the learned slack model labelling reads (the only regularizer with such state)."""
    state = {"report": report.to_dict()}
    reg = report.regularizer
    if isinstance(reg, LearnedSlack):
        cfg = reg.config
        state["regularizer"] = {
            "config": {**cfg.lipschitz_params(), "kind": cfg.kind, "slack_hidden": list(cfg.slack_hidden)},
            "in_features": reg.slack_net[0].in_features,
            "tensors": {k: v.detach().cpu() for k, v in reg.state_dict().items()},
        }
    return state


def report_from_state(state: dict, device: str | torch.device) -> DynamicsReport:
    """:func:`report_state`'s inverse, the slack model on ``device``."""
    regularizer = None
    if "regularizer" in state:
        r = state["regularizer"]
        regularizer = make_regularizer(LipschitzConfig(**r["config"]), r["in_features"])
        regularizer.load_state_dict(r["tensors"])
        regularizer.to(device)
    return DynamicsReport(**state["report"], regularizer=regularizer)
