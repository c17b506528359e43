"""Will CCIL help here? The signals this project measured to matter, read off a fitted augmenter before any BC.

:func:`diagnose` (``aug.diagnose(rb)``) solves labels over the demonstrations (a bounded share of them) and
judges each signal by a threshold taken from the results table's measurements (``docs/checks.md``,
``results/table/reading.md``):

- **model skill**: validation ε ÷ the data's step ``‖s' − s‖`` (< 0.5 ok; ≥ 0.9 bad: hardly better than
  "nothing changes"). Racing: 1.0–1.3, where CCIL lost to BC; every other row ≤ 0.34.
- **labels accepted**: the share of solved labels that pass their checks (ε, convergence, slack, bounds; < 1 %
  bad: almost no label to train on), with the fate that refuses the most.
- **solver's share of the offset**: residual ÷ offset (≤ 0.5 ok). 0.66–0.88 on the rows where CCIL did not beat BC.
- **label geometry**: median cos(label − source, −step) (≥ 0.95: the trajectory shifted one step back, not a
  state beside it). Informational: the backtrack rows.
- **novelty**: a label's action gap to its nearest demonstration row ÷ the data's own at its revisits (> 1: the
  labels answer differently). The pendulum: 0.45 against 0.0002, where CCIL wins.
- **constant observation dims**: dims the demonstrations never move (0 ok). MetaWorld: noise on them alone
  takes BC from 100 % to 0 % success on seven of eight rows; a policy that reads them as constant keeps 100 % on
  six (the recipe's ``--bc.constant-dims ignore``).
- **actions beyond the data**: the share of labels acting outside the data's range (< 5 % ok). The pendulum's
  δ = 1: 12 %.
- **audit gap** (only with ``ground_truth``): ``‖step(s_G, a) − s_target‖`` ÷ offset in the true simulator
  (≤ 0.5 ok, > 0.8 bad). 82–97 % where CCIL lost, 33 % on the pendulum.

How well these predict the measured CCIL − BC verdicts, row by row, is measured in ``results/diagnose.md`` (where
it exists); a signal here is evidence, not a promise.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from ..data.transitions import num_transitions, read_transitions, storage_of
from .novelty import label_novelty

__all__ = ["Diagnosis", "Signal", "diagnose", "label_geometry"]

VERDICTS = ("ok", "warn", "bad", "info", "n/a")


@dataclass(frozen=True)
class Signal:
    """One measured signal: its value, the rule it is judged by, the verdict and a one-line reading."""

    name: str
    value: float | None
    threshold: str
    verdict: str
    reading: str


@dataclass
class Diagnosis:
    """The report: every :class:`Signal`, the counts behind them, and the figure's data."""

    signals: list[Signal]
    source_rows: int
    labels: int
    details: dict = field(default_factory=dict)

    @property
    def concerns(self) -> list[Signal]:
        """The signals judged ``bad`` (each a measured reason CCIL did not help a row of the table)."""
        return [s for s in self.signals if s.verdict == "bad"]

    @property
    def summary(self) -> str:
        bad, warn = self.concerns, [s for s in self.signals if s.verdict == "warn"]
        if bad:
            names = ", ".join(s.name for s in bad)
            return f"unlikely to help: {names} past {'their' if len(bad) > 1 else 'its'} threshold"
        if warn:
            return f"no measured reason against it; watch {', '.join(s.name for s in warn)}"
        return "no measured reason against it (the table's signals are all within their thresholds)"

    def to_markdown(self) -> str:
        lines = [f"Will CCIL help? {self.summary}.", "",
                 f"{self.labels} labels from {self.source_rows} demonstration rows.", "",
                 "| signal | value | judged by | verdict | reading |", "|---|---|---|---|---|"]
        for s in self.signals:
            value = "–" if s.value is None or (isinstance(s.value, float) and math.isnan(s.value)) else f"{s.value:.3g}"
            lines.append(f"| {s.name} | {value} | {s.threshold} | {s.verdict} | {s.reading} |")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.to_markdown()

    def to_dict(self) -> dict:
        return {"summary": self.summary, "source_rows": self.source_rows, "labels": self.labels,
                "signals": [asdict(s) for s in self.signals],
                "details": {k: v for k, v in self.details.items() if not isinstance(v, torch.Tensor)}}

    def plot(self, path: str | os.PathLike, title: str = "") -> None:
        """Three panels: label offsets against the data's steps, the labels' direction against the backward
        step, and how much of each observation dim's motion the model predicts (constant dims marked)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker

        d = self.details
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
        if "offset" in d and d["offset"].numel():
            both = torch.cat([d["offset"], d["step"]]).double()
            both = both[both > 0]
            lo, hi = float(both.quantile(0.01)), float(both.max())  # the 1 % smallest (a body at rest) cut
            bins = torch.logspace(math.log10(lo), math.log10(max(hi, lo * 10)), 40).numpy()
            share = lambda x: torch.full_like(x, 1.0 / x.numel()).numpy()  # noqa: E731  (each sums to 1)
            ax[0].hist(d["step"].clamp_min(lo).numpy(), bins=bins, alpha=0.6, weights=share(d["step"]),
                       label=f"demonstration step ‖s' − s‖ ({d['step'].numel()} rows)")
            ax[0].hist(d["offset"].clamp_min(lo).numpy(), bins=bins, alpha=0.6, weights=share(d["offset"]),
                       label=f"label offset ‖s_G − s_t‖ ({d['offset'].numel()} labels)")
            ax[0].set_xscale("log")
            ax[0].xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # a narrow range: no overlap
            ax[0].legend(fontsize=8)
        ax[0].set(title="How far the labels are from the data", xlabel="distance (observation units)",
                  ylabel="share per bin")
        if "cosine" in d and d["cosine"].numel():
            ax[1].hist(d["cosine"].numpy(), bins=40, range=(-1, 1), color="tab:purple")
            ax[1].axvline(0.95, color="k", ls="--", lw=1, label="0.95: the trajectory shifted back")
            ax[1].legend(fontsize=8)
        ax[1].set(title="Direction of each label from its source state", xlabel="cos(s_G − s_t, −(s' − s))",
                  ylabel="labels")
        skill = d.get("skill_by_dim") or []
        if skill:
            xs = list(range(len(skill)))
            ax[2].bar(xs, [0.0 if v is None else v for v in skill],
                      color=["lightgray" if v is None else "tab:green" for v in skill])
            for x in [i for i, v in enumerate(skill) if v is None]:
                ax[2].text(x, 0.02, "const", rotation=90, ha="center", va="bottom", fontsize=7)
            ax[2].set_xticks(xs if len(xs) <= 20 else xs[:: math.ceil(len(xs) / 20)])
        ax[2].set(title="Motion the model predicts, per observation dim", xlabel="observation dim",
                  ylabel="1 − error ÷ no-change error", ylim=(-0.1, 1.05))
        fig.suptitle(title or f"Will CCIL help? {self.summary}", fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


@torch.no_grad()
def label_geometry(labels: TensorDictBase, expert: TensorDictBase) -> dict:
    """Where accepted labels lie relative to the expert's own motion (no simulator needed).

    For each label, the displacement ``s_G − s_t`` from its source row's state against that
    row's step ``s_{t+1} − s_t``: ``distance_mean`` and ``step_mean`` (their mean norms),
    ``cos_backward_p50`` (median cosine with ``−(s_{t+1} − s_t)``: 1 means the label is the
    trajectory shifted back, not a state beside it) and ``top3_share_p50`` (median share of
    the displacement's squared norm in its three largest dimensions). Where the labels carry
    ``("ccil", "residual")`` (``‖s_G + f(s_G, a) − s_target‖``, how far the solve itself missed its
    target in the model), also ``residual_mean`` and ``residual_p50``: set beside a ground-truth
    audit's gap and the model's validation error, they tell a solver's error (the one-step
    solve evaluates ``f`` at the wrong state) from the model's.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = torch.zeros(4, 5); nxt = s + torch.tensor([1.0, 0, 0, 0, 0])
        >>> expert = TensorDict(observation=s, next=TensorDict(observation=nxt, batch_size=[4]), batch_size=[4])
        >>> labels = TensorDict(observation=s - torch.tensor([1.0, 0, 0, 0, 0]), batch_size=[4])
        >>> labels["ccil", "source_index"] = torch.arange(4)
        >>> labels["ccil", "residual"] = torch.tensor([0.0, 1.0, 2.0, 3.0])
        >>> g = label_geometry(labels, expert)
        >>> g["cos_backward_p50"], g["top3_share_p50"], g["residual_mean"], g["residual_p50"]
        (1.0, 1.0, 1.5, 1.0)
    """
    if labels.shape[0] == 0:
        return {}
    src = labels.get(("ccil", "source_index"))
    s = expert.get("observation")[src].float()
    disp = labels.get("observation").float() - s
    step = expert.get(("next", "observation"))[src].float() - s
    cos = torch.nn.functional.cosine_similarity(disp, -step, dim=-1)
    sq = disp.pow(2)
    k = min(3, sq.shape[-1])
    share = sq.topk(k, dim=-1).values.sum(-1) / sq.sum(-1).clamp_min(1e-12)
    out = {"distance_mean": disp.norm(dim=-1).mean().item(), "step_mean": step.norm(dim=-1).mean().item(),
           "cos_backward_p50": cos.median().item(), "top3_share_p50": share.median().item()}
    if ("ccil", "residual") in labels.keys(True):
        res = labels.get(("ccil", "residual")).float()
        out |= {"residual_mean": res.mean().item(), "residual_p50": res.median().item()}
    return out


def _judge(value, ok: Callable[[float], bool], bad: Callable[[float], bool]) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return "bad" if bad(value) else "ok" if ok(value) else "warn"


@torch.no_grad()
def diagnose(aug, rb, *, ground_truth: Callable | None = None, max_source_rows: int = 200_000,
             max_labels: int = 20_000, seed: int = 0) -> Diagnosis:
    """The report of a fitted augmenter on the demonstrations ``rb`` it was fitted on (see the module doc).

    Args:
        aug: a fitted :class:`~torchrl_ccil.CCILAugment`.
        rb: its demonstrations (a replay buffer or storage).
        ground_truth: ``step(observation [N, d], action [N, a]) -> next observation`` of the true simulator
            (optionally with ``step.unclipped(observation) -> bool [N]``, the rows it determines): adds the
            audit gap. ``None``: not audited (a state that cannot be set from an observation).
        max_source_rows: labels are solved for the storage's first rows up to about this many (the chunk grid's
            boundary at or past it), so the report's cost stays bounded on large storages.
        max_labels: labels (and demonstration rows) measured for novelty and the audit.
        seed: the labels' seed and the samples'.
    """
    report = aug.report
    total = num_transitions(storage_of(rb))
    step = aug.rows_per_chunk
    end = total if total <= max_source_rows else min(total, math.ceil(max_source_rows / step) * step)
    expert = read_transitions(storage_of(rb), torch.arange(end))
    if end < total:  # the first rows as a buffer of their own: any technique and seeding labels it whole
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(end))
        rb.extend(expert)
    labels = aug.generate(rb, seed=seed, progress=False)
    k = aug.keys
    if not k.is_default:  # the measures read TorchRL's default keys (the labels carry the data's own)
        expert = TensorDict({"observation": expert.get(k.observation), "action": expert.get(k.action),
                             ("next", "observation"): expert.get(k.next_observation)}, batch_size=[end])
        labels = TensorDict({"observation": labels.get(k.observation), "action": labels.get(k.action),
                             ("next", "observation"): labels.get(k.next_observation), "ccil": labels.get("ccil")},
                            batch_size=labels.batch_size)
    summary = aug.label_summary
    signals, details = [], {}

    # the model: validation error against the data's own step (the error of predicting that nothing changes)
    val = report.val_error.get("mean") if report.val_error else None
    no_change = report.no_change_error.get("mean") if report.no_change_error else None
    ratio = val / no_change if val is not None and no_change else None
    reading = ("the model predicts the motion" if ratio is not None and ratio < 0.5 else
               "hardly better than 'nothing changes': labels are the data shifted by the model's error"
               if ratio is not None and ratio >= 0.9 else "the model predicts part of the motion")
    weight = getattr(report, "slack_weight", None) or {}
    if weight and weight["p50"] < 0.5:  # why such a model learned little (SlackCollapseWarning)
        reading += f"; the slack fit gave most rows up (median weight {weight['p50']:.2g})"
    signals.append(Signal("model skill", ratio, "validation ε ÷ data step: < 0.5 ok, ≥ 0.9 bad",
                          _judge(ratio, lambda r: r < 0.5, lambda r: r >= 0.9), reading))
    details["skill_by_dim"] = list(report.skill_by_dim or [])
    if weight:
        details["slack_weight"] = dict(weight)

    counts = aug.counts.to_dict()
    kept = counts["accepted"] / counts["generated"] if counts.get("generated") else None
    fates = {k: v for k, v in counts.items() if k not in ("generated", "accepted") and v}
    worst = max(fates, key=fates.get) if fates else None
    signals.append(Signal("labels accepted", kept, "share of the solved labels kept: ≥ 10 % ok, < 1 % bad",
                          _judge(kept, lambda r: r >= 0.1, lambda r: r < 0.01),
                          f"most labels are refused as {worst} ({fates[worst]} of {counts['generated']})"
                          if kept is not None and kept < 0.1 and worst else "labels pass their checks"))
    share = summary.solver_share
    signals.append(Signal("solver's share of the offset", share, "residual ÷ offset: ≤ 0.5 ok, > 0.5 bad",
                          _judge(share, lambda r: r <= 0.5, lambda r: r > 0.5),
                          "the offsets are mostly the one-step solve's own error: try solver='newton'"
                          if share == share and share > 0.5 else "the labels are where they claim to be"))

    geo = label_geometry(labels, expert) if labels.shape[0] else {}
    cos = geo.get("cos_backward_p50")
    signals.append(Signal("label geometry", cos, "median cos with the backward step: ≥ 0.95 along the trajectory",
                          "n/a" if cos is None else "info",
                          "labels are the trajectory shifted one step back" if cos is not None and cos >= 0.95
                          else "labels lie beside the trajectory" if cos is not None else "no label"))
    if labels.shape[0]:
        src = labels.get(("ccil", "source_index"))
        s = expert.get("observation")[src].float()
        details["offset"] = (labels.get("observation").float() - s).norm(dim=-1)
        details["cosine"] = torch.nn.functional.cosine_similarity(
            labels.get("observation").float() - s, s - expert.get(("next", "observation"))[src].float(), dim=-1)
    details["step"] = (expert.get(("next", "observation")).float() - expert.get("observation").float()).norm(dim=-1)

    nov = label_novelty(labels, expert, max_labels=max_labels, seed=seed) if labels.shape[0] else None
    gap = None if nov is None or not nov.revisit_action_gap else nov.action_gap / nov.revisit_action_gap
    signals.append(Signal("novelty", gap, "action gap to the nearest row ÷ the data's own: > 1 answers differently",
                          _judge(gap, lambda r: r > 1.0, lambda r: False) if gap is not None else "n/a",
                          "labels answer differently from the nearest demonstration" if gap is not None and gap > 1
                          else "labels give about the data's own answer where they land" if gap is not None
                          else "no label"))

    const = list(report.constant_observation_dims or [])
    signals.append(Signal("constant observation dims", float(len(const)), "dims the data never moves: 0 ok",
                          "warn" if const else "ok",
                          f"a disturbance on dims {const[:6]}{'…' if len(const) > 6 else ''} is outside all the "
                          f"data and no label varies them: have the policy read them as constant" if const
                          else "every dim moves in the data"))

    beyond = summary.beyond_data_share
    signals.append(Signal("actions beyond the data", beyond, "share of labels: < 5 % ok",
                          _judge(beyond, lambda r: r < 0.05, lambda r: False),
                          "label actions outside the demonstrations' range: the model extrapolates (action_bounds=)"
                          if beyond == beyond and beyond >= 0.05 else "label actions within the data's range"))

    audit = None
    if ground_truth is not None and labels.shape[0]:
        g = torch.Generator().manual_seed(seed)
        pick = torch.randperm(labels.shape[0], generator=g)[:max_labels]
        lab = labels[pick]
        o, a = lab.get("observation"), lab.get("action")
        keep = ground_truth.unclipped(o) if hasattr(ground_truth, "unclipped") else torch.ones(o.shape[0], dtype=bool)
        landed = ground_truth(o[keep], a[keep])
        miss = (landed - lab.get(("next", "observation"))[keep]).norm(dim=-1)
        offset = lab.get(("ccil", "distance")).reshape(-1)[keep]
        audit = float(miss.median() / offset.median()) if offset.numel() and offset.median() > 0 else None
    signals.append(Signal("audit gap", audit, "true-simulator miss ÷ offset: ≤ 0.5 ok, > 0.8 bad",
                          _judge(audit, lambda r: r <= 0.5, lambda r: r > 0.8) if ground_truth is not None else "n/a",
                          "not audited: no true simulator whose state can be set" if ground_truth is None else
                          "the labels miss their target by about their own offset: they promise what the simulator "
                          "does not do" if audit is not None and audit > 0.8 else "labels land near their target"))
    details |= {"geometry": geo, "novelty": None if nov is None else nov.to_dict(), "counts": aug.counts.to_dict()}
    return Diagnosis(signals, end, int(labels.shape[0]), details)
