"""``CCILAugment``: corrective labels on TorchRL replay buffers.

Two ways to use it, both on the same fitted object:

- sample time: ``rb.append_transform(aug)``; every sampled batch ``[B]`` comes back as
  ``[B, 1 + label_ratio]``: column 0 holds the expert rows untouched, the other columns
  fresh corrective labels for them (new action noise each time), flagged by
  ``"is_corrective"`` and masked by ``("ccil", "valid")`` where rejected (``layout="beside"``:
  the batch stays ``[B]``, its labels ``[B, label_ratio]`` under ``"ccil_labels"``);
- offline: ``aug.generate(rb)`` returns every accepted label over the whole storage, and
  ``aug.write_labels(rb, out)`` writes them (optionally with the expert rows) into a
  second buffer, chunk by chunk.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import threading
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import Compose, Transform
from tqdm.auto import tqdm

from .data.transitions import (
    NEXT_STEP_COUNT_KEY,
    STEP_COUNT_KEY,
    TransitionError,
    TransitionKeys,
    check_done_rows,
    iter_storage_chunks,
    num_transitions,
    storage_layout,
    storage_of,
    usable_rows,
    validate_transitions,
)
from .dynamics.ensemble import EnsembleResidualMLP
from .dynamics.functional import as_residual_function, check_dynamics_module
from .dynamics.lipschitz import LearnedSlack, LipschitzConfig, make_regularizer
from .dynamics.model import ACTIVATIONS, DynamicsModel, ResidualMLP
from .dynamics.selection import SelectionResult, select_dynamics
from .dynamics.training import DynamicsConfig, DynamicsReport, fit_dynamics, measure_dynamics
from .labels.assemble import expert_rows, sampled_columns
from .labels.bounds import BoundConstants
from .labels.cache import LabelCache
from .labels.generate import (
    LabelConfig,
    LabelCounts,
    LabelSummary,
    as_action_bounds,
    as_state_bounds,
    label_tensordict,
    label_tensors,
)
from .labels.layout import (
    CCIL_KEY,
    CCIL_MASK_KEY,
    CORRECTIVE_KEY,
    NUM_FATES,
    dtypes_of,
    reject_unrepresentable,
)
from .validation import OptionError, OptionTypeError, check_bool, check_choice, check_float, check_int, check_seed

__all__ = ["CCIL_LABELS_KEY", "CCIL_MASK_KEY", "CORRECTIVE_KEY", "LAYOUTS", "SEEDINGS", "CCILAugment", "chunk_seed"]

LAYOUTS = ("columns", "beside")
SEEDINGS = ("stream", "chunk")
CCIL_LABELS_KEY = "ccil_labels"  # layout="beside": the labels of a sampled batch [B], as [B, label_ratio]


SAMPLE_SUMS = 5  # the transform path's running sums: accepted, Σ distance, Σ residual, clipped, beyond_data

# generate/write_labels warn when this much of the one-step labels' mean offset is the solve's own error
SOLVER_SHARE_WARNING = 0.5


# fit warns when the model's validation error is more than this share of the "nothing changes" predictor's
# (measured on the results table's seed-40 models: 0.004 - 0.34 on every task but racing, 1.00 there)
MODEL_SKILL_WARNING = 0.5


class ModelSkillWarning(UserWarning):
    """The dynamics model predicts the next state hardly better than "nothing changes" (``aug.report.skill``)."""


class ConstantObservationWarning(UserWarning):
    """Some observation dims never change in the demonstrations (``aug.report.constant_observation_dims``)."""


class ExtrapolatedActionWarning(UserWarning):
    """Many disturbed-action labels carry actions outside the demonstrations' range (``label_summary.beyond_data``)."""


# where each warning's explanation lives (one sentence in the warning, the reasons and measurements there)
DOCS = "docs/diagnostics.md"

# generate/write_labels warn when this share of the accepted labels has an action outside the demonstrations' range
BEYOND_DATA_WARNING = 0.05


class SolverErrorWarning(UserWarning):
    """Most of the one-step labels' offset is the solver's own error (:class:`~torchrl_ccil.labels.LabelSummary`)."""


def chunk_seed(seed: int, first_row: int) -> int:
    """The seed of the label chunk starting at storage row ``first_row`` (``seeding="chunk"``).

    SplitMix64 of the pair, so neighbouring chunks get unrelated generator states (torch's
    CPU generator is a Mersenne Twister, whose streams from nearby integer seeds are
    correlated at first); a pure function of its arguments, whoever computes it.
    """
    mask = (1 << 64) - 1
    z = (seed * 0x9E3779B97F4A7C15 + first_row + 1) & mask
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return (z ^ (z >> 31)) & ((1 << 63) - 1)


class CCILAugment(Transform):
    """Corrective-label augmentation for behaviour cloning (CCIL), as a buffer transform.

    Args:
        technique: ``"backtrack"`` (Eq. 1) or ``"disturbed_action"`` (Eq. 2).
        solver: ``"one_step"`` (backward Euler, the paper's default), ``"newton"``
            (exact root of ``x + f(x, a) = s_target``) or ``"fixed_point"`` (the same exact
            root, faster: Anderson-accelerated fixed point, Newton where it fails).
        epsilon: rejection radius on ``‖s_G − s_t‖`` (``None``: keep every solved label).
        num_labels: action perturbations per transition for ``disturbed_action`` in
            :meth:`generate`.
        delta: std δ of the action perturbations.
        dynamics: a fitted dynamics TensorDictModule (reads ``observation``/``action``,
            writes ``("next", "observation")``); ``None`` to train one in :meth:`fit`.
        label_ratio: labels per expert row in each sampled batch (transform path).
        layout: how a sampled batch ``[B]`` carries its labels (transform path).
            ``"columns"``: ``[B, 1 + label_ratio]``, column 0 the expert rows (what
            ``BCLoss`` trains on directly). ``"beside"``: the batch stays ``[B]`` and
            untouched, its labels ``[B, label_ratio]`` under :data:`CCIL_LABELS_KEY`; for
            ``SliceSampler`` (a slice stays a contiguous piece of one trajectory, and TorchRL
            can write the sampler's ``[B, 1]`` metadata) and for ``ndim=2`` storages (``"columns"``
            refuses to sample those: TorchRL's ``[B, 2]`` index would not fit, or fit wrongly).
        tol, max_iter: Newton's tolerance on the residual norm and its step budget.
        compute_residual: report the residual of one-step labels (one more model call).
        bound_lipschitz, bound_percentile: see :class:`~torchrl_ccil.labels.LabelConfig`.
        max_disagreement: with ``ensemble=K`` (K ≥ 2 models, see ``DynamicsConfig``), reject
            labels where the members' spread exceeds this, counted as ``uncertain``: a number
            (normalized units, see ``("ccil", "disagreement")``) or ``"p50"``/``"p90"``/
            ``"p95"``/``"p99"``/``"p100"``: that percentile of the spread at the expert rows
            themselves (``aug.report.disagreement``). ``None``: record, do not filter.
        action_bounds: the env's action box, ``(low, high)`` or a TorchRL ``Bounded`` spec such as
            ``env.action_spec``: disturbed actions ``a_t + Δ`` are clipped into it before the solve, so each
            label pairs its state with an action the env can execute (how many were clipped:
            ``aug.label_summary.clipped``). ``None``: actions as drawn (a large δ then makes labels whose
            action the env would clip; the pendulum config's δ = 1 draws 12 % of them outside ±3).
        state_bounds: the states the env can be in, ``(low, high)`` (``±inf``: an unbounded dim) or a TorchRL
            spec with a box such as ``env.observation_spec["observation"]``: a label whose state lies outside
            is never written, counted as ``infeasible`` (a solve can land where no env state is: measured on
            MetaWorld push, 2.4 % of the config's labels hold a gripper opening outside its ``[-1, 1]``).
            ``None``: no test.
        candidates: with ``dynamics="select"``: model configurations (dicts of model options
            over this augmenter's, e.g. ``torchrl_ccil.dynamics.paper_grid()``); ``fit`` trains
            each and keeps the one with the smallest bound objective for ``technique``
            (App. E.9; :func:`~torchrl_ccil.dynamics.select_dynamics`), report in ``aug.selection``.
        slack_threshold: with a model trained with ``lipschitz="slack"``, labels are not
            made from rows whose learned weight ``sigmoid(λ(s, a))`` fell below ``slack_threshold``:
            the model found the dynamics discontinuous there and stopped fitting them (the paper
            discards those regions). Counted as ``discontinuous``. (``"slack_lipschitz"``, the
            0.1 formulation: its slack over the baseline, ``λ_j / λ̄`` in ``[0, 2]``.) ``None``
            disables it.
        chunk_size: labels solved at once (bounds memory on large storages). Chunks lie on a
            fixed grid over the storage's rows (``chunk_size // num_labels`` rows each for
            ``disturbed_action``), which is also the grain of ``rows=`` ranges.
        seed: seeds model training, :meth:`generate`, and the sample-time noise stream.
        seeding: how :meth:`generate`/:meth:`write_labels` draw ``disturbed_action`` noise.
            ``"stream"``: one generator through the storage, chunk after chunk (what every
            result so far was made with). ``"chunk"``: each chunk from its own generator,
            seeded by ``(seed, index of the chunk's first row)``, so that any partition of the
            storage into ``rows=`` ranges (one worker each, see ``torchrl_ccil.distributed``)
            gives the labels of the whole-storage call bit for bit. Backtrack labels draw no
            noise: both give the same labels. The sampling transform always uses the stream.
        device: where the model runs (``"cpu"``, ``"cuda"``); data moves there per chunk.
        progress: tqdm bars for training and generation.
        logger: a TorchRL logger for dynamics training.
        cache_labels: backtrack only: solve every row once at ``fit`` and serve sampled
            batches from the cache (see :meth:`build_label_cache`).
        observation_key, action_key, next_observation_key, done_key: where the data keeps
            them (TorchRL's names by default; nested keys such as ``("robot", "state")``
            work). Labels are written under the same keys; see also :meth:`set_keys`.
        exclude_key: a bool key marking rows that train BC but are neither dynamics
            targets nor label sources (default: none), e.g. ``"is_init"`` where each
            episode's first step starts from a reset state the dynamics cannot produce.
            Their candidate labels are counted as ``unusable``; the rows themselves stay.
        **model_and_training_options: any field of
            :class:`~torchrl_ccil.dynamics.DynamicsConfig` (``hidden_sizes``,
            ``lipschitz``, ``L``, ``lam``, ``sigma``, ``epochs``, ``batch_size``, ...).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer, LazyTensorStorage
        >>> s = torch.randn(512, 3); a = torch.randn(512, 1)
        >>> demos = TensorDict(observation=s, action=a, batch_size=[512],
        ...                    next=TensorDict(observation=s + 0.05 * a, batch_size=[512]))
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(512), batch_size=64)
        >>> _ = rb.extend(demos)
        >>> aug = CCILAugment("disturbed_action", epsilon=1.0, num_labels=4, delta=0.1,
        ...                   hidden_sizes=(32, 32), epochs=5, progress=False).fit(rb)
        >>> labels = aug.generate(rb)
        >>> aug.counts.generated
        2048
        >>> _ = rb.append_transform(aug)
        >>> rb.sample().shape
        torch.Size([64, 2])
    """

    def __init__(
        self,
        technique: str = "backtrack",
        solver: str = "one_step",
        epsilon: float | None = None,
        num_labels: int = 20,
        delta: float = 1e-4,
        dynamics: torch.nn.Module | None = None,
        *,
        label_ratio: int = 1,
        layout: str = "columns",
        max_disagreement: float | str | None = None,
        action_bounds=None,
        state_bounds=None,
        candidates: list | None = None,
        tol: float = 1e-5,
        max_iter: int = 50,
        compute_residual: bool = True,
        bound_lipschitz: str = "report",
        bound_percentile: int = 95,
        slack_threshold: float | None = 0.5,
        chunk_size: int = 65536,
        seed: int = 0,
        seeding: str = "stream",
        device: str | torch.device = "cpu",
        progress: bool = True,
        logger=None,
        cache_labels: bool = False,
        observation_key: str | tuple[str, ...] = "observation",
        action_key: str | tuple[str, ...] = "action",
        next_observation_key: str | tuple[str, ...] = ("next", "observation"),
        done_key: str | tuple[str, ...] = ("next", "done"),
        exclude_key: str | tuple[str, ...] | None = None,
        **model_and_training_options,
    ) -> None:
        # what a remote worker needs to rebuild this augmenter before loading its state dict
        # (torchrl_ccil.distributed ships these and state_dict(), never a pickle of the object)
        self._options = dict(
            technique=technique, solver=solver, epsilon=epsilon, num_labels=num_labels, delta=delta,
            label_ratio=label_ratio, layout=layout, max_disagreement=max_disagreement,
            action_bounds=as_action_bounds(action_bounds), tol=tol, max_iter=max_iter,
            # only when set: options() of augmenters without it stay as they were (worker specs, saved tuning cells)
            **({"state_bounds": as_state_bounds(state_bounds)} if state_bounds is not None else {}),
            compute_residual=compute_residual, bound_lipschitz=bound_lipschitz, bound_percentile=bound_percentile,
            slack_threshold=slack_threshold, chunk_size=chunk_size, seed=seed, seeding=seeding, device=str(device),
            progress=progress, cache_labels=cache_labels, observation_key=observation_key, action_key=action_key,
            next_observation_key=next_observation_key, done_key=done_key, **model_and_training_options,
        )
        keys = TransitionKeys(observation_key, action_key, next_observation_key, done_key, exclude_key)
        super().__init__(in_keys=[keys.observation, keys.action], out_keys=[keys.observation, keys.action])
        self.keys = keys
        self.label_config = LabelConfig(
            technique=technique,
            solver=solver,
            epsilon=epsilon,
            num_labels=num_labels,
            delta=delta,
            tol=tol,
            max_iter=max_iter,
            compute_residual=compute_residual,
            bound_lipschitz=bound_lipschitz,
            bound_percentile=bound_percentile,
        )
        self.action_bounds = as_action_bounds(action_bounds)
        self.state_bounds = as_state_bounds(state_bounds)
        label_ratio = check_int("label_ratio", label_ratio, minimum=1)
        self.layout = check_choice("layout", layout, LAYOUTS)
        self._columns_blocked: str | None = None  # set by fit: the buffer whose metadata [B, 1 + k] cannot carry
        self._foreign_space: str | None = None  # set by fit: the buffer's own transforms that change what CCIL reads
        if isinstance(max_disagreement, str):
            check_choice("max_disagreement", max_disagreement, ("p50", "p90", "p95", "p99", "p100"))
        else:
            max_disagreement = check_float("max_disagreement", max_disagreement, minimum=0.0, strict_minimum=True,
                                           allow_none=True)
        self.max_disagreement = max_disagreement
        chunk_size = check_int("chunk_size", chunk_size, minimum=1)
        seed = check_seed("seed", seed)
        self.seeding = check_choice("seeding", seeding, SEEDINGS)
        check_bool("progress", progress)
        check_bool("cache_labels", cache_labels)
        slack_threshold = check_float("slack_threshold", slack_threshold, allow_none=True)
        if dynamics == "select":
            if not candidates:
                raise OptionError("dynamics='select' needs candidates=[...] (dicts of model options, e.g. "
                                  "torchrl_ccil.dynamics.paper_grid()).")
            self._candidates, dynamics = list(candidates), None
        elif candidates is not None:
            raise OptionError("candidates=... is for dynamics='select'.")
        else:
            self._candidates = None
        if dynamics is not None and not isinstance(dynamics, torch.nn.Module):
            raise OptionTypeError(
                f"dynamics must be a TensorDictModule (observation, action -> ('next', 'observation')), None "
                f"to train one in fit(), or 'select' (with candidates=...), got {type(dynamics).__name__}."
            )
        if not isinstance(device, (str, torch.device)):
            raise OptionTypeError(
                f"device must be a string such as 'cpu' or 'cuda', or a torch.device, got {device!r}."
            )
        if technique == "backtrack" and label_ratio != 1:
            raise OptionError(
                "backtrack labels are deterministic (one per expert row): use label_ratio=1, or "
                "technique='disturbed_action' for several labels per row."
            )
        if chunk_size < 1:
            raise OptionError(f"chunk_size must be >= 1, got {chunk_size}.")
        if cache_labels and technique != "backtrack":
            raise OptionError(
                "cache_labels=True needs technique='backtrack' (its labels are a function of the row); "
                "disturbed-action labels draw fresh noise at every sample."
            )
        valid = DynamicsConfig.option_names() - {"device", "seed", "progress", "chunk_size"}
        unknown = set(model_and_training_options) - valid
        if unknown:
            raise OptionTypeError(
                f"CCILAugment got unknown option(s) {sorted(unknown)}; model and training options are "
                f"{sorted(valid)}."
            )
        self.dynamics_config = DynamicsConfig(
            device=str(device), seed=seed, progress=progress, **model_and_training_options
        )
        if slack_threshold is not None and not 0 <= slack_threshold <= 2:
            raise OptionError(f"slack_threshold must be in [0, 2] (a slack model's weight lies in (0, 1); the "
                              f"0.1 formulation's λ_j / λ̄ in [0, 2]), got {slack_threshold}.")
        self.slack_threshold = slack_threshold
        self.label_ratio = int(label_ratio)
        self.chunk_size = int(chunk_size)
        self.seed = int(seed)
        self.device = torch.device(device)
        self.progress = progress
        self.logger = logger
        if isinstance(dynamics, (ResidualMLP, EnsembleResidualMLP)):  # a bare residual net: as_residual_function
            dynamics = DynamicsModel(dynamics, keys=keys)  # takes it; the module form reads and writes the keys
        self.dynamics = dynamics.to(self.device) if dynamics is not None else None
        self.selection: SelectionResult | None = None  # dynamics="select": every candidate's numbers
        self.report: DynamicsReport | None = None
        self.counts = LabelCounts()
        self.label_summary = LabelSummary()
        self.cache_labels = bool(cache_labels)
        self._cache: LabelCache | None = None
        self._count_lock = threading.Lock()
        self.reset_sample_counts()
        self._generator = torch.Generator(device=self.device).manual_seed(self.seed)

    @property
    def sample_counts(self) -> LabelCounts:
        """Counts over every batch labelled by the transform path since the last reset.

        Accumulated on the model's device; reading them is the only host sync they cost.
        """
        with self._count_lock:  # a prefetch thread may be adding a batch's counts right now
            generated, tally = self._sample_generated, self._sample_tally
        return LabelCounts.from_tally(generated, tally)

    @property
    def sample_summary(self) -> LabelSummary:
        """:attr:`label_summary` over every label the transform path accepted since the last reset
        (``sample_summary.solver_share``: how much of the sampled labels' offset is the solver's error)."""
        with self._count_lock:
            sums = self._sample_sums
        n, dist, res, clipped, beyond = sums.tolist()
        return LabelSummary(int(n), dist, res, int(clipped), int(beyond))

    def reset_sample_counts(self) -> None:
        """Zero :attr:`sample_counts` and :attr:`sample_summary`."""
        with self._count_lock:
            self._reset_sample_counts()

    def _reset_sample_counts(self) -> None:
        self._sample_generated = 0
        self._sample_tally = torch.zeros(NUM_FATES, dtype=torch.int64, device=self.device)
        self._sample_sums = torch.zeros(SAMPLE_SUMS, dtype=torch.float64, device=self.device)

    def set_keys(self, **keys) -> "CCILAugment":
        """Rename the data keys, as ``BCLoss.set_keys``: ``observation``, ``action``,
        ``next_observation``, ``done``, ``exclude`` (e.g. ``aug.set_keys(observation="state")``)."""
        unknown = set(keys) - {"observation", "action", "next_observation", "done", "exclude"}
        if unknown:
            raise OptionTypeError(f"set_keys got unknown key name(s) {sorted(unknown)}; use observation, action, "
                                  f"next_observation, done, exclude.")
        self.keys = self.keys.replace(**keys)
        self.in_keys = [self.keys.observation, self.keys.action]
        self.out_keys = list(self.in_keys)
        if isinstance(self.dynamics, DynamicsModel):  # our own model: it reads and writes the new keys too
            self.dynamics = DynamicsModel(self.dynamics.residual_net, keys=self.keys)
        return self

    def options(self) -> dict:
        """This augmenter's constructor arguments, as now set (keys, chunk size, seeding, filters).

        ``CCILAugment(**aug.options())`` followed by ``load_state_dict(aug.state_dict())``
        rebuilds the fitted augmenter in another process, with no pickle of the object: what
        ``torchrl_ccil.distributed`` ships to its workers. A user-given dynamics module is not
        among them (the state dict rebuilds only torchrl_ccil's own models).

        Example:
            >>> aug = CCILAugment("disturbed_action", epsilon=0.5, seeding="chunk", progress=False)
            >>> twin = CCILAugment(**aug.options())
            >>> twin.options() == aug.options()
            True
        """
        k = self.keys
        return {**self._options, "observation_key": k.observation, "action_key": k.action,
                "next_observation_key": k.next_observation, "done_key": k.done, "chunk_size": self.chunk_size,
                "seeding": self.seeding, "progress": self.progress, "device": str(self.device),
                "slack_threshold": self.slack_threshold, "max_disagreement": self.max_disagreement,
                **({"exclude_key": k.exclude} if k.exclude is not None else {})}  # unset: the options as before

    # ------------------------------------------------------------------ fitting
    def fit(self, rb) -> "CCILAugment":
        """Train the dynamics model on ``rb``'s expert transitions (or, if a model was
        passed in, measure its ε and local Lipschitz constants on them) and return ``self``."""
        self._check_layout(rb)
        self._check_buffer_transforms(rb)
        if self.dynamics is None and self._candidates is not None:
            self.selection = select_dynamics(rb, self._candidates, technique=self.label_config.technique,
                                             base=self.dynamics_config, keys=self.keys, progress=self.progress)
            self.dynamics, self.report = self.selection.model, self.selection.report
            if self.cache_labels:
                self.build_label_cache(rb)
        elif self.dynamics is None:
            self.dynamics, self.report = fit_dynamics(rb, self.dynamics_config, logger=self.logger, keys=self.keys)
            if self.cache_labels:
                self.build_label_cache(rb)
        else:
            self.calibrate(rb)
        skill = self.report.skill if self.report is not None else None
        if skill is not None and skill < 1.0 - MODEL_SKILL_WARNING:
            r = self.report
            by_dim = [(x, d) for d, x in enumerate(r.skill_by_dim) if x is not None]
            poor = sorted(d for x, d in by_dim if x < 1.0 - MODEL_SKILL_WARNING)
            dims = (f", and predicts the motion of {len(by_dim) - len(poor)} of the {len(by_dim)} moving dims"
                    if by_dim else "")
            warnings.warn(
                f"the dynamics model's validation error (mean {r.val_error['mean']:.4g}) is {1.0 - skill:.0%} of "
                f"predicting that nothing changes (mean ‖s' − s‖ {r.no_change_error['mean']:.4g}){dims}: its labels "
                f"are the demonstrations shifted by its own error ({DOCS}#model-skill).",
                ModelSkillWarning,
                stacklevel=2,
            )
        dims = self.report.constant_observation_dims if self.report is not None else []
        if dims:
            shown = ", ".join(map(str, dims[:20])) + (", ..." if len(dims) > 20 else "")
            warnings.warn(
                f"{len(dims)} observation dims never change in these demonstrations ({shown}): no label varies them, "
                f"and a disturbance there is outside everything a policy learns from them "
                f"({DOCS}#constant-observation-dims).",
                ConstantObservationWarning,
                stacklevel=2,
            )
        return self

    def _check_layout(self, rb) -> None:
        """Warn where TorchRL could not write the sampler's metadata into a ``[B, 1 + k]`` batch."""
        self._columns_blocked = None  # a new fit judges its own buffer
        if self.layout != "columns" or isinstance(rb, TensorDictBase):
            return
        sampler = getattr(rb, "_sampler", None)
        ndim = len(getattr(storage_of(rb), "shape", ()) or ()) if len(storage_of(rb)) else 1
        if isinstance(sampler, SliceSampler) or ndim > 1:
            what = "a SliceSampler" if isinstance(sampler, SliceSampler) else f"an ndim={ndim} storage"
            # TorchRL sets each batch's [B, ndim] "index" after the transform; it fits a [B, 2] batch (label_ratio=1)
            # as one number per element, i.e. wrong rows with no error, so sampling such a storage refuses (forward).
            # A slice's [B, 1] flags never fit: TorchRL raises its own error there.
            self._columns_blocked = what if ndim > 1 else None
            warnings.warn(
                f"this buffer has {what}, whose sampling metadata TorchRL writes after the transform, so sampling it "
                f"in the [B, 1 + label_ratio] layout fails: use CCILAugment(..., layout='beside') "
                f"({DOCS}#columns-layout).", stacklevel=3,
            )

    def _check_buffer_transforms(self, rb) -> None:
        """Note which of ``rb``'s transforms change the keys CCIL reads (fit reads the raw storage; a sampled batch
        has been through every transform appended before this one), and warn."""
        self._foreign_space = None
        if isinstance(rb, TensorDictBase):
            return
        compose = getattr(rb, "_transform", None)
        others = [t for t in (compose.transforms if isinstance(compose, Compose) else [])
                  if not isinstance(t, CCILAugment)]  # another augmenter adds labels; it does not move the rows
        if not others or not len(storage_of(rb)):
            return
        _, raw = next(iter_storage_chunks(rb, 64))
        seen = raw.clone()
        try:
            for t in others:  # copies: a transform with state (VecNorm's running stats) keeps it untouched
                seen = copy.deepcopy(t)(seen)
        except Exception as e:  # noqa: BLE001 - a transform that cannot run on raw rows: say so, do not guess
            changed = [f"(they fail on the raw rows: {type(e).__name__}: {e})"]
        else:
            def same(key) -> bool:
                a, b = raw.get(key), seen.get(key, None)
                # a dtype cast (DoubleToFloat) keeps the space; a shift, a scale or a new shape does not
                return (isinstance(b, torch.Tensor) and a.shape == b.shape
                        and torch.allclose(a.double(), b.double(), rtol=1e-5, atol=1e-6, equal_nan=True))
            keys = (self.keys.observation, self.keys.action, self.keys.next_observation)
            changed = [repr(key) for key in keys if key in raw.keys(True) and not same(key)]
        if changed:
            names = ", ".join(type(t).__name__ for t in others)
            self._foreign_space = f"{names} (changing {', '.join(changed)})"
            warnings.warn(
                f"this buffer's transforms {self._foreign_space} change what CCIL reads: put the augmenter first, "
                f"rb.insert_transform(0, aug) ({DOCS}#buffer-transforms).", stacklevel=3,
            )

    def build_label_cache(self, rb) -> "CCILAugment":
        """Solve every row of ``rb`` once and keep the results for the transform path.

        Backtrack labels are a function of their row, so with the cache a sampled batch
        costs a gather by its ``index`` instead of a model call. Each sampled row is checked
        against the cached one (its observation and action must be bit-identical); a batch
        with any changed, new or index-less row is solved afresh, so a stale cache is never
        used. Memory: about ``4·(2·obs_dim + action_dim + 5)`` bytes per row on ``device``.
        """
        if self.label_config.technique != "backtrack":
            raise OptionError("build_label_cache needs technique='backtrack'.")
        self._ready()
        storage = storage_of(rb)
        gen = torch.Generator(device=self.device).manual_seed(self.seed)

        def solve(rows, offset):
            sel = self._validated(rows, f"replay buffer rows {offset}..{offset + rows.batch_size[0] - 1}")
            return self._label_rows(rows, sel, offset, gen, 1)

        self._cache = LabelCache.build(iter_storage_chunks(storage, self.chunk_size), solve, storage_layout(storage))
        return self

    def calibrate(self, rb) -> "CCILAugment":
        """Measure the current model's ε and local constants on ``rb`` (cached in ``report``)."""
        if self.dynamics is None:
            raise RuntimeError("no dynamics model to calibrate: pass dynamics=... or call fit(rb).")
        self._cache = None  # a new model invalidates cached labels
        _, rows = next(iter_storage_chunks(rb, 64)) if not isinstance(rb, TensorDictBase) else (0, rb[:64])
        rows = validate_transitions(rows, where="the data passed to fit", keys=self.keys)
        check_dynamics_module(self.dynamics, rows, self.keys, self.device)
        self.report = measure_dynamics(
            self.dynamics,
            rb,
            lipschitz_rows=self.dynamics_config.lipschitz_rows,
            chunk_size=self.chunk_size,
            seed=self.seed,
            device=self.device,
            keys=self.keys,
        )
        if self.cache_labels:
            self.build_label_cache(rb)
        return self

    def _ready(self) -> BoundConstants:
        if self.dynamics is None or self.report is None:
            raise RuntimeError(
                "CCILAugment is not fitted: call aug.fit(rb) first (it trains a dynamics model, or "
                "measures the one you passed) before generate() or sampling."
            )
        return BoundConstants.from_report(self.report, self.label_config.bound_percentile)

    def _solving_config(self) -> LabelConfig:
        """The label config with ``max_disagreement`` resolved against the fitted model's own spread."""
        limit = self.max_disagreement
        if limit is None:
            return self.label_config
        if not self.report.disagreement:
            raise OptionError(
                "max_disagreement needs an ensemble dynamics model: pass ensemble=K (K >= 2) to train one, "
                "or drop max_disagreement."
            )
        if isinstance(limit, str):
            limit = self.report.disagreement[limit]
        return dataclasses.replace(self.label_config, max_disagreement=float(limit))

    @property
    def _dims(self) -> tuple[int | None, int | None]:
        dyn = self.dynamics
        return getattr(dyn, "obs_dim", None), getattr(dyn, "action_dim", None)

    # --------------------------------------------------------------- labelling
    def _validated(self, rows: TensorDictBase, where: str, *, require_next: bool = False) -> TensorDictBase:
        """The keys labelling reads, checked (:func:`~torchrl_ccil.data.validate_transitions`) before any work.

        Every path runs it first: sampled, cached, offline, distributed. ``require_next``: the caller also writes
        the rows' next observation (disturbed-action targets, ``write_labels(include_expert=True)``)."""
        if not isinstance(rows, TensorDictBase):
            raise TransitionError(f"{where}: expected a TensorDict of transitions, got {type(rows).__name__}.")
        k = self.keys
        obs_dim, act_dim = self._dims
        require_next = require_next or self.label_config.technique == "disturbed_action"
        present = set(rows.keys(include_nested=True, leaves_only=True))
        keys = [k.observation, k.action] + ([k.next_observation] if require_next or k.next_observation in present
                                            else [])
        # the step counters travel with the selection: validation checks episode boundaries too
        keys += [key for key in (STEP_COUNT_KEY, NEXT_STEP_COUNT_KEY) if key in present]
        keys += [CORRECTIVE_KEY] if CORRECTIVE_KEY in present else []  # labels are refused as label sources
        return validate_transitions(
            rows.select(*(key for key in keys if key in present)).clone(False), require_next=require_next,
            obs_dim=obs_dim, action_dim=act_dim, where=where, keys=k,
        )

    def _label_rows(
        self, rows: TensorDictBase, sel: TensorDictBase, offset: int | None, generator: torch.Generator, draws: int
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Candidate labels of ``rows`` (validated as ``sel``) as solver tensors, and their fate tally."""
        constants = self._ready()
        k = self.keys
        disturbed = self.label_config.technique == "disturbed_action"
        usable = usable_rows(rows, k).to(self.device)
        sel = sel.to(self.device)
        n = rows.batch_size[0]
        source = (
            torch.arange(offset, offset + n, device=self.device)
            if offset is not None
            else torch.full((n,), -1, dtype=torch.int64, device=self.device)
        )
        f = as_residual_function(self.dynamics, k)
        was_training = self.dynamics.training
        if was_training:  # eval() walks every submodule: skip it on the hot path when already in eval
            self.dynamics.eval()
        try:
            obs, act = sel.get(k.observation), sel.get(k.action)
            return label_tensors(
                f, obs, act, sel.get(k.next_observation) if disturbed else None, self._solving_config(), constants,
                usable=usable, trusted=self._trusted_rows(obs, act), source_index=source, draws=draws,
                generator=generator, action_bounds=self.action_bounds, state_bounds=self.state_bounds,
            )
        finally:
            if was_training:
                self.dynamics.train(True)

    @torch.no_grad()
    def _trusted_rows(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """Rows outside the discontinuities found by a slack model (``None``: all rows)."""
        reg = getattr(self.report, "regularizer", None)
        if self.slack_threshold is None or not isinstance(reg, LearnedSlack):
            return None
        if not isinstance(self.dynamics, DynamicsModel):
            return None
        trust = reg.trust(self.dynamics.residual_net.normalize_input(obs, action))
        return None if trust is None else trust >= self.slack_threshold

    @property
    def labels_per_row(self) -> int:
        """Labels :meth:`generate`/:meth:`write_labels` make from one storage row (``num_labels`` or 1)."""
        return self.label_config.num_labels if self.label_config.technique == "disturbed_action" else 1

    @property
    def rows_per_chunk(self) -> int:
        """Storage rows solved per chunk by :meth:`generate`/:meth:`write_labels` (the grain of ``rows=``)."""
        return max(1, self.chunk_size // self.labels_per_row)

    def row_ranges(self, rb, parts: int) -> list[slice]:
        """Split the storage into at most ``parts`` contiguous, chunk-aligned row ranges.

        Each range is a valid ``rows=`` for :meth:`generate`/:meth:`write_labels`; together they
        cover every row once, in order. With ``seeding="chunk"`` (or backtrack labels) their
        labels, concatenated, are those of the whole-storage call.

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.data import TensorDictReplayBuffer, LazyTensorStorage
            >>> s = torch.randn(1000, 3); a = torch.randn(1000, 1)
            >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
            >>> _ = rb.extend(TensorDict(observation=s, action=a, batch_size=[1000],
            ...                          next=TensorDict(observation=s + 0.05 * a, batch_size=[1000])))
            >>> aug = CCILAugment(chunk_size=256, hidden_sizes=(16,), epochs=1, progress=False)
            >>> aug.row_ranges(rb, 3)
            [slice(0, 256, None), slice(256, 512, None), slice(512, 1000, None)]
        """
        parts = check_int("parts", parts, minimum=1)
        total = num_transitions(storage_of(rb))
        chunk = self.rows_per_chunk
        n_chunks = -(-total // chunk)
        bounds = [min(total, (n_chunks * i // parts) * chunk) for i in range(parts + 1)]
        bounds[-1] = total
        return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]

    def _check_rows(self, rows, total: int) -> tuple[int, int]:
        if rows is None:
            return 0, total
        if not isinstance(rows, slice) or rows.step not in (None, 1):
            raise OptionTypeError(f"rows must be a slice(start, stop) of storage rows, got {rows!r}.")
        start, stop = rows.start or 0, total if rows.stop is None else rows.stop
        if not 0 <= start < stop <= total:
            raise OptionError(f"rows={rows!r} is not a non-empty range inside the storage's {total} rows.")
        chunk = self.rows_per_chunk
        for name, v in (("start", start), ("stop", stop)):
            if v % chunk and v != total:
                raise OptionError(
                    f"rows={rows!r}: {name}={v} is not on the label chunk grid ({chunk} rows: chunk_size // "
                    f"labels per row) nor the storage end ({total}). Labels are solved a chunk at a time, and a "
                    f"chunk of another size can differ in the last bits (BLAS results depend on the batch's "
                    f"size): use aug.row_ranges(rb, parts) for a partition that reproduces the whole-storage call."
                )
        if (start, stop) != (0, total) and self.seeding == "stream" and self.label_config.technique == \
                "disturbed_action":
            raise OptionError(
                "disturbed_action labels of a row range need seeding='chunk' (CCILAugment(..., seeding='chunk')): "
                "with the default 'stream' the noise of a chunk depends on every chunk before it."
            )
        return start, stop

    def _iter_labels(self, rb, seed: int | None, progress: bool | None, rows: slice | None = None,
                     index_offset: int = 0, require_next: bool = False):
        """Yield ``(offset, raw rows, accepted labels)`` chunk by chunk over the storage (or ``rows``).

        ``index_offset`` shifts ``source_index`` (and the chunk seeds): a shard of a larger
        dataset labels its rows under their global indices. ``require_next``: every row must carry a valid
        next observation (the caller writes it).
        """
        storage = storage_of(rb)
        seed = None if seed is None else check_seed("seed", seed)
        index_offset = check_int("index_offset", index_offset, minimum=0)
        self._ready()
        per_row = self.labels_per_row
        rows_per_chunk = self.rows_per_chunk
        base_seed = self.seed if seed is None else seed
        gen = torch.Generator(device=self.device).manual_seed(base_seed)
        start, stop = self._check_rows(rows, num_transitions(storage))
        total = stop - start
        show = self.progress if progress is None else progress
        bar = tqdm(total=total, desc="ccil labels", unit="row", disable=not show or total <= rows_per_chunk,
                   leave=False)
        self.counts = LabelCounts()
        self.label_summary = LabelSummary()
        try:
            for offset, chunk in iter_storage_chunks(storage, rows_per_chunk, start=start, stop=stop):
                offset += index_offset
                if self.seeding == "chunk":
                    gen = torch.Generator(device=self.device).manual_seed(chunk_seed(base_seed, offset))
                where = f"replay buffer rows {offset}..{offset + chunk.batch_size[0] - 1}"
                sel = self._validated(chunk, where, require_next=require_next)
                check_done_rows(chunk, where, self.keys)  # storage order: a row's neighbour is its successor
                t, tally = self._label_rows(chunk, sel, offset, gen, per_row)
                # labels that do not fit the buffer's dtype (float16 overflow): never written, counted
                dtypes = dtypes_of(chunk, self.keys)
                t, tally = reject_unrepresentable(t, dtypes, tally)
                self.counts += LabelCounts.from_tally(t["observation"].shape[0], tally)
                out = label_tensordict(t, keys=self.keys)[t["accepted"]]
                clipped = int((t["clipped"] & t["accepted"]).sum()) if "clipped" in t else 0
                beyond = int((self._beyond_data(t["action"]) & t["accepted"]).sum())
                self.label_summary += LabelSummary.of(out.get((CCIL_KEY, "distance")), out.get((CCIL_KEY, "residual")),
                                                      clipped, beyond)
                out.set(CCIL_MASK_KEY, torch.ones(out.shape, dtype=torch.bool, device=out.device))
                out = out.to(chunk.device)
                for name, key in (("observation", self.keys.observation), ("action", self.keys.action),
                                  ("next_observation", self.keys.next_observation)):
                    if name in dtypes and out.get(key).dtype != dtypes[name]:
                        out.set(key, out.get(key).to(dtypes[name]))
                bar.update(chunk.batch_size[0])
                yield offset, chunk, out
        finally:
            bar.close()

    def _beyond_data(self, action: torch.Tensor) -> torch.Tensor:
        """Rows whose action lies outside the fitted data's action range (all False for backtrack labels, whose
        action is the expert's, or where the report has no range)."""
        span = getattr(self.report, "action_range", None)
        if self.label_config.technique != "disturbed_action" or not span:
            return torch.zeros(action.shape[0], dtype=torch.bool, device=action.device)
        low, high = (torch.tensor(b, dtype=action.dtype, device=action.device) for b in span)
        return ((action < low) | (action > high)).any(-1)

    def _warn_if_beyond_data(self, stacklevel: int = 3) -> None:
        """One warning per labelling pass where many labels' actions lie outside the demonstrations' range."""
        summary = self.label_summary
        share = summary.beyond_data_share
        if summary.labels and share >= BEYOND_DATA_WARNING:
            low, high = self.report.action_range
            fix = ("action_bounds=env.action_spec clips them into the env's box" if self.action_bounds is None
                   else "a smaller delta keeps them inside the data's range")
            warnings.warn(
                f"{share:.0%} of the accepted labels ({summary.beyond_data} of {summary.labels}) have an action "
                f"outside the demonstrations' range (per dim {[round(x, 4) for x in low][:6]} .. "
                f"{[round(x, 4) for x in high][:6]}), which the model extrapolates and an env clips; {fix} "
                f"({DOCS}#extrapolated-actions).",
                ExtrapolatedActionWarning,
                stacklevel=stacklevel,
            )

    def _warn_if_solver_dominates(self, stacklevel: int = 3) -> None:
        """One warning per labelling pass whose one-step labels are mostly the solver's own error."""
        share = self.label_summary.solver_share
        if self.label_config.solver == "one_step" and share >= SOLVER_SHARE_WARNING:
            warnings.warn(
                f"the one-step solve missed its own target by {share:.0%} of the labels' mean offset (mean residual "
                f"{self.label_summary.residual_mean:.3g} against mean ‖s_G − s_t‖ "
                f"{self.label_summary.distance_mean:.3g}, {self.label_summary.labels} labels): solver='fixed_point' "
                f"solves exactly ({DOCS}#solver-error).",
                SolverErrorWarning,
                stacklevel=stacklevel,
            )

    def generate(self, rb, *, seed: int | None = None, progress: bool | None = None, rows: slice | None = None,
                 index_offset: int = 0) -> TensorDict:
        """Solve over the whole storage (or the row range ``rows``), chunk by chunk, and return the accepted labels.

        The result is a TensorDict ``[M]`` with ``observation``, ``action``,
        ``("next", "observation")``, ``is_corrective`` (all True) and under ``"ccil"``:
        ``distance`` ``‖s_G − s_t‖``, ``residual`` ``‖s_G + f(s_G, a) − s_target‖``,
        ``bound`` (Thm C.1 / C.2), ``converged``, ``source_index`` (the storage row each
        label was made from), ``iterations`` and ``valid`` (all True: the mask key
        ``BCLoss`` reads, so the result trains as it is). ``self.counts`` then holds the numbers
        generated / accepted / rejected / unconverged / nonfinite / unusable /
        discontinuous, and ``self.label_summary`` (:class:`~torchrl_ccil.labels.LabelSummary`) the
        accepted labels' mean offset and mean solve residual; when one-step labels are mostly the
        solver's own error (``solver_share`` ≥ 0.5) a :class:`SolverErrorWarning` says so. The same
        ``seed`` (default: the constructor's) gives the same labels.

        ``rows=slice(a, b)`` labels only those storage rows (flat indices; ``a`` and ``b`` on the
        chunk grid, see :meth:`row_ranges`); ``index_offset`` is the global index of this
        storage's first row when it is one shard of a larger dataset (``source_index`` and the
        chunk seeds count from it). With ``seeding="chunk"`` any partition into ranges gives,
        concatenated, the whole-storage labels bit for bit.
        """
        parts = [labels for _, _, labels in self._iter_labels(rb, seed, progress, rows, index_offset)]
        self._warn_if_solver_dominates()
        self._warn_if_beyond_data()
        return torch.cat(parts, 0)

    def write_labels(
        self,
        rb,
        out=None,
        *,
        include_expert: bool = False,
        seed: int | None = None,
        progress: bool | None = None,
        rows: slice | None = None,
        index_offset: int = 0,
    ):
        """Offline augmentation: write accepted labels (and optionally the expert rows) into a buffer.

        ``out`` defaults to a new ``TensorDictReplayBuffer`` on the same kind of storage as
        ``rb`` (memmap stays memmap). With ``include_expert=True`` it holds one fixed
        augmented dataset: expert rows (``is_corrective=False``, bit-identical
        ``observation``/``action``/``("next", "observation")``) then their labels, chunk
        by chunk, in the label key layout. Rows without a real next state (D4RL's zeroed
        ``done`` rows, counted as ``unusable``) are left out of both parts; rows marked by
        ``exclude_key`` are expert rows like any other, with no labels (counted as
        ``unusable``). ``rows`` and ``index_offset``: as in :meth:`generate`. Returns ``out``.

        A given ``out`` must have room for every row this call may write (``rows`` ×
        (``labels_per_row`` + ``include_expert``)) and must not be ``rb`` itself: a full TorchRL
        storage overwrites its oldest rows, which would drop data without a word, so both are
        refused before anything is written.
        """
        storage = storage_of(rb)
        check_bool("include_expert", include_expert)
        start, stop = self._check_rows(rows, num_transitions(storage))
        most = (stop - start) * (self.labels_per_row + int(include_expert))
        if out is None:
            kind = LazyMemmapStorage if isinstance(storage, LazyMemmapStorage) else LazyTensorStorage
            out = TensorDictReplayBuffer(storage=kind(most), batch_size=getattr(rb, "_batch_size", None) or 256)
        else:
            self._check_room(storage, storage_of(out), most, stop - start, include_expert)
        bound_eps = None
        for offset, chunk, labels in self._iter_labels(rb, seed, progress, rows, index_offset,
                                                       require_next=include_expert):
            if include_expert:
                if bound_eps is None:
                    bound_eps = BoundConstants.from_report(self.report, self.label_config.bound_percentile).epsilon
                expert = expert_rows(chunk, offset, bound_eps, self.keys, set(labels.get(CCIL_KEY).keys()))
                block = torch.cat([expert, labels.to(expert.device)], 0) if labels.shape[0] else expert
                if block.shape[0]:  # a chunk of only D4RL-zeroed rows writes nothing
                    out.extend(block)
            elif labels.shape[0]:
                out.extend(labels)
        self._warn_if_solver_dominates()
        self._warn_if_beyond_data()
        return out

    def _check_room(self, source, target, most: int, rows: int, include_expert: bool) -> None:
        """Refuse an ``out`` that would overwrite rows: the source itself, or too small a storage."""
        if target is source:
            raise OptionError(
                "write_labels(rb, out): out is rb's own storage; the labels would overwrite the rows they are solved "
                "from once it is full. Write into another buffer (out=None makes one of the same kind), then extend "
                "or sample from both.")
        capacity = getattr(target, "max_size", None)
        if isinstance(capacity, int):
            filled = num_transitions(target)
            if filled + most > capacity:
                expert = " + the expert row" if include_expert else ""
                what = f"{rows} rows × ({self.labels_per_row} labels{expert})"
                raise OptionError(
                    f"write_labels: out has room for {capacity - filled} more rows (capacity {capacity}, {filled} "
                    f"filled) and this call may write {most} ({what}); a full storage overwrites its oldest rows, "
                    f"which would drop data silently. Give out a capacity of at least {filled + most}, or pass "
                    f"out=None to get a buffer of the right size.")

    # ------------------------------------------------------------------ state
    # ``state_dict()`` holds the model's tensors (``dynamics.*``) and, through torch's extra-state
    # hook, everything else fit produced: the model's architecture (so an unfitted augmenter
    # can rebuild it), the report, the slack model, the label cache and the generators. All of
    # it is tensors, numbers, strings and lists: ``torch.load(..., weights_only=True)`` reads it.
    def get_extra_state(self) -> dict:
        state = {
            "version": 1,
            "generator": self._generator.get_state(),
            "counts": self.counts.to_dict(),
            "label_summary": self.label_summary.to_dict(),
            "sample_generated": int(self._sample_generated),
            "sample_tally": self._sample_tally.detach().cpu(),
            "sample_sums": self._sample_sums.detach().cpu(),
            "columns_blocked": self._columns_blocked or "",
            "foreign_space": self._foreign_space or "",
        }
        if isinstance(self.dynamics, DynamicsModel):
            net = self.dynamics.residual_net
            activation = next((k for k, v in ACTIVATIONS.items() if v is net.activation_class), None)
            state["model"] = {"obs_dim": net.obs_dim, "action_dim": net.action_dim,
                              "hidden_sizes": list(net.hidden_sizes), "activation": activation,
                              "ensemble": getattr(net, "size", 1)}
        if self.report is not None:
            state["report"] = self.report.to_dict()
            reg = self.report.regularizer
            if isinstance(reg, LearnedSlack):  # the only regularizers with state that labelling reads
                cfg = reg.config
                state["regularizer"] = {
                    "config": {**cfg.lipschitz_params(), "kind": cfg.kind, "slack_hidden": list(cfg.slack_hidden)},
                    "in_features": reg.slack_net[0].in_features,
                    "tensors": {k: v.detach().cpu() for k, v in reg.state_dict().items()},
                }
        if self._cache is not None:
            state["label_cache"] = self._cache.state()
        return state

    def set_extra_state(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("version") != 1:
            raise OptionError("not a CCILAugment state (or one from another version of torchrl_ccil).")
        self._generator.set_state(state["generator"])
        self.counts = LabelCounts(**state["counts"])
        self.label_summary = LabelSummary(**state.get("label_summary", {}))  # absent in states saved before it
        self._sample_generated = int(state["sample_generated"])
        self._columns_blocked = state.get("columns_blocked") or None  # absent in states saved before it
        self._foreign_space = state.get("foreign_space") or None
        tally = state["sample_tally"].to(self.device)  # shorter in states saved before the later fates
        self._sample_tally = torch.cat([tally, tally.new_zeros(NUM_FATES - tally.numel())])
        if "sample_sums" in state:  # absent in states saved before it; shorter before the clipped counts
            sums = state["sample_sums"].to(self.device, torch.float64)
            self._sample_sums = torch.cat([sums, sums.new_zeros(SAMPLE_SUMS - sums.numel())])
        report = state.get("report")
        if report is None:
            self.report = None
        else:
            regularizer = None
            if "regularizer" in state:
                r = state["regularizer"]
                regularizer = make_regularizer(LipschitzConfig(**r["config"]), r["in_features"])
                regularizer.load_state_dict(r["tensors"])
                regularizer.to(self.device)
            self.report = DynamicsReport(**report, regularizer=regularizer)
        self._cache = LabelCache.from_state(state["label_cache"], self.device) if "label_cache" in state else None
        if self.dynamics is not None:
            self.dynamics.eval()

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:
        # an unfitted augmenter rebuilds the fitted model's architecture before torch loads its tensors
        extra = state_dict.get(prefix + "_extra_state")
        if self.dynamics is None and isinstance(extra, dict) and "model" in extra:
            m = extra["model"]
            arch = dict(hidden_sizes=m["hidden_sizes"], activation=m["activation"] or "relu")
            k = m.get("ensemble", 1)
            net = (EnsembleResidualMLP(m["obs_dim"], m["action_dim"], size=k, **arch) if k > 1
                   else ResidualMLP(m["obs_dim"], m["action_dim"], **arch))
            self.dynamics = DynamicsModel(net, keys=self.keys).to(self.device)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    # ------------------------------------------------------------ transform path
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sample-time augmentation: ``[B] -> [B, 1 + label_ratio]`` (``layout="columns"``), or the
        batch ``[B]`` with its labels ``[B, label_ratio]`` under ``"ccil_labels"`` (``"beside"``)."""
        if not isinstance(tensordict, TensorDictBase):
            raise TransitionError(
                f"CCILAugment expects a sampled TensorDict batch [B], got {type(tensordict).__name__}."
            )
        if tensordict.batch_dims != 1:
            raise TransitionError(
                f"CCILAugment expects sampled batches of shape [B], got {tuple(tensordict.batch_size)}; "
                f"use a flat sampler layout."
            )
        if tensordict.batch_size[0] == 0:
            raise TransitionError("CCILAugment got an empty batch: the replay buffer is empty.")
        if self._foreign_space is not None and self._preceded_in_buffer():
            raise TransitionError(
                f"CCILAugment runs after this buffer's transforms {self._foreign_space}, but its model was fit "
                f"on the raw storage: its labels would be solved in another space than the batch's. Put it first "
                f"(rb.insert_transform(0, aug)), or store the rows as the policy sees them and fit again."
            )
        if self.layout == "columns":
            self._check_columns_fit(tensordict)
        if CORRECTIVE_KEY in tensordict.keys() or CCIL_KEY in tensordict.keys() or CCIL_LABELS_KEY in tensordict.keys():
            raise TransitionError(
                "CCILAugment got a batch that already holds CCIL fields ('is_corrective' / 'ccil'): this buffer "
                "was written by write_labels (or augmented twice). Sample it without the transform: its rows "
                "already carry their labels and mask, and relabelling would overwrite them."
            )
        k = self.label_ratio
        b = tensordict.batch_size[0]
        constants = self._ready()
        sel = self._validated(tensordict, "sampled batch")  # before any work, the cache's lookup included
        rows_per_chunk = max(1, self.chunk_size // k)
        cached = None
        if self._cache is not None:  # backtrack with cache_labels: a gather, no model call
            cached = self._cache.lookup(tensordict, sel.get(self.keys.observation), sel.get(self.keys.action))
        if cached is not None:
            labels, tally = cached
        elif b <= rows_per_chunk:  # the usual case: one sampled batch, one solve
            labels, tally = self._label_rows(tensordict, sel, None, self._generator, k)
        else:
            parts, tally = [], 0
            for lo in range(0, b, rows_per_chunk):
                part, t_i = self._label_rows(tensordict[lo : lo + rows_per_chunk], sel[lo : lo + rows_per_chunk],
                                             None, self._generator, k)
                parts.append(part)
                tally = tally + t_i
            labels = {key: torch.cat([p_[key] for p_ in parts], 0) for key in parts[0]}
        if labels["observation"].device != tensordict.device and tensordict.device is not None:
            labels = {key: v.to(tensordict.device) for key, v in labels.items()}
        labels, tally = reject_unrepresentable(labels, dtypes_of(tensordict, self.keys), tally)
        acc = labels["accepted"]
        clipped = (labels["clipped"] & acc).sum() if "clipped" in labels else acc.new_zeros((), dtype=torch.int64)
        sums = torch.stack([acc.sum(), torch.where(acc, labels["distance"], 0.0).sum(),
                            torch.where(acc, labels["residual"], 0.0).sum(), clipped,
                            (self._beyond_data(labels["action"]) & acc).sum()])
        # a prefetching buffer samples from several threads at once: no count is lost between them
        with self._count_lock:
            self._sample_generated += labels["observation"].shape[0]
            self._sample_tally = self._sample_tally + tally.to(self._sample_tally.device)
            self._sample_sums = self._sample_sums + sums.to(self._sample_sums)  # stays on the device: no host sync
        out = sampled_columns(tensordict, labels, k, constants.epsilon, self.keys)
        if self.layout == "columns":
            return out
        # beside: the sampled rows stay as they were; only the label columns, in the label layout
        kept = [key for key in (self.keys.observation, self.keys.action, self.keys.next_observation)
                if key in out.keys(True)]
        tensordict.set(CCIL_LABELS_KEY, out[:, 1:].select(*kept, CORRECTIVE_KEY, CCIL_KEY))
        return tensordict

    def _host_buffer(self):
        """The replay buffer sampling through this transform right now, or ``None`` (called by hand).

        TorchRL gives a transform no reference to its buffer (``append_transform`` only appends it to a
        ``Compose``), and the layout's safety depends on the buffer's storage and sampler, whatever buffer ``fit``
        saw. So read it from the caller: ``ReplayBuffer._sample`` is a few frames up (in its own thread under
        ``prefetch``), and the buffer is the one whose transforms hold this augmenter.
        """
        frame = sys._getframe(2)
        for _ in range(16):
            if frame is None:
                return None
            owner = frame.f_locals.get("self")
            if isinstance(owner, ReplayBuffer):
                compose = getattr(owner, "_transform", None)
                transforms = compose.transforms if isinstance(compose, Compose) else []
                return owner if any(t is self for t in transforms) else None
            frame = frame.f_back
        return None

    def _check_columns_fit(self, tensordict: TensorDictBase) -> None:
        """Refuse to sample where TorchRL's metadata cannot fit a ``[B, 1 + label_ratio]`` batch (or fits wrongly).

        TorchRL writes each batch's ``[B, ndim]`` ``index`` after the transform: a ``[B, 2]`` batch
        (``label_ratio=1``) takes it as one wrong number per element, silently; a SliceSampler's ``[B, 1]`` flags
        never fit. Checked on the buffer being sampled (an augmenter fitted elsewhere is appended anywhere);
        without one (a batch passed by hand), on what ``fit`` saw."""
        rb = self._host_buffer()
        if rb is not None:
            storage = rb.storage
            ndim = len(getattr(storage, "shape", ()) or ()) if len(storage) else 1
            if isinstance(getattr(rb, "_sampler", None), SliceSampler):
                blocked = "a SliceSampler"
            else:
                blocked = f"an ndim={ndim} storage" if ndim > 1 else None
        else:
            index = tensordict.get("index", None)
            # a batch sampled first and passed in by hand carries the sampler's [B, ndim] index, which the columns
            # layout repeats in every label column (correct); inside a buffer it is the flat one stored at extend
            blocked = self._columns_blocked if isinstance(index, torch.Tensor) and index.ndim == 1 else None
        if blocked is not None:
            raise TransitionError(
                f"this buffer has {blocked}, whose sampling metadata ([B, ndim] 'index', a slice's flags) TorchRL "
                f"writes into each batch after the transform: a [B, 1 + label_ratio] batch cannot take it, or "
                f"(label_ratio=1) takes it as one wrong number per element. Use CCILAugment(..., layout='beside'): "
                f"the batch stays [B] with its metadata, the labels [B, label_ratio] under 'ccil_labels'."
            )

    def _preceded_in_buffer(self) -> bool:
        """Whether a transform other than an augmenter runs before this one in the Compose holding it."""
        # Transform.container walks up to an env and raises for a replay buffer's Compose, so read its weakref
        ref = self.__dict__.get("_container")
        compose = ref() if ref is not None else None
        if not isinstance(compose, Compose):
            return False  # called by hand: the caller hands over the rows it means
        transforms = list(compose.transforms)
        mine = next((i for i, t in enumerate(transforms) if t is self), 0)
        return any(not isinstance(t, CCILAugment) for t in transforms[:mine])

    def __getstate__(self) -> dict:  # a lock neither pickles nor deep-copies: a copy gets its own
        state = super().__getstate__() if hasattr(super(), "__getstate__") else dict(self.__dict__)
        state = dict(state)
        state.pop("_count_lock", None)
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self._count_lock = threading.Lock()

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # writing to the buffer stores the expert data untouched

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "CCILAugment is a replay-buffer transform (rb.append_transform(aug)), not an env transform."
        )

    def __repr__(self) -> str:
        c = self.label_config
        return (
            f"{type(self).__name__}(technique={c.technique!r}, solver={c.solver!r}, epsilon={c.epsilon}, "
            f"num_labels={c.num_labels}, delta={c.delta}, label_ratio={self.label_ratio}, layout={self.layout!r}, "
            f"fitted={self.report is not None})"
        )
