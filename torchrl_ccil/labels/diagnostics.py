"""What ``CCILAugment`` warns about, one sentence each, with the explanation in ``docs/diagnostics.md``.

Each warning has its own class (filter it by class) and its own section of the diagnostics page, where the
reasons, the measurements behind each threshold and what to do are written out.
"""

from __future__ import annotations

import warnings

from .generate import LabelSummary

__all__ = [
    "BEYOND_DATA_WARNING",
    "DOCS",
    "MODEL_SKILL_WARNING",
    "SOLVER_SHARE_WARNING",
    "ColumnsLayoutWarning",
    "ConstantObservationWarning",
    "ExtrapolatedActionWarning",
    "ForeignTransformWarning",
    "ModelSkillWarning",
    "SlackCollapseWarning",
    "SolverErrorWarning",
    "warn_beyond_data",
    "warn_columns_layout",
    "warn_foreign_transforms",
    "warn_model",
    "warn_solver_error",
]

DOCS = "docs/diagnostics.md"  # where each warning's explanation lives

# fit warns when the model's validation error is more than this share of the "nothing changes" predictor's
# (measured on the results table's seed-40 models: 0.004 - 0.34 on every task but racing, 1.00 there)
MODEL_SKILL_WARNING = 0.5
# generate/write_labels warn when this much of the one-step labels' mean offset is the solve's own error
SOLVER_SHARE_WARNING = 0.5
# generate/write_labels warn when this share of the accepted labels has an action outside the demonstrations' range
BEYOND_DATA_WARNING = 0.05


class ModelSkillWarning(UserWarning):
    """The dynamics model predicts the next state hardly better than "nothing changes" (``aug.report.skill``)."""


class SlackCollapseWarning(UserWarning):
    """A ``slack`` fit weighed most rows near 0 (``aug.report.slack_weight``): it learned from almost none."""


class ConstantObservationWarning(UserWarning):
    """Some observation dims never change in the demonstrations (``aug.report.constant_observation_dims``)."""


class ExtrapolatedActionWarning(UserWarning):
    """Many disturbed-action labels carry actions outside the demonstrations' range (``label_summary.beyond_data``)."""


class SolverErrorWarning(UserWarning):
    """Most of the one-step labels' offset is the solver's own error (:class:`~torchrl_ccil.labels.LabelSummary`)."""


class ColumnsLayoutWarning(UserWarning):
    """The buffer's sampler or storage cannot take a ``[B, 1 + label_ratio]`` batch (use ``layout="beside"``)."""


class ForeignTransformWarning(UserWarning):
    """The buffer's own transforms change what CCIL reads (put the augmenter first)."""


def warn_columns_layout(what: str | None, stacklevel: int = 3) -> None:
    """At fit: a buffer whose sampler or storage cannot take a ``[B, 1 + label_ratio]`` batch (``what``)."""
    if what is not None:
        warnings.warn(
            f"this buffer has {what}, whose sampling metadata TorchRL writes after the transform, so sampling it "
            f"in the [B, 1 + label_ratio] layout fails: use CCILAugment(..., layout='beside') "
            f"({DOCS}#columns-layout).", ColumnsLayoutWarning, stacklevel=stacklevel)


def warn_foreign_transforms(changed: str | None, stacklevel: int = 3) -> None:
    """At fit: the buffer's own transforms that change what CCIL reads (``changed``, a phrase)."""
    if changed is not None:
        warnings.warn(
            f"this buffer's transforms {changed} change what CCIL reads: put the augmenter first, "
            f"rb.insert_transform(0, aug) ({DOCS}#buffer-transforms).", ForeignTransformWarning,
            stacklevel=stacklevel)


def warn_model(report, stacklevel: int = 3) -> None:
    """After a fit: a model that has learned little of the dynamics, and dims the demonstrations never vary."""
    skill = report.skill if report is not None else None
    if skill is not None and skill < 1.0 - MODEL_SKILL_WARNING:
        by_dim = [(x, d) for d, x in enumerate(report.skill_by_dim) if x is not None]
        poor = sorted(d for x, d in by_dim if x < 1.0 - MODEL_SKILL_WARNING)
        dims = (f", and predicts the motion of {len(by_dim) - len(poor)} of the {len(by_dim)} moving dims"
                if by_dim else "")
        warnings.warn(
            f"the dynamics model's validation error (mean {report.val_error['mean']:.4g}) is {1.0 - skill:.0%} of "
            f"predicting that nothing changes (mean ‖s' − s‖ {report.no_change_error['mean']:.4g}){dims}: its labels "
            f"are the demonstrations shifted by its own error ({DOCS}#model-skill).",
            ModelSkillWarning, stacklevel=stacklevel,
        )
    weight = getattr(report, "slack_weight", None) or {}
    if weight and weight["p50"] < 0.5:
        sw = getattr(getattr(report.regularizer, "config", None), "slack_weight", None)
        warnings.warn(
            f"the slack fit weighs most rows below 1/2: median learned weight {weight['p50']:.2g} (p95 "
            f"{weight['p95']:.2g}; {weight['below_half']:.0%} of the rows below 1/2). Down-weighting a row costs "
            f"slack_weight{f' = {sw:g}' if sw is not None else ''} per unit and fitting it ‖(f − y)²‖ (normalized "
            f"units), so where most rows' error is above slack_weight the fit gives them up, and a row weighed near 0 "
            f"teaches the model nothing. Raise slack_weight above the rows' error norm, or choose another lipschitz "
            f"option; with slack_threshold set, no label of those rows passes ({DOCS}#slack-collapse).",
            SlackCollapseWarning, stacklevel=stacklevel,
        )
    dims = report.constant_observation_dims if report is not None else []
    if dims:
        shown = ", ".join(map(str, dims[:20])) + (", ..." if len(dims) > 20 else "")
        warnings.warn(
            f"{len(dims)} observation dims never change in these demonstrations ({shown}): no label varies them, "
            f"and a disturbance there is outside everything a policy learns from them "
            f"({DOCS}#constant-observation-dims).",
            ConstantObservationWarning, stacklevel=stacklevel,
        )


def warn_beyond_data(summary: LabelSummary, action_range, clipping: bool, stacklevel: int = 3) -> None:
    """After a labelling pass: many labels' actions outside the demonstrations' range (``clipping``: the labels'
    actions are already clipped into the env's box)."""
    share = summary.beyond_data_share
    if summary.labels and share >= BEYOND_DATA_WARNING:
        low, high = action_range
        fix = ("a smaller delta keeps them inside the data's range" if clipping
               else "action_bounds=env.action_spec clips them into the env's box")
        warnings.warn(
            f"{share:.0%} of the accepted labels ({summary.beyond_data} of {summary.labels}) have an action "
            f"outside the demonstrations' range (per dim {[round(x, 4) for x in low][:6]} .. "
            f"{[round(x, 4) for x in high][:6]}), which the model extrapolates and an env clips; {fix} "
            f"({DOCS}#extrapolated-actions).",
            ExtrapolatedActionWarning, stacklevel=stacklevel,
        )


def warn_solver_error(summary: LabelSummary, solver: str, stacklevel: int = 3) -> None:
    """After a labelling pass: one-step labels that are mostly the solver's own error."""
    share = summary.solver_share
    if solver == "one_step" and share >= SOLVER_SHARE_WARNING:
        warnings.warn(
            f"the one-step solve missed its own target by {share:.0%} of the labels' mean offset (mean residual "
            f"{summary.residual_mean:.3g} against mean ‖s_G − s_t‖ {summary.distance_mean:.3g}, {summary.labels} "
            f"labels): solver='fixed_point' solves exactly ({DOCS}#solver-error).",
            SolverErrorWarning, stacklevel=stacklevel,
        )
