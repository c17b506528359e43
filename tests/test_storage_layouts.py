"""Every storage layout reads and writes through one flat index (issue: silent corruptions 1 and 2).

Before the fix, on ``LazyTensorStorage(N, ndim=2)`` chunk offsets counted elements while the
slice ran along dimension 0, so ~18 % of ``source_index`` values pointed at the wrong row; rows
with their own batch dimension made ``write_labels`` overrun its default output and lose
every expert row.
"""

import pytest
import torch
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil import CCILAugment
from torchrl_ccil.data import iter_storage_chunks, num_transitions, read_transitions, storage_layout

from conftest import linear_dynamics, linear_transitions

LAYOUTS = ["flat", "ndim2", "row-batch"]


def make(layout, kind, tmp_path, n=400):
    td, A, B = linear_transitions(n=n, d=3, k=2, seed=3)
    td.set("step_count", torch.arange(n).reshape(n, 1))
    td.set(("next", "done"), torch.zeros(n, 1, dtype=torch.bool))
    if layout == "flat":
        data, st = td, dict(max_size=n)
    elif layout == "ndim2":  # as a batched collector writes: [T, envs]
        data, st = td.reshape(4, n // 4), dict(max_size=n, ndim=2)  # 4 envs: the storage is [T, 4]
    else:  # each storage row holds two transitions
        data, st = td.reshape(n // 2, 2), dict(max_size=n // 2)
    storage = LazyTensorStorage(**st) if kind == "tensor" else LazyMemmapStorage(scratch_dir=tmp_path, **st)
    rb = TensorDictReplayBuffer(storage=storage, batch_size=16)
    rb.extend(data)
    flat = rb.storage[:].reshape(-1)
    return rb, flat, A, B


@pytest.mark.parametrize("kind", ["tensor", "memmap"])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_flat_index_reads_every_transition_once(layout, kind, tmp_path):
    rb, flat, _, _ = make(layout, kind, tmp_path)
    assert num_transitions(rb) == flat.shape[0] == 400
    seen = torch.cat([c["observation"] for _, c in iter_storage_chunks(rb, 37)])
    assert torch.equal(seen, flat["observation"])
    offsets = [o for o, _ in iter_storage_chunks(rb, 37)]
    assert offsets == list(range(0, 400, 37))
    idx = torch.tensor([0, 5, 399, 123])
    assert torch.equal(read_transitions(rb.storage, idx)["observation"], flat["observation"][idx])
    assert storage_layout(rb)[0][0] >= 1


@pytest.mark.parametrize("kind", ["tensor", "memmap"])
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("technique", ["backtrack", "disturbed_action"])
def test_source_index_points_at_the_source_row(layout, kind, technique, tmp_path):
    rb, flat, A, B = make(layout, kind, tmp_path)
    aug = CCILAugment(technique, epsilon=None, num_labels=3, delta=0.05, dynamics=linear_dynamics(A, B),
                      chunk_size=50, progress=False).fit(rb)
    labels = aug.generate(rb)
    src = labels["ccil", "source_index"]
    per_row = 3 if technique == "disturbed_action" else 1
    assert labels.shape[0] == 400 * per_row and torch.equal(src.unique(), torch.arange(400))
    target = flat["observation"] if technique == "backtrack" else flat["next", "observation"]
    assert torch.equal(labels["next", "observation"], target[src])
    if technique == "backtrack":  # the one-step label of a known linear system, row by row
        assert torch.equal(labels["action"], flat["action"][src])


@pytest.mark.parametrize("kind", ["tensor", "memmap"])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_write_labels_keeps_every_expert_row(layout, kind, tmp_path):
    rb, flat, A, B = make(layout, kind, tmp_path)
    aug = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), chunk_size=64,
                      progress=False).fit(rb)
    out = aug.write_labels(rb, include_expert=True)
    written = out.storage[:]
    assert len(out) == 800  # nothing wrapped around
    expert = written[~written["is_corrective"]]
    src = expert["ccil", "source_index"]
    assert torch.equal(src, torch.arange(400))
    for key in ("observation", "action", ("next", "observation")):
        assert torch.equal(expert[key], flat[key][src])  # bit-identical, at the right index


def test_label_cache_on_an_ndim2_storage_matches_solving(tmp_path):
    rb, flat, A, B = make("ndim2", "tensor", tmp_path)
    cached = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), cache_labels=True,
                         progress=False).fit(rb)
    plain = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(rb)
    batch = rb.sample()
    assert batch["index"].shape[-1] == 2  # [B, ndim]
    a, b = cached(batch.clone()), plain(batch.clone())
    assert torch.allclose(a["observation"], b["observation"], atol=1e-6)
