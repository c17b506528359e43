"""Row ranges (any partition = the whole-storage labels, bit for bit) and the Ray paths built on them."""

import importlib.util
from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil import CCILAugment
from torchrl_ccil.augment import chunk_seed
from torchrl_ccil.validation import OptionError

from conftest import linear_transitions

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="ray is not installed: pip install 'torchrl_ccil[distributed]'")


def _same(a, b) -> bool:
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    return a.shape == b.shape and keys_a == keys_b and all(torch.equal(a.get(k), b.get(k)) for k in keys_a)


def _buffer(n, kind, path=None, seed=0):
    td, _, _ = linear_transitions(n=n, d=4, k=2, seed=seed)
    storage = LazyMemmapStorage(n, scratch_dir=path) if kind == "memmap" else LazyTensorStorage(n)
    rb = TensorDictReplayBuffer(storage=storage, batch_size=64)
    rb.extend(td)
    return rb


def _fit(rb, technique="disturbed_action", solver="newton", **kw):
    kw = {"epsilon": 1.0, "num_labels": 3, "delta": 0.05, "hidden_sizes": (32, 32), "epochs": 2, "progress": False,
          "chunk_size": 1500, "seeding": "chunk", **kw}
    return CCILAugment(technique, solver, **kw).fit(rb)


@pytest.mark.parametrize("kind", ["tensor", "memmap"])
@pytest.mark.parametrize("technique,solver", [("disturbed_action", "newton"), ("backtrack", "newton"),
                                              ("disturbed_action", "one_step")])
def test_any_partition_gives_the_whole_storage_labels(tmp_path, kind, technique, solver):
    rb = _buffer(6000, kind, tmp_path / "demos")
    aug = _fit(rb, technique, solver)
    whole = aug.generate(rb)
    whole_counts = aug.counts
    for parts in (2, 3, 5):
        ranges = aug.row_ranges(rb, parts)
        assert ranges[0].start == 0 and ranges[-1].stop == 6000
        assert all(a.stop == b.start for a, b in zip(ranges[:-1], ranges[1:]))
        pieces, generated = [], 0
        for r in reversed(ranges):  # order of computation does not matter either
            pieces.insert(0, aug.generate(rb, rows=r))
            generated += aug.counts.generated
        assert _same(whole, torch.cat(pieces, 0))
        assert generated == whole_counts.generated


def test_chunk_seeding_changes_only_disturbed_labels_and_is_a_pure_function(tmp_path):
    rb = _buffer(3000, "tensor")
    stream = _fit(rb, seeding="stream")
    chunk = CCILAugment(**{**stream.options(), "seeding": "chunk"})
    chunk.load_state_dict(stream.state_dict())
    assert not torch.equal(stream.generate(rb)["action"], chunk.generate(rb)["action"])
    back = _fit(rb, "backtrack", seeding="stream")
    back_chunk = CCILAugment(**{**back.options(), "seeding": "chunk"})
    back_chunk.load_state_dict(back.state_dict())
    assert _same(back.generate(rb), back_chunk.generate(rb))
    assert chunk_seed(0, 500) == chunk_seed(0, 500) != chunk_seed(0, 1000) != chunk_seed(1, 500)
    assert 0 <= chunk_seed(2**40, 10**12) < 2**63


def test_row_range_errors_name_the_fix():
    rb = _buffer(3000, "tensor")
    aug = _fit(rb)  # 1500 // 3 = 500 rows per chunk
    assert aug.rows_per_chunk == 500
    with pytest.raises(OptionError, match="chunk grid"):
        aug.generate(rb, rows=slice(100, 1000))
    with pytest.raises(OptionError, match="inside the storage"):
        aug.generate(rb, rows=slice(0, 4000))
    aug.generate(rb, rows=slice(2500, 3000))  # the storage's end is always a valid stop
    stream = CCILAugment(**{**aug.options(), "seeding": "stream"})
    stream.load_state_dict(aug.state_dict())
    with pytest.raises(OptionError, match="seeding='chunk'"):
        stream.generate(rb, rows=slice(0, 1000))
    stream.generate(rb, rows=slice(0, 3000))  # the whole storage is fine


def test_index_offset_numbers_rows_globally():
    rb = _buffer(2000, "tensor")
    aug = _fit(rb, "backtrack")
    a = aug.generate(rb)
    b = aug.generate(rb, index_offset=10_000)
    assert torch.equal(b["ccil", "source_index"], a["ccil", "source_index"] + 10_000)
    assert torch.equal(a["observation"], b["observation"])


# ---------------------------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_cluster():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@needs_ray
def test_two_workers_and_a_killed_one_give_the_single_process_labels(tmp_path, ray_cluster):
    from torchrl_ccil.distributed import LabelShards, write_labels_distributed

    rb = _buffer(6000, "memmap", tmp_path / "demos")
    aug = _fit(rb)
    single = aug.write_labels(rb, include_expert=True)
    single_counts, single_summary = aug.counts, aug.label_summary
    expected = single.storage[: len(single)]

    # part 1's worker dies mid-range (os._exit, after writing half a part): Ray restarts it and reruns the range
    shards = write_labels_distributed(aug, rb, tmp_path / "labels", num_workers=2, parts_per_worker=2,
                                      include_expert=True, progress=False, _kill_parts=(1,))
    assert not list((tmp_path / "labels").glob(".kill-part-*"))  # the hook fired
    assert len(shards) == len(single) and shards.counts == single_counts == aug.counts
    assert aug.label_summary.labels == single_summary.labels  # merged over the parts
    assert aug.label_summary.solver_share == pytest.approx(single_summary.solver_share, rel=1e-6)
    assert _same(shards.open().storage[: len(shards)], expected)
    assert not list((tmp_path / "labels" / "parts").glob(".tmp-*"))
    # every storage row is covered by exactly one part: nothing dropped, nothing twice
    spans = sorted((m["start"], m["stop"]) for m in shards.manifest["parts"])
    assert spans[0][0] == 0 and spans[-1][1] == 6000 and all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    expert = expected[~expected["is_corrective"]]
    assert torch.equal(expert["ccil", "source_index"], torch.arange(6000))

    # resume: every part is there, nothing is relabelled or rewritten
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "labels" / "parts").glob("part-*/part.json")}
    again = write_labels_distributed(aug, rb, tmp_path / "labels", num_workers=2, parts_per_worker=2,
                                     include_expert=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert _same(LabelShards(again.root).open().storage[: len(again)], expected)


@needs_ray
def test_shard_folders_label_as_one_dataset(tmp_path, ray_cluster):
    from torchrl_ccil.distributed import StorageSource, write_labels_distributed

    whole = _buffer(4000, "tensor")
    aug = _fit(whole, "backtrack", chunk_size=1000)
    expected = aug.generate(whole)
    data = whole.storage[:4000].exclude("index")
    paths = []
    for i, (lo, hi) in enumerate(((0, 3000), (3000, 4000))):  # shard lengths on the chunk grid
        data[lo:hi].memmap(tmp_path / f"shard{i}")
        paths.append(tmp_path / f"shard{i}")
    src = StorageSource.of(paths)
    assert src.lengths == (3000, 1000) and src.offsets == [0, 3000]
    shards = write_labels_distributed(aug, paths, tmp_path / "labels", num_workers=2, progress=False)
    got = shards.open().storage[: len(shards)].exclude("index")
    assert _same(got, expected.exclude("index") if "index" in expected.keys() else expected)


@needs_ray
def test_distributed_input_errors(tmp_path, ray_cluster):
    from torchrl_ccil.distributed import write_labels_distributed

    rb = _buffer(2000, "tensor")
    with pytest.raises(OptionError, match="seeding='chunk'"):
        write_labels_distributed(_fit(rb, seeding="stream"), rb, tmp_path / "a", progress=False)
    with pytest.raises(OptionError, match="LazyMemmapStorage"):
        write_labels_distributed(_fit(rb), rb, tmp_path / "b", progress=False)
    with pytest.raises(OptionError, match="not fitted"):
        write_labels_distributed(CCILAugment(progress=False), rb, tmp_path / "c", progress=False)
    with pytest.raises(OptionError, match="meta.json"):
        write_labels_distributed(_fit(rb), [tmp_path], tmp_path / "d", progress=False)


@needs_ray
def test_remote_buffer_samples_the_local_layout(ray_cluster):
    from torchrl_ccil.distributed import remote_augmented_buffer

    rb = _buffer(2000, "tensor")
    aug = _fit(rb, "backtrack", label_ratio=1)
    local = TensorDictReplayBuffer(storage=LazyTensorStorage(2000), batch_size=32)
    local.extend(rb.storage[:2000].exclude("index"))
    local.append_transform(aug)
    want = local.sample()
    remote = remote_augmented_buffer(aug, partial(LazyTensorStorage, 2000), batch_size=32)
    try:
        remote.extend(rb.storage[:2000].exclude("index"))
        got = remote.sample()
    finally:
        remote.shutdown()
    assert got.shape == want.shape == torch.Size([32, 2])
    assert set(got.keys(True, True)) == set(want.keys(True, True))
    assert not got["is_corrective"][:, 0].any() and got["is_corrective"][:, 1].all()
    # column 0 is stored expert rows, untouched; column 1 their backtrack labels, as the local augmenter makes them
    data = rb.storage[:2000]
    idx = got["index"][:, 0]
    assert torch.equal(got["observation"][:, 0], data["observation"][idx])
    relabelled = aug(TensorDict(observation=data["observation"][idx], action=data["action"][idx],
                                next=TensorDict(observation=data["next", "observation"][idx], batch_size=[32]),
                                batch_size=[32]))
    assert torch.equal(got["observation"][:, 1], relabelled["observation"][:, 1])


@needs_ray
def test_ndim2_storage_labels_by_flat_index(tmp_path, ray_cluster):
    from torchrl_ccil.distributed import write_labels_distributed

    td, _, _ = linear_transitions(n=4000, d=4, k=2)
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(4000, ndim=2, scratch_dir=tmp_path / "demos"))
    rb.extend(td.reshape(4, 1000))  # a batched collector's [envs, time] layout
    aug = _fit(rb, "backtrack", chunk_size=1000, layout="beside")
    single = aug.write_labels(rb)
    shards = write_labels_distributed(aug, rb, tmp_path / "labels", num_workers=2, progress=False)
    assert _same(shards.open().storage[: len(shards)].exclude("index"), single.storage[: len(single)].exclude("index"))


def test_dynamics_trained_with_ddp_matches_the_single_process_fit():
    """Two gloo ranks, each on half the training rows with half the batch: the same model within training noise."""
    from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics
    from torchrl_ccil.dynamics.ddp import fit_dynamics_ddp

    td, _, _ = linear_transitions(n=4000, d=3, k=1, seed=5)
    cfg = DynamicsConfig(hidden_sizes=(64, 64), epochs=15, progress=False, lipschitz="sampled", L=2.0)
    _, alone = fit_dynamics(td, cfg)
    model, ddp = fit_dynamics_ddp(td, cfg, world_size=2)
    assert ddp.n_train == alone.n_train and ddp.epochs_run == alone.epochs_run
    assert ddp.val_error["mean"] == pytest.approx(alone.val_error["mean"], rel=0.15)
    untrained = (td["next", "observation"] - td["observation"]).norm(dim=-1).mean()  # f = 0
    assert ddp.val_error["mean"] < 0.2 * float(untrained)
    pred = model(td[:10].exclude("next"))["next", "observation"]
    assert pred.shape == (10, 3) and torch.isfinite(pred).all()
    with pytest.raises(OptionError, match="ensembles train in one process"):
        fit_dynamics_ddp(td, DynamicsConfig(ensemble=3), world_size=2)
