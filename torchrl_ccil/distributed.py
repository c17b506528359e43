"""CCIL beyond one machine: labels written by Ray workers, augmented sampling served by Ray.

Label generation is batch inference of a fitted model over row ranges, so the unit of work
is a chunk-aligned range of storage rows (:meth:`CCILAugment.row_ranges`). With
``seeding="chunk"`` (or backtrack labels, which draw no noise) a range's labels depend on
nothing but the range, so any number of workers gives the single-process labels bit for bit.

- :func:`write_labels_distributed`: N Ray actors, each holding the fitted augmenter (shipped
  as ``options()`` + ``state_dict()``, rebuilt once per actor), label ranges of a memmap
  storage every worker can read (one ``LazyMemmapStorage`` / ``TensorDict.memmap`` folder, or
  several shard folders) and write one output part per range. A part is written into a
  temporary folder and renamed when complete, so it is whole or absent; the manifest lists
  every part. A worker that dies is restarted by Ray and its range rerun (``max_restarts`` /
  ``max_task_retries``: Ray's own fault tolerance, no scheduler of ours); a rerun of a finished
  range finds its part and writes nothing twice. :class:`LabelShards` opens the result as one
  TorchRL buffer with the single-process layout (``source_index`` global).
- :func:`remote_augmented_buffer`: a ``RayReplayBuffer`` whose transform is the augmenter,
  rebuilt inside the buffer's actor: ``sample()`` in the training process gets the batches
  of the local ``rb.append_transform(aug)`` path.

Needs the ``distributed`` extra (``pip install "torchrl_ccil[distributed]"``, i.e. ``ray``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import shutil
import time
import uuid
import warnings
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer, TensorStorage

from .augment import CCILAugment
from .data.cache import atomic_write_json
from .data.transitions import storage_of
from .dynamics.model import DynamicsModel
from .labels.diagnostics import SolverErrorWarning, warn_solver_error
from .labels.generate import LabelCounts, LabelSummary
from .progress import progress as progress_bar
from .validation import OptionError, OptionTypeError, check_bool, check_float, check_int, check_seed


def _ray():
    """Ray, imported when first needed: this module (and its doctests) import without the extra."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            "torchrl_ccil.distributed needs Ray: pip install 'torchrl_ccil[distributed]' (or pip install ray)."
        ) from err
    return ray

__all__ = ["AugmenterSpec", "LabelShards", "StorageSource", "remote_augmented_buffer", "write_labels_distributed"]

MANIFEST = "manifest.json"
PART_META = "part.json"


@dataclasses.dataclass(frozen=True)
class AugmenterSpec:
    """A fitted :class:`CCILAugment` as plain data: constructor options and state dict.

    What crosses process boundaries instead of a pickle of the object; :meth:`build` gives an
    augmenter whose labels equal the original's bit for bit.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer, LazyTensorStorage
        >>> s = torch.randn(256, 3); a = torch.randn(256, 1)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(256))
        >>> _ = rb.extend(TensorDict(observation=s, action=a, batch_size=[256],
        ...                          next=TensorDict(observation=s + 0.05 * a, batch_size=[256])))
        >>> aug = CCILAugment(hidden_sizes=(16,), epochs=1, progress=False).fit(rb)
        >>> twin = AugmenterSpec.from_augmenter(aug).build()
        >>> torch.equal(twin.generate(rb)["observation"], aug.generate(rb)["observation"])
        True
    """

    options: dict
    state: dict

    @classmethod
    def from_augmenter(cls, aug: CCILAugment) -> AugmenterSpec:
        if not isinstance(aug, CCILAugment):
            raise OptionTypeError(f"expected a CCILAugment, got {type(aug).__name__}.")
        if aug.report is None:
            raise OptionError("the augmenter is not fitted: call aug.fit(rb) before shipping it to workers.")
        if not isinstance(aug.dynamics, DynamicsModel):
            raise OptionError(
                "only augmenters with torchrl_ccil's own dynamics model can be rebuilt from their state dict; "
                f"this one holds a {type(aug.dynamics).__name__}. Fit with dynamics=None (the default)."
            )
        state = {k: (v.detach().cpu() if torch.is_tensor(v) else v) for k, v in aug.state_dict().items()}
        return cls(options=aug.options(), state=state)

    def build(self, device: str | None = None) -> CCILAugment:
        """The augmenter, on ``device`` (default: the original's), progress bars off."""
        opts = {**self.options, "progress": False}
        if device is not None:
            opts["device"] = device
        aug = CCILAugment(**opts)
        aug.load_state_dict(self.state)
        return aug

    def fingerprint(self) -> str:
        """A hash of what the offline labels depend on: options, model, report, slack model, cache.

        Counters and the sampling transform's generator are left out (they change with use and
        never enter ``write_labels``), so parts written by another augmenter are never mixed in
        while a resumed run of the same one is recognised.
        """
        volatile = ("counts", "sample_generated", "sample_tally", "generator")
        state = {k: ({kk: vv for kk, vv in v.items() if kk not in volatile} if k.endswith("_extra_state") else v)
                 for k, v in self.state.items()}
        buf = io.BytesIO()
        torch.save(state, buf)
        h = hashlib.sha256(json.dumps(self.options, sort_keys=True, default=str).encode())
        h.update(buf.getvalue())
        return h.hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class StorageSource:
    """Memmap folders every worker can read, as one dataset: ``paths[i]`` holds ``lengths[i]`` rows.

    Rows are numbered globally across the shards, in order (``source_index`` of a label made
    from row ``r`` of shard ``i`` is ``sum(lengths[:i]) + r``).
    """

    paths: tuple[str, ...]
    lengths: tuple[int, ...]
    ndim: int = 1

    @classmethod
    def of(cls, source) -> StorageSource:
        """From a buffer or ``LazyMemmapStorage`` (its scratch folder), a folder, or a list of folders."""
        if isinstance(source, StorageSource):
            return source
        if isinstance(source, (str, os.PathLike)):
            source = [source]
        if isinstance(source, Sequence) and not isinstance(source, str):
            wrong = [p for p in source if not isinstance(p, (str, os.PathLike))]
            if wrong:
                raise OptionTypeError(f"a list of sources holds shard folders (paths), got {type(wrong[0]).__name__} "
                                      f"{wrong[0]!r}; pass a LazyMemmapStorage, its buffer, a folder or folders.")
            paths = [Path(p) for p in source]
            if not paths:
                raise OptionError("no shard folders given.")
            lengths = []
            for p in paths:
                if not (p / "meta.json").exists():
                    raise OptionError(f"{p} is not a memmap TensorDict folder (no meta.json): write shards with "
                                      f"TensorDict.memmap(path) or a LazyMemmapStorage(scratch_dir=path).")
                lengths.append(TensorDict.load_memmap(p).batch_size[0])
            return cls(tuple(str(p.resolve()) for p in paths), tuple(lengths))
        storage = storage_of(source)
        if not isinstance(storage, LazyMemmapStorage):
            raise OptionError(
                f"workers read the storage from disk: give a LazyMemmapStorage (with a scratch_dir every worker "
                f"can see), its folder, or shard folders; got a {type(storage).__name__}. Write an in-memory "
                f"buffer with TensorDict.memmap(path) first."
            )
        if len(storage) == 0:
            raise OptionError("the replay buffer is empty: extend it with expert transitions before labelling.")
        prefix = getattr(storage._storage, "_memmap_prefix", None)  # where LazyMemmapStorage wrote its files
        if prefix is None:
            raise OptionError("this LazyMemmapStorage has no folder on disk; build it with scratch_dir=<path>.")
        return cls((str(Path(prefix).resolve()),), (len(storage),), storage.ndim)

    @property
    def offsets(self) -> list[int]:
        out, acc = [], 0
        for n in self.lengths:
            out.append(acc)
            acc += n
        return out

    def open(self, i: int) -> TensorStorage:
        """Shard ``i`` as a read-only TorchRL storage over its memmap files (nothing is loaded)."""
        td = TensorDict.load_memmap(self.paths[i])[: self.lengths[i]]
        return TensorStorage(td, ndim=self.ndim)


def _part_dir(root: Path, part: int) -> Path:
    return root / "parts" / f"part-{part:06d}"


class _LabelWorker:
    """A Ray actor: the fitted augmenter, rebuilt once, labelling one range per call."""

    def __init__(self, spec: AugmenterSpec, source: StorageSource, threads: int = 1) -> None:
        torch.set_num_threads(threads)
        self.aug = spec.build()
        self.source = source
        self.fingerprint = spec.fingerprint()

    def label(self, unit: dict) -> dict:
        root = Path(unit["root"])
        final = _part_dir(root, unit["part"])
        if (final / PART_META).exists():  # a retry of a range whose part was already written
            return json.loads((final / PART_META).read_text())
        tmp = final.with_name(f".tmp-{final.name}-{uuid.uuid4().hex[:8]}")
        t0 = time.perf_counter()
        storage = self.source.open(unit["shard"])
        cap = (unit["stop"] - unit["start"]) * (self.aug.labels_per_row + int(unit["include_expert"]))
        out = TensorDictReplayBuffer(storage=LazyMemmapStorage(cap, scratch_dir=tmp / "data", existsok=True))
        with warnings.catch_warnings():  # judged once over every range, by the caller
            warnings.simplefilter("ignore", SolverErrorWarning)
            self.aug.write_labels(storage, out, include_expert=unit["include_expert"], seed=unit["seed"],
                                  progress=False, rows=slice(unit["start"], unit["stop"]),
                                  index_offset=unit["index_offset"])
        kill = root / f".kill-part-{unit['part']:06d}"
        if kill.exists():  # testing hook (_kill_parts): die once mid-range, before the part is complete
            kill.unlink()
            os._exit(1)
        meta = {key: unit[key] for key in ("part", "shard", "start", "stop", "index_offset")}
        meta.update(rows=len(out), counts=self.aug.counts.to_dict(), label_summary=self.aug.label_summary.to_dict(),
                    fingerprint=self.fingerprint,
                    seconds=time.perf_counter() - t0, worker=os.getpid())
        tmp.mkdir(parents=True, exist_ok=True)
        (tmp / PART_META).write_text(json.dumps(meta))
        try:
            os.rename(tmp, final)  # atomic: the part is whole or absent
        except OSError:  # another attempt finished the same range first: keep its part
            shutil.rmtree(tmp, ignore_errors=True)
            return json.loads((final / PART_META).read_text())
        return meta


class LabelShards:
    """The labels :func:`write_labels_distributed` wrote: a manifest and one part per range.

    ``len()`` is the number of rows written, ``counts`` the fates summed over every part.
    :meth:`open` gives them as one TorchRL buffer, in range order: the rows, keys and
    ``source_index`` of the single-process ``write_labels``.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.exists():
            raise OptionError(f"{self.root} holds no {MANIFEST}: it was not written by write_labels_distributed, or "
                              f"the run did not finish (rerun it with resume=True).")
        self.manifest = json.loads(path.read_text())

    def __len__(self) -> int:
        return int(self.manifest["rows"])

    @property
    def counts(self) -> LabelCounts:
        return LabelCounts(**self.manifest["counts"])

    def parts(self):
        """Yield each part's rows as a memmap TensorDict (nothing loaded), in range order."""
        for meta in self.manifest["parts"]:
            if meta["rows"]:
                yield TensorDict.load_memmap(_part_dir(self.root, meta["part"]) / "data")[: meta["rows"]]

    def open(self, *, batch_size: int | None = None, chunk_size: int = 65536) -> TensorDictReplayBuffer:
        """One ``TensorDictReplayBuffer`` over a memmap of every part, merged once into ``<root>/merged``.

        The merge copies ``chunk_size`` rows at a time (memory stays bounded) and is reused on
        later calls; the parts stay as they are (:meth:`parts` reads them without a copy).
        """
        merged = self.root / "merged"
        done = merged / "complete.json"
        if not (done.exists() and json.loads(done.read_text()) == {"rows": len(self)}):
            shutil.rmtree(merged, ignore_errors=True)
            rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(max(1, len(self)), scratch_dir=merged / "data"))
            for td in self.parts():
                for lo in range(0, td.batch_size[0], chunk_size):
                    rb.extend(td[lo : lo + chunk_size].clone().exclude("index"))
            atomic_write_json(done, {"rows": len(self)})
            storage = rb.storage
        else:
            storage = TensorStorage(TensorDict.load_memmap(merged / "data")[: len(self)])
        return TensorDictReplayBuffer(storage=storage, batch_size=batch_size)


def write_labels_distributed(
    aug: CCILAugment,
    source,
    out_dir: str | os.PathLike,
    *,
    num_workers: int = 2,
    parts_per_worker: int = 4,
    include_expert: bool = False,
    seed: int | None = None,
    resume: bool = True,
    threads_per_worker: int = 1,
    gpus_per_worker: float = 0.0,
    max_retries: int = 3,
    progress: bool = True,
    _kill_parts: Sequence[int] = (),
) -> LabelShards:
    """Write the labels of ``source`` with ``num_workers`` Ray actors; the single-process labels, bit for bit.

    Args:
        aug: a fitted augmenter (``seeding="chunk"`` for ``disturbed_action``; backtrack labels
            need nothing). Rebuilt in each actor from ``options()`` and ``state_dict()``.
        source: a ``LazyMemmapStorage`` (or its buffer) with a ``scratch_dir`` every worker can
            read, its folder, or a list of shard folders (``TensorDict.memmap`` output).
        out_dir: where the parts and the manifest go (a filesystem every worker can write).
        num_workers, parts_per_worker: actors, and ranges per actor (more parts: less work
            lost to a failure, more overhead).
        include_expert, seed: as in :meth:`CCILAugment.write_labels`.
        resume: keep the parts of an earlier run of the same augmenter and seed, label the rest.
        threads_per_worker: torch threads (and Ray CPUs) per actor.
        gpus_per_worker: Ray GPUs per actor; with an augmenter on ``device="cuda"`` each actor
            labels on its GPU (Ray sets ``CUDA_VISIBLE_DEVICES`` per actor).
        max_retries: Ray restarts a dead actor and reruns its range up to this many times.
        progress: a bar over ranges.

    Uses the running Ray instance, or starts a local one (``ray.init(num_cpus=num_workers *
    threads_per_worker)``). Returns the :class:`LabelShards`; ``aug.counts`` is set to their sum.

    Example (a local cluster, two workers, a 4,096-row memmap buffer)::

        rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(4096, scratch_dir="demos"))
        rb.extend(demos)
        aug = CCILAugment("disturbed_action", epsilon=0.1, seeding="chunk", chunk_size=4096).fit(rb)
        shards = write_labels_distributed(aug, rb, "labels", num_workers=2)
        labelled = shards.open(batch_size=256)   # == aug.write_labels(rb), row for row
    """
    num_workers = check_int("num_workers", num_workers, minimum=1)
    parts_per_worker = check_int("parts_per_worker", parts_per_worker, minimum=1)
    threads_per_worker = check_int("threads_per_worker", threads_per_worker, minimum=1)
    gpus_per_worker = check_float("gpus_per_worker", gpus_per_worker, minimum=0.0)
    seed = None if seed is None else check_seed("seed", seed)
    check_bool("include_expert", include_expert)
    if aug.device.type == "cuda" and gpus_per_worker == 0:
        raise OptionError("the augmenter runs on CUDA: give its workers GPUs (gpus_per_worker=1, or a fraction to "
                          "share one), or move it to the CPU (CCILAugment(..., device='cpu')).")
    spec = AugmenterSpec.from_augmenter(aug)
    if aug.label_config.technique == "disturbed_action" and aug.seeding != "chunk":
        raise OptionError(
            "disturbed_action labels written by several workers need seeding='chunk' (CCILAugment(..., "
            "seeding='chunk')): with 'stream' a chunk's noise depends on every chunk before it."
        )
    src = StorageSource.of(source)
    root = Path(out_dir)
    fingerprint = spec.fingerprint()
    plan = json.loads(json.dumps({"source": dataclasses.asdict(src), "fingerprint": fingerprint, "seed": seed,
                                  "include_expert": bool(include_expert)}))  # as read back: lists, not tuples
    root.mkdir(parents=True, exist_ok=True)
    plan_path = root / "plan.json"
    if plan_path.exists() and json.loads(plan_path.read_text()) != plan:
        if not resume:
            raise OptionError(f"{root} holds labels of another run; give an empty out_dir.")
        raise OptionError(f"{root} holds labels of another augmenter, seed or source ({plan_path}); resume=True "
                          f"only finishes the same run. Give an empty out_dir.")
    if not resume:
        shutil.rmtree(root / "parts", ignore_errors=True)
        (root / MANIFEST).unlink(missing_ok=True)
    atomic_write_json(plan_path, plan)
    for stale in (root / "parts").glob(".tmp-*"):  # half-written parts of a killed run
        shutil.rmtree(stale, ignore_errors=True)

    # the work: chunk-aligned ranges of each shard, about parts_per_worker per worker overall
    total = sum(src.lengths)
    units, part = [], 0
    for shard, (n, offset) in enumerate(zip(src.lengths, src.offsets)):
        storage = src.open(shard)
        parts = max(1, round(num_workers * parts_per_worker * n / total))
        for r in aug.row_ranges(storage, parts):
            units.append({"root": str(root.resolve()), "part": part, "shard": shard, "start": r.start, "stop": r.stop,
                          "index_offset": offset, "include_expert": bool(include_expert), "seed": seed})
            part += 1
    done = {}
    for u in units:
        meta_path = _part_dir(root, u["part"]) / PART_META
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            if meta["fingerprint"] == fingerprint and (meta["start"], meta["stop"]) == (u["start"], u["stop"]):
                done[u["part"]] = meta
            else:
                shutil.rmtree(meta_path.parent)
    for p in _kill_parts:
        (root / f".kill-part-{p:06d}").touch()
    todo = [u for u in units if u["part"] not in done]

    if todo:
        ray = _ray()
        from ray.util import ActorPool

        if not ray.is_initialized():
            ray.init(num_cpus=num_workers * threads_per_worker, include_dashboard=False, log_to_driver=False)
        worker_cls = ray.remote(num_cpus=threads_per_worker, num_gpus=gpus_per_worker, max_restarts=max_retries,
                                max_task_retries=max_retries)(_LabelWorker)
        actors = [worker_cls.remote(spec, src, threads_per_worker) for _ in range(min(num_workers, len(todo)))]
        pool = ActorPool(actors)
        bar = progress_bar(total=len(todo), desc="ccil labels (ray)", unit="range", enabled=progress)
        try:
            for meta in pool.map_unordered(lambda actor, unit: actor.label.remote(unit), todo):
                done[meta["part"]] = meta
                bar.update(1)
        except ray.exceptions.RayError as err:
            raise RuntimeError(
                f"a label worker failed more than max_retries={max_retries} times; {len(done)} of {len(units)} "
                f"ranges are written in {root}. Rerun with resume=True to label the rest."
            ) from err
        finally:
            bar.close()
            for actor in actors:
                ray.kill(actor, no_restart=True)

    for stale in (root / "parts").glob(".tmp-*"):  # what workers that died mid-range left (their ranges reran)
        shutil.rmtree(stale, ignore_errors=True)
    metas = [done[u["part"]] for u in units]
    counts = LabelCounts()
    for meta in metas:
        counts += LabelCounts(**meta["counts"])
    atomic_write_json(root / MANIFEST, {**plan, "parts": metas, "rows": sum(m["rows"] for m in metas),
                                        "counts": counts.to_dict()})
    aug.counts = counts
    aug.label_summary = LabelSummary()
    for meta in metas:  # parts written before label summaries existed add nothing
        aug.label_summary += LabelSummary(**meta.get("label_summary", {}))
    warn_solver_error(aug.label_summary, aug.label_config.solver, stacklevel=2)
    return LabelShards(root)


def remote_augmented_buffer(
    aug: CCILAugment,
    storage,
    *,
    batch_size: int,
    remote_config: dict | None = None,
    **buffer_options,
):
    """A ``RayReplayBuffer`` with ``aug`` as its sampling transform, rebuilt inside the buffer's actor.

    ``storage`` is a storage *constructor* (TorchRL ships constructors, not objects, to the
    actor), e.g. ``functools.partial(LazyTensorStorage, 1_000_000)``. ``extend`` from any
    process; ``sample()`` returns the layout of the local ``rb.append_transform(aug)``:
    ``[B, 1 + label_ratio]``, column 0 the expert rows. Call ``shutdown()`` when done.

    Example::

        rb = remote_augmented_buffer(aug, partial(LazyTensorStorage, 100_000), batch_size=256)
        rb.extend(demos)
        batch = rb.sample()        # [256, 2], labelled in the buffer's actor
        rb.shutdown()
    """
    _ray()
    from torchrl.data import RayReplayBuffer

    if not callable(storage):
        raise OptionTypeError("storage must be a constructor, e.g. functools.partial(LazyTensorStorage, 100_000).")
    spec = AugmenterSpec.from_augmenter(aug)
    return RayReplayBuffer(storage=storage, transform_factory=partial(spec.build, "cpu"),
                           replay_buffer_cls=TensorDictReplayBuffer, batch_size=batch_size,
                           remote_config=remote_config or {"num_cpus": 1}, **buffer_options)
