"""Compatibility: evaluation lives in :mod:`torchrl_ccil.suite.evaluation`."""

from .suite.evaluation import EvalResult, evaluate, expert_evaluation, expert_mean_return, normalized_score

__all__ = ["EvalResult", "evaluate", "expert_evaluation", "expert_mean_return", "normalized_score"]
