"""The transform with every TorchRL sampler: the default, without replacement, slices, prioritized."""

import pytest
import torch
from torchrl.data import (
    LazyTensorStorage,
    PrioritizedSampler,
    RandomSampler,
    SamplerWithoutReplacement,
    SliceSampler,
    TensorDictReplayBuffer,
)
from torchrl.objectives import BCLoss

from torchrl_ccil import CCIL_LABELS_KEY, CCIL_MASK_KEY, CCILAugment
from torchrl_ccil.data import TransitionError

from conftest import linear_transitions

N, EPISODE = 2000, 100
OPTS = dict(hidden_sizes=(16,), epochs=1, progress=False)
TECHNIQUES = {
    "backtrack": dict(technique="backtrack"),
    "backtrack-cached": dict(technique="backtrack", cache_labels=True),
    "disturbed": dict(technique="disturbed_action", epsilon=1.0, delta=0.1, label_ratio=2),
}


def _data():
    td, _, _ = linear_transitions(N)
    td["episode"] = torch.arange(N) // EPISODE
    td["step_count"] = (torch.arange(N) % EPISODE).unsqueeze(-1)
    td["next", "step_count"] = td["step_count"] + 1
    return td


def _prioritized():
    try:
        return PrioritizedSampler(N, alpha=0.7, beta=0.5)
    except RuntimeError as e:  # TorchRL's C++ segment trees are not built on every install
        pytest.skip(f"PrioritizedSampler unavailable here: {e}")


SAMPLERS = {
    "random": (RandomSampler, "columns"),
    "without_replacement": (SamplerWithoutReplacement, "columns"),
    "prioritized": (_prioritized, "columns"),
    "slice": (lambda: SliceSampler(slice_len=10, traj_key="episode"), "beside"),
}


def _check_labels(expert, labels, k, aug):
    """Labels [B, k] of expert rows [B]: masked where rejected, a rejected slot repeats its row."""
    assert labels.shape == (expert.shape[0], k)
    assert labels["is_corrective"].all()
    valid = labels.get(CCIL_MASK_KEY)
    assert valid.any()
    obs = labels["observation"]
    assert torch.isfinite(obs[valid]).all()
    repeated = expert["observation"].unsqueeze(1).expand_as(obs)
    assert torch.equal(obs[~valid], repeated[~valid])


@pytest.mark.parametrize("technique", sorted(TECHNIQUES))
@pytest.mark.parametrize("sampler", sorted(SAMPLERS))
def test_every_sampler_gives_labelled_batches(sampler, technique):
    make, layout = SAMPLERS[sampler]
    data = _data()
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N), sampler=make(), batch_size=80)
    rb.extend(data)
    kw = TECHNIQUES[technique]
    k = kw.get("label_ratio", 1)
    aug = CCILAugment(layout=layout, **kw, **OPTS).fit(rb)
    rb.append_transform(aug)
    seen = []
    for _ in range(3):
        batch = rb.sample()
        if layout == "columns":
            assert batch.shape == (80, 1 + k)
            expert, labels = batch[:, 0], batch[:, 1:]
            assert not expert["is_corrective"].any() and expert.get(CCIL_MASK_KEY).all()
        else:
            assert batch.shape == (80,)
            expert, labels = batch, batch.get(CCIL_LABELS_KEY)
            # a slice stays a contiguous piece of one trajectory
            ep = batch["episode"].reshape(8, 10)
            steps = batch["step_count"].reshape(8, 10)
            assert (ep == ep[:, :1]).all() and (steps.diff(dim=1) == 1).all()
            assert ("next", "truncated") in batch.keys(True)  # the sampler's own metadata got written
        # the expert rows are the storage's rows, bit for bit
        idx = batch["index"] if layout == "beside" else batch["index"][:, 0]
        idx = idx.reshape(-1)
        assert torch.equal(expert["observation"], data["observation"][idx])
        _check_labels(expert, labels, k, aug)
        seen.append(idx)
    if sampler == "without_replacement":  # successive batches of one epoch never repeat a row
        assert torch.cat(seen).unique().numel() == 3 * 80
    # labels train with BCLoss in either layout
    actor = torch.nn.Linear(3, 1)
    from tensordict.nn import TensorDictModule

    loss = BCLoss(TensorDictModule(actor, in_keys=["observation"], out_keys=["action"]))
    loss.loss_mask_key = CCIL_MASK_KEY
    rows = labels.reshape(-1) if layout == "beside" else batch.reshape(-1)
    assert torch.isfinite(loss(rows)["loss_bc"])


def test_columns_layout_with_slices_is_refused_and_beside_is_the_documented_fix():
    """TorchRL writes SliceSampler's [B, 1] metadata into the batch after the transform: a [B, 1 + k] batch
    cannot take it (TorchRL's "Failed to set the metadata"). The augmenter refuses first, naming the fix
    ``layout="beside"``, on the buffer being sampled."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N), sampler=SliceSampler(slice_len=10, traj_key="episode"),
                                batch_size=80)
    rb.extend(_data())
    with pytest.warns(UserWarning, match="layout='beside'"):
        aug = CCILAugment("backtrack", **OPTS).fit(rb)
    rb.append_transform(aug)
    with pytest.raises(TransitionError, match="SliceSampler.*layout='beside'"):
        rb.sample()


def _ndim2_buffer():
    data = _data().reshape(N // 4, 4)  # as a batched collector writes: [T, envs]
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(N, ndim=2), batch_size=40)
    rb.extend(data)
    return rb, rb.storage[:]  # the storage's own [dim0, dim1] layout, which the sampler's index addresses


def test_ndim2_storage_with_columns_refuses_the_silently_wrong_index_and_beside_keeps_it():
    """On an ndim=2 storage TorchRL sets each batch's [B, 2] "index" after the transform. With label_ratio=1 the
    [B, 2] columns batch took it without an error, as one number per element: column 0 got the index's first
    coordinate, the label column its second (measured before the fix: [1, 50] for storage row (1, 50)). Now sampling
    refuses; ``layout="beside"`` keeps the batch [B] and its index, and a batch sampled first and augmented by
    hand gets its index repeated in every label column."""
    rb, data = _ndim2_buffer()
    with pytest.warns(UserWarning, match="layout='beside'"):
        aug = CCILAugment("disturbed_action", epsilon=1.0, delta=0.1, label_ratio=1, **OPTS).fit(rb)
    plain = rb.sample()  # no transform yet: TorchRL's own [B, 2] index
    hand = plain.clone()
    rb.append_transform(aug)
    with pytest.raises(ValueError, match="ndim=2 storage.*layout='beside'"):
        rb.sample()
    # the refusal survives a save and load (a restored augmenter samples the same buffer)
    restored = CCILAugment("disturbed_action", epsilon=1.0, delta=0.1, label_ratio=1, progress=False)
    restored.load_state_dict(aug.state_dict())
    with pytest.raises(ValueError, match="layout='beside'"):
        restored(plain.set("index", plain["index"][:, 0]))  # a flat index, as TorchRL's sample hands it over
    # by hand, on a batch that already carries its index: every column points at the row it came from
    out = aug(hand.clone())
    assert out.shape == (40, 2) and torch.equal(out["index"], hand["index"].unsqueeze(1).expand(40, 2, 2))
    i, j = hand["index"].unbind(-1)
    assert torch.equal(out[:, 0]["observation"], data["observation"][i, j])

    rb, data = _ndim2_buffer()
    beside = CCILAugment("disturbed_action", epsilon=1.0, delta=0.1, label_ratio=3, layout="beside", **OPTS).fit(rb)
    rb.append_transform(beside)
    batch = rb.sample()
    assert batch.shape == (40,) and batch["index"].shape == (40, 2)
    i, j = batch["index"].unbind(-1)
    assert torch.equal(batch["observation"], data["observation"][i, j])  # the index names the rows returned
    _check_labels(batch, batch.get(CCIL_LABELS_KEY), 3, beside)
