"""``CCILAugment``: corrective labels on TorchRL replay buffers, as construct / ``fit`` / ``forward`` / ``generate``.

At sample time (``rb.append_transform(aug)``) each batch ``[B]`` comes back as ``[B, 1 + label_ratio]``, column 0
the expert rows untouched, the others fresh labels, flagged ``"is_corrective"`` and masked by ``("ccil", "valid")``;
offline, ``aug.generate(rb)`` / ``aug.write_labels(rb, out)`` label the whole storage (:mod:`.labels.offline`).
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from .data.buffer_checks import changed_by_transforms, unsplittable_layout
from .data.transitions import (
    NEXT_STEP_COUNT_KEY,
    STEP_COUNT_KEY,
    TransitionError,
    TransitionKeys,
    iter_storage_chunks,
    storage_layout,
    storage_of,
    usable_rows,
    validate_transitions,
)
from .dynamics import DynamicsConfig, DynamicsReport, fit_dynamics, measure_dynamics
from .dynamics.functional import as_residual_function, check_dynamics_module, resolve_dynamics
from .dynamics.lipschitz import LearnedSlack
from .dynamics.model import DynamicsModel
from .dynamics.selection import SelectionResult, select_dynamics
from .dynamics.state import build_model, model_spec, report_from_state, report_state
from .labels import diagnostics
from .labels.assemble import sampled_columns
from .labels.bounds import BoundConstants
from .labels.cache import LabelCache
from .labels.generate import LabelConfig, LabelCounts, LabelSummary, label_tensors
from .labels.layout import CCIL_KEY, CCIL_MASK_KEY, CORRECTIVE_KEY, dtypes_of, reject_unrepresentable
from .labels.offline import OfflineLabelling, chunk_seed
from .labels.options import LAYOUTS, SEEDINGS, AugmentConfig
from .labels.sampling import CCIL_LABELS_KEY, check_sample_batch
from .labels.tally import SampleTally
from .validation import OptionError, OptionTypeError, check_bool, check_seed

__all__ = ["CCIL_LABELS_KEY", "CCIL_MASK_KEY", "CORRECTIVE_KEY", "LAYOUTS", "SEEDINGS", "AugmentConfig", "CCILAugment",
           "chunk_seed"]

_LABEL_OPTIONS = {f.name for f in dataclasses.fields(LabelConfig)} - {"max_disagreement"}  # that one: AugmentConfig
_MODEL_OPTIONS = DynamicsConfig.option_names() - {"device", "seed", "progress", "chunk_size"}


def _pick(options: dict, names) -> dict:
    return {k: v for k, v in options.items() if k in names}


class CCILAugment(OfflineLabelling, Transform):
    """Corrective-label augmentation for behaviour cloning (CCIL), as a replay-buffer transform.

    Args:
        technique, solver, epsilon, num_labels, delta: the labels (:class:`~torchrl_ccil.labels.LabelConfig`:
            ``"backtrack"`` (Eq. 1) or ``"disturbed_action"`` (Eq. 2), the solver, the rejection radius, the
            perturbations per transition and their std).
        dynamics: a fitted dynamics TensorDictModule (``observation``, ``action`` → ``("next", "observation")``);
            ``None`` to train one in :meth:`fit`; ``"select"`` to train each of ``candidates`` (dicts of model
            options, e.g. ``torchrl_ccil.dynamics.paper_grid()``) and keep the one the paper's bound picks.
        seed, device, progress: shared by model training, labelling and the sample-time noise stream.
        logger: a TorchRL logger for dynamics training.
        observation_key, action_key, next_observation_key, done_key, exclude_key: where the data keeps them
            (TorchRL's names by default; ``next_observation_key`` defaults to ``("next", observation_key)``).
        **options: any field of :class:`~torchrl_ccil.labels.LabelConfig` (``tol``, ``max_iter``, ...),
            :class:`~torchrl_ccil.labels.AugmentConfig` (``label_ratio``, ``layout``, ``chunk_size``,
            ``seeding``, ``cache_labels``, ``max_disagreement``, ``action_bounds``, ...) or
            :class:`~torchrl_ccil.dynamics.DynamicsConfig` (``hidden_sizes``, ``lipschitz``, ``epochs``, ...);
            or whole configs as ``label_config=``, ``augment_config=``, ``dynamics_config=``.

    Examples:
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

    def __init__(self, technique: str = "backtrack", solver: str = "one_step", epsilon: float | None = None,
                 num_labels: int = 20, delta: float = 1e-4, dynamics: torch.nn.Module | str | None = None, *,
                 candidates: list | None = None, seed: int = 0, device: str | torch.device = "cpu",
                 progress: bool = True, logger=None, label_config: LabelConfig | None = None,
                 augment_config: AugmentConfig | None = None, dynamics_config: DynamicsConfig | None = None,
                 observation_key: str | tuple[str, ...] = "observation", action_key: str | tuple[str, ...] = "action",
                 next_observation_key: str | tuple[str, ...] | None = None,
                 done_key: str | tuple[str, ...] = ("next", "done"), exclude_key: str | tuple[str, ...] | None = None,
                 **options) -> None:
        unknown = set(options) - _LABEL_OPTIONS - AugmentConfig.option_names() - _MODEL_OPTIONS
        if unknown:
            raise OptionTypeError(f"CCILAugment got unknown option(s) {sorted(unknown)}; options are the fields of "
                                  f"LabelConfig, AugmentConfig and DynamicsConfig: {sorted(_MODEL_OPTIONS)} for "
                                  f"the model, {sorted(AugmentConfig.option_names() | _LABEL_OPTIONS)} for labels.")
        if not isinstance(device, (str, torch.device)):
            raise OptionTypeError(f"device must be a string such as 'cpu' or 'cuda', or a torch.device, got "
                                  f"{device!r}.")
        seed = check_seed("seed", seed)
        check_bool("progress", progress)
        self.label_config = label_config or LabelConfig(technique, solver, epsilon, num_labels, delta,
                                                        **_pick(options, _LABEL_OPTIONS))
        self.augment_config = augment_config or AugmentConfig(**_pick(options, AugmentConfig.option_names()))
        self.augment_config.check_with(self.label_config)
        self._model_options = sorted(_pick(options, _MODEL_OPTIONS))  # the names given, for options()
        self.dynamics_config = dynamics_config or DynamicsConfig(device=str(device), seed=seed, progress=progress,
                                                                 **_pick(options, _MODEL_OPTIONS))
        if next_observation_key is None:  # TorchRL's convention: the next step's value under "next"
            nested = isinstance(observation_key, tuple) and all(isinstance(x, str) for x in observation_key)
            next_observation_key = ("next", *(observation_key if nested else (observation_key,)))
        keys = TransitionKeys(observation_key, action_key, next_observation_key, done_key, exclude_key)
        super().__init__(in_keys=[keys.observation, keys.action], out_keys=[keys.observation, keys.action])
        self.keys = keys
        dynamics, self._candidates = resolve_dynamics(dynamics, candidates, keys)
        self.device = torch.device(self.dynamics_config.device)  # one device for the model and the labels
        self.logger = logger
        self.dynamics = dynamics.to(self.device) if dynamics is not None else None
        self.selection: SelectionResult | None = None  # dynamics="select": every candidate's numbers
        self.report: DynamicsReport | None = None
        self.counts, self.label_summary = LabelCounts(), LabelSummary()
        self._cache: LabelCache | None = None
        self._columns_blocked: str | None = None  # set by fit: the buffer whose metadata [B, 1 + k] cannot carry
        self._foreign_space: str | None = None  # set by fit: the buffer's own transforms that change what CCIL reads
        self._tally = SampleTally(self.device)  # the transform path's counts
        self._generator = torch.Generator(device=self.device).manual_seed(self.seed)

    def options(self) -> dict:
        """This augmenter's constructor arguments, as now set: ``CCILAugment(**aug.options())`` followed by
        ``load_state_dict(aug.state_dict())`` rebuilds the fitted augmenter in another process with no pickle (what
        ``torchrl_ccil.distributed`` ships to its workers). A user-given dynamics module is not among them.

        Examples:
            >>> aug = CCILAugment("disturbed_action", epsilon=0.5, seeding="chunk", progress=False)
            >>> twin = CCILAugment(**aug.options())
            >>> twin.options() == aug.options()
            True
        """
        k, dyn = self.keys, self.dynamics_config
        out = {name: getattr(self.label_config, name) for name in sorted(_LABEL_OPTIONS)}
        out |= {f.name: getattr(self.augment_config, f.name) for f in dataclasses.fields(AugmentConfig)
                if not (f.name == "state_bounds" and self.augment_config.state_bounds is None)}  # unset: as before
        out |= {name: getattr(dyn, name) for name in self._model_options}
        out |= {"seed": dyn.seed, "device": str(self.device), "progress": dyn.progress,
                "observation_key": k.observation, "action_key": k.action, "next_observation_key": k.next_observation,
                "done_key": k.done}
        return out | ({"exclude_key": k.exclude} if k.exclude is not None else {})

    def set_keys(self, **keys) -> CCILAugment:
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

    # ------------------------------------------------------------------ fit
    def fit(self, rb) -> CCILAugment:
        """Train the dynamics model on ``rb``'s expert transitions (or, if a model was passed in, measure its ε and
        local Lipschitz constants on them: :meth:`calibrate`) and return ``self``."""
        what, silent = unsplittable_layout(rb) if self.layout == "columns" else (None, False)
        self._columns_blocked = what if silent else None  # sampling such a storage refuses (forward)
        diagnostics.warn_columns_layout(what)
        keys = (self.keys.observation, self.keys.action, self.keys.next_observation)
        self._foreign_space = changed_by_transforms(rb, keys, ignore=lambda t: isinstance(t, CCILAugment))
        diagnostics.warn_foreign_transforms(self._foreign_space)
        if self.dynamics is not None:
            self.calibrate(rb)  # a given model: measured (and its labels cached) on rb
        else:
            if self._candidates is not None:
                self.selection = select_dynamics(rb, self._candidates, technique=self.label_config.technique,
                                                 base=self.dynamics_config, keys=self.keys, progress=self.progress)
                self.dynamics, self.report = self.selection.model, self.selection.report
            else:
                self.dynamics, self.report = fit_dynamics(rb, self.dynamics_config, logger=self.logger,
                                                          keys=self.keys)
            if self.cache_labels:
                self.build_label_cache(rb)
        diagnostics.warn_model(self.report)
        return self

    def calibrate(self, rb) -> CCILAugment:
        """Measure the current model's ε and local constants on ``rb`` (cached in ``report``)."""
        if self.dynamics is None:
            raise RuntimeError("no dynamics model to calibrate: pass dynamics=... or call fit(rb).")
        self._cache = None  # a new model invalidates cached labels
        _, rows = next(iter_storage_chunks(rb, 64)) if not isinstance(rb, TensorDictBase) else (0, rb[:64])
        rows = validate_transitions(rows, where="the data passed to fit", keys=self.keys)
        check_dynamics_module(self.dynamics, rows, self.keys, self.device)
        self.report = measure_dynamics(self.dynamics, rb, lipschitz_rows=self.dynamics_config.lipschitz_rows,
                                       chunk_size=self.chunk_size, seed=self.seed, device=self.device, keys=self.keys)
        if self.cache_labels:
            self.build_label_cache(rb)
        return self

    def build_label_cache(self, rb) -> CCILAugment:
        """Solve every row of ``rb`` once and keep the results for the transform path (backtrack labels are a
        function of their row). A sampled row is checked against the cached one (bit-identical observation and
        action); a batch with a changed, new or index-less row is solved afresh. About ``4·(2·obs_dim +
        action_dim + 5)`` bytes per row on ``device``."""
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

    # ------------------------------------------------------------------ labelling
    def _ready(self) -> BoundConstants:
        if self.dynamics is None or self.report is None:
            raise RuntimeError("CCILAugment is not fitted: call aug.fit(rb) first (it trains a dynamics model, or "
                               "measures the one you passed) before generate() or sampling.")
        return BoundConstants.from_report(self.report, self.label_config.bound_percentile)

    def _validated(self, rows: TensorDictBase, where: str, *, require_next: bool = False) -> TensorDictBase:
        """The keys labelling reads, checked before any work, on every path (sampled, cached, offline,
        distributed). ``require_next``: the caller also writes the rows' next observation."""
        if not isinstance(rows, TensorDictBase):
            raise TransitionError(f"{where}: expected a TensorDict of transitions, got {type(rows).__name__}.")
        k = self.keys
        require_next = require_next or self.label_config.technique == "disturbed_action"
        present = set(rows.keys(include_nested=True, leaves_only=True))
        keys = [k.observation, k.action] + ([k.next_observation] if require_next or k.next_observation in present
                                            else [])
        # the step counters travel with the selection (episode boundaries are checked too); labels are refused
        keys += [key for key in (STEP_COUNT_KEY, NEXT_STEP_COUNT_KEY, CORRECTIVE_KEY) if key in present]
        return validate_transitions(
            rows.select(*(key for key in keys if key in present)).clone(False), require_next=require_next,
            obs_dim=getattr(self.dynamics, "obs_dim", None), action_dim=getattr(self.dynamics, "action_dim", None),
            where=where, keys=k)

    def _label_rows(self, rows: TensorDictBase, sel: TensorDictBase, offset: int | None,
                    generator: torch.Generator, draws: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Candidate labels of ``rows`` (validated as ``sel``) as solver tensors, and their fate tally."""
        constants, k, n = self._ready(), self.keys, rows.batch_size[0]
        config = self.augment_config.solving(self.label_config, self.report)
        sel = sel.to(self.device)
        source = (torch.arange(offset, offset + n, device=self.device) if offset is not None
                  else torch.full((n,), -1, dtype=torch.int64, device=self.device))
        obs, act = sel.get(k.observation), sel.get(k.action)
        was_training = self.dynamics.training
        if was_training:  # eval() walks every submodule: skip it on the hot path when already in eval
            self.dynamics.eval()
        try:
            return label_tensors(
                as_residual_function(self.dynamics, k), obs, act,
                sel.get(k.next_observation) if config.technique == "disturbed_action" else None, config, constants,
                usable=usable_rows(rows, k).to(self.device), trusted=self._trusted_rows(obs, act),
                source_index=source, draws=draws, generator=generator, action_bounds=self.action_bounds,
                state_bounds=self.state_bounds)
        finally:
            if was_training:
                self.dynamics.train(True)

    @torch.no_grad()
    def _trusted_rows(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """Rows outside the discontinuities found by a slack model (``None``: all rows)."""
        reg = getattr(self.report, "regularizer", None)
        if self.slack_threshold is None or not isinstance(reg, LearnedSlack) or not isinstance(self.dynamics,
                                                                                                 DynamicsModel):
            return None
        trust = reg.trust(self.dynamics.residual_net.normalize_input(obs, action))
        return None if trust is None else trust >= self.slack_threshold

    def _beyond_data(self, action: torch.Tensor) -> torch.Tensor:
        """Disturbed-action labels whose action lies outside the fitted data's action range."""
        span = getattr(self.report, "action_range", None)
        if self.label_config.technique != "disturbed_action" or not span:
            return torch.zeros(action.shape[0], dtype=torch.bool, device=action.device)
        low, high = (torch.tensor(b, dtype=action.dtype, device=action.device) for b in span)
        return ((action < low) | (action > high)).any(-1)

    # ------------------------------------------------------------------ state: the model's tensors, and (torch's
    # extra-state hook) all else fit produced, as tensors, numbers and strings: torch.load(weights_only=True) reads it
    def get_extra_state(self) -> dict:
        state = {"version": 1, "generator": self._generator.get_state(), "counts": self.counts.to_dict(),
                 "label_summary": self.label_summary.to_dict(), **self._tally.state(),
                 "columns_blocked": self._columns_blocked or "", "foreign_space": self._foreign_space or ""}
        if model_spec(self.dynamics) is not None:
            state["model"] = model_spec(self.dynamics)
        if self.report is not None:
            state |= report_state(self.report)
        if self._cache is not None:
            state["label_cache"] = self._cache.state()
        return state

    def set_extra_state(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("version") != 1:
            raise OptionError("not a CCILAugment state (or one from another version of torchrl_ccil).")
        self._generator.set_state(state["generator"])
        self.counts = LabelCounts(**state["counts"])
        self.label_summary = LabelSummary(**state.get("label_summary", {}))  # absent in states saved before it
        self._tally.load_state(state)
        self._columns_blocked = state.get("columns_blocked") or None  # absent in states saved before it
        self._foreign_space = state.get("foreign_space") or None
        self.report = report_from_state(state, self.device) if state.get("report") is not None else None
        self._cache = LabelCache.from_state(state["label_cache"], self.device) if "label_cache" in state else None
        if self.dynamics is not None:
            self.dynamics.eval()

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs) -> None:
        # an unfitted augmenter rebuilds the fitted model's architecture before torch loads its tensors
        extra = state_dict.get(prefix + "_extra_state")
        if self.dynamics is None and isinstance(extra, dict) and "model" in extra:
            self.dynamics = build_model(extra["model"], self.keys).to(self.device)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    # ------------------------------------------------------------------ sample time
    @property
    def sample_counts(self) -> LabelCounts:
        """Counts over every batch labelled by the transform path since the last reset."""
        return self._tally.counts

    @property
    def sample_summary(self) -> LabelSummary:
        """:attr:`label_summary` over every label the transform path accepted since the last reset."""
        return self._tally.summary

    def reset_sample_counts(self) -> None:
        """Zero :attr:`sample_counts` and :attr:`sample_summary`."""
        self._tally.reset()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``[B] -> [B, 1 + label_ratio]`` (``"columns"``), or ``[B]`` with its labels under ``"ccil_labels"``."""
        check_sample_batch(tensordict, self, columns=self.layout == "columns", foreign_space=self._foreign_space,
                           fit_blocked=self._columns_blocked, ignore=lambda t: isinstance(t, CCILAugment))
        k, b = self.label_ratio, tensordict.batch_size[0]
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
            parts = [self._label_rows(tensordict[lo: lo + rows_per_chunk], sel[lo: lo + rows_per_chunk], None,
                                      self._generator, k) for lo in range(0, b, rows_per_chunk)]
            labels = {key: torch.cat([p[0][key] for p in parts], 0) for key in parts[0][0]}
            tally = sum(p[1] for p in parts)
        if labels["observation"].device != tensordict.device and tensordict.device is not None:
            labels = {key: v.to(tensordict.device) for key, v in labels.items()}
        labels, tally = reject_unrepresentable(labels, dtypes_of(tensordict, self.keys), tally)
        self._tally.add(labels, tally, self._beyond_data(labels["action"]))
        out = sampled_columns(tensordict, labels, k, constants.epsilon, self.keys)
        if self.layout == "columns":
            return out
        # beside: the sampled rows stay as they were; only the label columns, in the label layout
        kept = [key for key in (self.keys.observation, self.keys.action, self.keys.next_observation)
                if key in out.keys(True)]
        tensordict.set(CCIL_LABELS_KEY, out[:, 1:].select(*kept, CORRECTIVE_KEY, CCIL_KEY))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # writing to the buffer stores the expert data untouched

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("CCILAugment is a replay-buffer transform (rb.append_transform(aug)), not an env one.")

    def __repr__(self) -> str:
        c = self.label_config
        return (f"{type(self).__name__}(technique={c.technique!r}, solver={c.solver!r}, epsilon={c.epsilon}, "
                f"num_labels={c.num_labels}, delta={c.delta}, label_ratio={self.label_ratio}, layout={self.layout!r}, "
                f"fitted={self.report is not None})")


# options read as attributes (aug.layout, aug.seed, ...): read-only views of the configs, where each is held once
for _cfg, _name in [("augment_config", n) for n in AugmentConfig.option_names()] + [("dynamics_config", "seed"),
                                                                                     ("dynamics_config", "progress")]:
    setattr(CCILAugment, _name, property(lambda self, c=_cfg, n=_name: getattr(getattr(self, c), n),
                                         doc=f"``{_cfg}.{_name}`` (read-only)"))
