"""Offline labelling over a storage: the chunk grid, row ranges that partition it, chunk seeds, and the room
an output buffer must have.

``CCILAugment.generate``/``write_labels`` solve a storage a chunk at a time on a fixed grid of
``rows_per_chunk`` rows; any partition into grid-aligned ranges (one worker each) gives, concatenated, the labels
of the whole-storage call, bit for bit, when each chunk draws its noise from its own seed (``seeding="chunk"``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from ..data.transitions import check_done_rows, iter_storage_chunks, num_transitions, storage_of
from ..progress import progress as progress_bar
from ..validation import OptionError, OptionTypeError, check_bool, check_int, check_seed
from . import diagnostics
from .assemble import expert_rows
from .bounds import BoundConstants
from .generate import LabelCounts, LabelSummary, label_tensordict
from .layout import CCIL_KEY, CCIL_MASK_KEY, dtypes_of, reject_unrepresentable

__all__ = ["OfflineLabelling", "check_room", "check_row_range", "chunk_seed", "label_buffer_for", "row_ranges"]


def chunk_seed(seed: int, first_row: int) -> int:
    """The seed of the label chunk starting at storage row ``first_row`` (``seeding="chunk"``).

    SplitMix64 of the pair, so neighbouring chunks get unrelated generator states (torch's
    CPU generator is a Mersenne Twister, whose streams from nearby integer seeds are
    correlated at first); a pure function of its arguments, whoever computes it.

    >>> chunk_seed(0, 0) == chunk_seed(0, 0) != chunk_seed(0, 65536)
    True
    """
    mask = (1 << 64) - 1
    z = (seed * 0x9E3779B97F4A7C15 + first_row + 1) & mask
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
    return (z ^ (z >> 31)) & ((1 << 63) - 1)


def row_ranges(total: int, rows_per_chunk: int, parts: int) -> list[slice]:
    """At most ``parts`` contiguous ranges on the chunk grid covering ``total`` rows once, in order.

    >>> row_ranges(1000, 256, 3)
    [slice(0, 256, None), slice(256, 512, None), slice(512, 1000, None)]
    """
    n_chunks = -(-total // rows_per_chunk)
    bounds = [min(total, (n_chunks * i // parts) * rows_per_chunk) for i in range(parts + 1)]
    bounds[-1] = total
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def check_row_range(rows, total: int, rows_per_chunk: int, needs_chunk_seeds: bool) -> tuple[int, int]:
    """``(start, stop)`` of ``rows`` (``None``: the whole storage), refused off the chunk grid or, where the noise
    of a chunk depends on every chunk before it (``needs_chunk_seeds``), anything but the whole storage."""
    if rows is None:
        return 0, total
    if not isinstance(rows, slice) or rows.step not in (None, 1):
        raise OptionTypeError(f"rows must be a slice(start, stop) of storage rows, got {rows!r}.")
    start, stop = rows.start or 0, total if rows.stop is None else rows.stop
    if not 0 <= start < stop <= total:
        raise OptionError(f"rows={rows!r} is not a non-empty range inside the storage's {total} rows.")
    for name, v in (("start", start), ("stop", stop)):
        if v % rows_per_chunk and v != total:
            raise OptionError(
                f"rows={rows!r}: {name}={v} is not on the label chunk grid ({rows_per_chunk} rows: chunk_size // "
                f"labels per row) nor the storage end ({total}). Labels are solved a chunk at a time, and a "
                f"chunk of another size can differ in the last bits (BLAS results depend on the batch's "
                f"size): use aug.row_ranges(rb, parts) for a partition that reproduces the whole-storage call."
            )
    if (start, stop) != (0, total) and needs_chunk_seeds:
        raise OptionError(
            "disturbed_action labels of a row range need seeding='chunk' (CCILAugment(..., seeding='chunk')): "
            "with the default 'stream' the noise of a chunk depends on every chunk before it."
        )
    return start, stop


def label_buffer_for(source, rows: int, batch_size: int | None) -> TensorDictReplayBuffer:
    """A new buffer of ``rows`` rows on the same kind of storage as ``source`` (memmap stays memmap)."""
    kind = LazyMemmapStorage if isinstance(source, LazyMemmapStorage) else LazyTensorStorage
    return TensorDictReplayBuffer(storage=kind(rows), batch_size=batch_size or 256)


def check_room(source, target, most: int, what: str) -> None:
    """Refuse an output storage that would overwrite rows: the source itself, or one without room for ``most``
    more (``what``: how the count is made, for the message)."""
    if target is source:
        raise OptionError(
            "write_labels(rb, out): out is rb's own storage; the labels would overwrite the rows they are solved "
            "from once it is full. Write into another buffer (out=None makes one of the same kind), then extend "
            "or sample from both.")
    capacity = getattr(target, "max_size", None)
    if isinstance(capacity, int):
        filled = num_transitions(target)
        if filled + most > capacity:
            raise OptionError(
                f"write_labels: out has room for {capacity - filled} more rows (capacity {capacity}, {filled} "
                f"filled) and this call may write {most} ({what}); a full storage overwrites its oldest rows, "
                f"which would drop data silently. Give out a capacity of at least {filled + most}, or pass "
                f"out=None to get a buffer of the right size.")


class OfflineLabelling:
    """``generate`` / ``write_labels`` / ``row_ranges``: labelling a whole storage, chunk by chunk, for an augmenter.

    A mixin of :class:`~torchrl_ccil.CCILAugment`, which provides what it reads: ``label_config``, ``keys``,
    ``report``, ``seed``, ``seeding``, ``chunk_size``, ``device``, ``progress``, ``action_bounds``, and
    ``_ready()`` (the bound's constants, or the not-fitted error), ``_validated(rows, where)`` (the rows'
    checks), ``_label_rows(rows, sel, offset, generator, draws)`` (the solve) and ``_beyond_data(action)``.
    """

    @property
    def labels_per_row(self) -> int:
        """Labels :meth:`generate`/:meth:`write_labels` make from one storage row (``num_labels`` or 1)."""
        return self.label_config.num_labels if self.label_config.technique == "disturbed_action" else 1

    @property
    def rows_per_chunk(self) -> int:
        """Storage rows solved per chunk by :meth:`generate`/:meth:`write_labels` (the grain of ``rows=``)."""
        return max(1, self.chunk_size // self.labels_per_row)

    def row_ranges(self, rb, parts: int) -> list[slice]:
        """Split the storage into at most ``parts`` contiguous, chunk-aligned row ranges: each a valid ``rows=``
        for :meth:`generate`/:meth:`write_labels`, together every row once, in order (with ``seeding="chunk"`` or
        backtrack labels, their labels concatenated are those of the whole-storage call).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.data import TensorDictReplayBuffer, LazyTensorStorage
            >>> from torchrl_ccil import CCILAugment
            >>> s = torch.randn(1000, 3); a = torch.randn(1000, 1)
            >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
            >>> _ = rb.extend(TensorDict(observation=s, action=a, batch_size=[1000],
            ...                          next=TensorDict(observation=s + 0.05 * a, batch_size=[1000])))
            >>> aug = CCILAugment(chunk_size=256, hidden_sizes=(16,), epochs=1, progress=False)
            >>> aug.row_ranges(rb, 3)
            [slice(0, 256, None), slice(256, 512, None), slice(512, 1000, None)]
        """
        return row_ranges(num_transitions(storage_of(rb)), self.rows_per_chunk, check_int("parts", parts, minimum=1))

    def _row_range(self, rows, total: int) -> tuple[int, int]:
        stream = self.seeding == "stream" and self.label_config.technique == "disturbed_action"
        return check_row_range(rows, total, self.rows_per_chunk, needs_chunk_seeds=stream)

    def _iter_labels(self, rb, seed: int | None, progress: bool | None, rows: slice | None = None,
                     index_offset: int = 0, require_next: bool = False):
        """Yield ``(offset, raw rows, accepted labels)`` chunk by chunk over the storage (or ``rows``);
        ``index_offset`` shifts ``source_index`` and the chunk seeds (a shard labels its rows under their global
        indices); ``require_next``: every row must carry a valid next observation (the caller writes it)."""
        storage = storage_of(rb)
        seed = self.seed if seed is None else check_seed("seed", seed)
        index_offset = check_int("index_offset", index_offset, minimum=0)
        self._ready()
        gen = torch.Generator(device=self.device).manual_seed(seed)
        start, stop = self._row_range(rows, num_transitions(storage))
        show = self.progress if progress is None else progress
        bar = progress_bar(total=stop - start, desc="ccil labels", unit="row",
                           enabled=show and stop - start > self.rows_per_chunk)
        self.counts, self.label_summary = LabelCounts(), LabelSummary()
        try:
            for offset, chunk in iter_storage_chunks(storage, self.rows_per_chunk, start=start, stop=stop):
                offset += index_offset
                if self.seeding == "chunk":
                    gen = torch.Generator(device=self.device).manual_seed(chunk_seed(seed, offset))
                where = f"replay buffer rows {offset}..{offset + chunk.batch_size[0] - 1}"
                sel = self._validated(chunk, where, require_next=require_next)
                check_done_rows(chunk, where, self.keys)  # storage order: a row's neighbour is its successor
                t, tally = self._label_rows(chunk, sel, offset, gen, self.labels_per_row)
                dtypes = dtypes_of(chunk, self.keys)  # labels the buffer's dtype cannot hold: counted, never written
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

    def _warn_after_pass(self) -> None:
        """One warning each, after a labelling pass, for labels that are mostly solver error or extrapolate."""
        diagnostics.warn_solver_error(self.label_summary, self.label_config.solver, stacklevel=4)
        diagnostics.warn_beyond_data(self.label_summary, getattr(self.report, "action_range", None),
                                     clipping=self.action_bounds is not None, stacklevel=4)

    def generate(self, rb, *, seed: int | None = None, progress: bool | None = None, rows: slice | None = None,
                 index_offset: int = 0) -> TensorDict:
        """Solve over the whole storage (or the row range ``rows``), chunk by chunk; return the accepted labels.

        A TensorDict ``[M]`` with ``observation``, ``action``, ``("next", "observation")``, ``is_corrective`` and
        under ``"ccil"``: ``distance`` ``‖s_G − s_t‖``, ``residual``, ``bound`` (Thm C.1 / C.2), ``converged``,
        ``source_index`` (the storage row each label was made from), ``iterations`` and ``valid`` (the mask key
        ``BCLoss`` reads). ``self.counts`` then holds the fates (generated / accepted / rejected / unconverged /
        nonfinite / unusable / discontinuous ...), ``self.label_summary`` the accepted labels' mean offset and
        residual. The same ``seed`` (default: the constructor's) gives the same labels. ``rows=slice(a, b)``: only
        those storage rows, on the chunk grid (:meth:`row_ranges`); ``index_offset``: the global index of this
        storage's first row when it is one shard of a larger dataset.
        """
        parts = [labels for _, _, labels in self._iter_labels(rb, seed, progress, rows, index_offset)]
        self._warn_after_pass()
        return torch.cat(parts, 0)

    def diagnose(self, rb, *, ground_truth=None, max_source_rows: int = 200_000, max_labels: int = 20_000,
                 seed: int = 0):
        """Will CCIL help here? The signals the results table measured to matter, each judged by its threshold
        (:func:`torchrl_ccil.labels.diagnosis.diagnose`): ``print(aug.diagnose(rb))``, ``.plot(path)``."""
        from .diagnosis import diagnose

        return diagnose(self, rb, ground_truth=ground_truth, max_source_rows=max_source_rows,
                        max_labels=max_labels, seed=seed)

    def write_labels(self, rb, out=None, *, include_expert: bool = False, seed: int | None = None,
                     progress: bool | None = None, rows: slice | None = None, index_offset: int = 0):
        """Offline augmentation: write accepted labels (and optionally the expert rows) into a buffer; returns it.

        ``out`` defaults to a new ``TensorDictReplayBuffer`` on the same kind of storage as ``rb`` (memmap stays
        memmap). With ``include_expert=True`` it holds one fixed augmented dataset: expert rows
        (``is_corrective=False``, bit-identical) then their labels, chunk by chunk. Rows without a real next state
        (D4RL's zeroed ``done`` rows, counted ``unusable``) are left out of both parts; ``exclude_key`` rows are
        expert rows with no labels. A given ``out`` must have room for every row this call may write and must not
        be ``rb`` itself (a full TorchRL storage overwrites its oldest rows): both are refused before any write.
        """
        storage = storage_of(rb)
        check_bool("include_expert", include_expert)
        start, stop = self._row_range(rows, num_transitions(storage))
        most = (stop - start) * (self.labels_per_row + int(include_expert))
        if out is None:
            out = label_buffer_for(storage, most, getattr(rb, "_batch_size", None))
        else:
            expert = " + the expert row" if include_expert else ""
            check_room(storage, storage_of(out), most, f"{stop - start} rows × ({self.labels_per_row} labels{expert})")
        for offset, chunk, labels in self._iter_labels(rb, seed, progress, rows, index_offset,
                                                       require_next=include_expert):
            if include_expert:
                bound_eps = BoundConstants.from_report(self.report, self.label_config.bound_percentile).epsilon
                block = expert_rows(chunk, offset, bound_eps, self.keys, set(labels.get(CCIL_KEY).keys()))
                block = torch.cat([block, labels.to(block.device)], 0) if labels.shape[0] else block
                if block.shape[0]:  # a chunk of only D4RL-zeroed rows writes nothing
                    out.extend(block)
            elif labels.shape[0]:
                out.extend(labels)
        self._warn_after_pass()
        return out
