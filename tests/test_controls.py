"""The labels' controls (torchrl_ccil.labels.controls): each keeps the labels' rows and replaces one ingredient."""

import pytest
import torch
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil import CCILAugment
from torchrl_ccil.data import TransitionError, read_transitions
from torchrl_ccil.labels import ControlPrecisionWarning, control_labels, isotropic_states, observation_scale
from torchrl_ccil.validation import OptionError

from conftest import linear_dynamics, linear_transitions


def make_rb(td, storage, tmp_path):
    if storage == "ndim2":  # a batched collector's [envs, time] layout: labels number it by one flat index
        rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(len(td), ndim=2, scratch_dir=tmp_path), batch_size=32)
        rb.extend(td.reshape(3, len(td) // 3))
        return rb
    st = LazyTensorStorage(len(td)) if storage == "tensor" else LazyMemmapStorage(len(td), scratch_dir=tmp_path)
    rb = TensorDictReplayBuffer(storage=st, batch_size=32)
    rb.extend(td)
    return rb


def test_isotropic_states_keep_each_labels_length_and_randomize_only_its_direction():
    """Per label the same standardized distance from its source, a direction spread evenly (no pull toward the
    label's own), constant dims untouched, the same draw for the same seed."""
    g = torch.Generator().manual_seed(0)
    n, d = 4000, 6
    std = torch.tensor([1.0, 10.0, 0.1, 0.0, 2.0, 5.0])  # dim 3 never changes in the data
    source = torch.randn(n, d, generator=g) * std
    label = source + torch.randn(n, d, generator=g) * std * 0.3 + torch.tensor([0.5, 5.0, 0.05, 0.0, 1.0, 2.5])
    out = isotropic_states(source, label, std, seed=3)
    varies = std > 0
    was = (label - source)[:, varies] / std[varies]
    now = (out - source)[:, varies] / std[varies]
    torch.testing.assert_close(now.norm(dim=-1), was.norm(dim=-1), rtol=1e-5, atol=1e-6)
    assert torch.equal(out[:, 3], source[:, 3])
    cos = torch.nn.functional.cosine_similarity(was, now, dim=-1)
    assert abs(float(cos.mean())) < 0.05  # the labels' shared drift (a mean cosine ~0.6 here) is gone
    assert float(torch.nn.functional.cosine_similarity(was, was.mean(0, keepdim=True), dim=-1).mean()) > 0.4
    unit = now / now.norm(dim=-1, keepdim=True)
    assert unit.mean(0).abs().max() < 0.05  # no preferred direction
    assert torch.equal(out, isotropic_states(source, label, std, seed=3))
    assert not torch.equal(out, isotropic_states(source, label, std, seed=4))
    with pytest.raises(TransitionError, match="must be"):
        isotropic_states(source, label[:, :2], std, seed=0)


def test_isotropic_states_say_when_float32_rounds_the_length_away():
    """A dim that varies by about one float32 step of its own value (drone-hover's dim 6: std 2 steps of its
    largest value) cannot hold a fraction of a std: the control says how much length it kept and which dims
    cost it, and with those dims held fixed (std 0 there) the length is kept on the others, silently."""
    import warnings

    g = torch.Generator().manual_seed(0)
    n = 2000
    std = torch.tensor([1e-3, 1.0, 1.0])  # dim 0 sits at 1e4: its float32 step is 1e-3, about its std
    source = torch.randn(n, 3, generator=g) * std + torch.tensor([1e4, 0.0, 0.0])
    label = source + torch.randn(n, 3, generator=g) * std * 0.05
    with pytest.warns(ControlPrecisionWarning, match=r"on dims \[0\]") as record:
        isotropic_states(source, label, std, seed=0)
    kept = float(str(record[0].message).split("kept ")[1].split("%")[0])
    assert kept < 99.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", ControlPrecisionWarning)
        fixed = std.clone()
        fixed[0] = 0.0
        out = isotropic_states(source, label, fixed, seed=0)
        assert torch.equal(out[:, 0], source[:, 0])
        isotropic_states(source[:, 1:], label[:, 1:], std[1:], seed=0)  # ordinary dims: no warning


@pytest.mark.parametrize("storage", ["tensor", "memmap", "ndim2"])
def test_controls_of_real_labels_on_a_buffer_and_on_its_rows(storage, tmp_path):
    """From CCILAugment's own labels: the states control keeps each label's state and takes its source's expert
    action (a backtrack label's own action already, bit for bit); the isotropic one moves the state, keeps its
    standardized distance; a buffer (chunked, memmap included) and its rows as a TensorDict give the same."""
    td, A, B = linear_transitions(n=300, d=3, k=2, seed=2)
    rb = make_rb(td, storage, tmp_path)
    # the buffer's transitions in the numbering labels use (on an ndim=2 storage not the order they came in)
    flat = read_transitions(rb.storage, torch.arange(len(td)))
    before = flat.clone()
    if storage != "ndim2":
        assert torch.equal(flat["observation"], td["observation"])
    dyn = linear_dynamics(A, B)
    for technique in ("backtrack", "disturbed_action"):
        aug = CCILAugment(technique, dynamics=dyn, solver="newton", epsilon=10.0, num_labels=2, delta=0.1,
                          layout="beside" if storage == "ndim2" else "columns", progress=False).fit(rb)
        labels = aug.generate(rb)
        src = labels["ccil", "source_index"]
        rows = flat[src]
        states = control_labels(labels, rb, "states")
        assert torch.equal(states["observation"], labels["observation"])
        assert torch.equal(states["action"], rows["action"])
        assert torch.equal(states["ccil", "source_index"], src)
        if technique == "backtrack":  # its states-only control is the label itself
            assert torch.equal(labels["action"], rows["action"])
        else:
            assert not torch.equal(labels["action"], rows["action"])
        iso = control_labels(labels, rb, "isotropic", seed=7)
        std = observation_scale(flat)
        torch.testing.assert_close(observation_scale(rb, chunk_size=64), std)  # chunked over the storage
        was = ((labels["observation"] - rows["observation"]) / std).norm(dim=-1)
        now = ((iso["observation"] - rows["observation"]) / std).norm(dim=-1)
        torch.testing.assert_close(now, was, rtol=1e-4, atol=1e-6)
        assert not torch.allclose(iso["observation"], labels["observation"])
        assert torch.equal(iso["action"], rows["action"])
        for key in ("observation", "action"):  # a buffer and its rows: the same control
            assert torch.equal(control_labels(labels, flat, "isotropic", seed=7)[key], iso[key])
    if storage == "ndim2":  # the data in the order it was collected is not the labels' numbering: refused
        with pytest.raises(TransitionError, match="numbering"):
            control_labels(labels, td, "states")
    after = read_transitions(rb.storage, torch.arange(len(td)))
    assert all(torch.equal(before[k], after[k]) for k in ("observation", "action"))  # nothing written back


def test_controls_refuse_labels_they_cannot_trace_and_unknown_names():
    td, _, _ = linear_transitions(n=50, d=2, k=1, seed=0)
    labels = td[:5].select("observation", "action").clone()
    with pytest.raises(TransitionError, match="source_index"):
        control_labels(labels, td, "states")
    labels.set(("ccil", "source_index"), torch.tensor([0, 1, 2, 3, 80]))
    with pytest.raises(TransitionError, match="hold 50 transitions"):
        control_labels(labels, td, "states")  # labels of another (larger) buffer, or of a shard
    labels.set(("ccil", "source_index"), torch.arange(5))
    with pytest.warns(UserWarning, match="cannot be checked"):  # no target state: the pairing is taken on trust
        control_labels(labels, td, "states")
    labels.set(("next", "observation"), td["observation"][:5].clone())
    with pytest.raises(OptionError, match="control"):
        control_labels(labels, td, "shuffled")
    with pytest.raises(TransitionError, match="lack"):
        control_labels(labels, td.exclude("action"), "states")
    with pytest.raises(TransitionError, match="two demonstration rows"):
        observation_scale(td[:1])
