"""Regression tests for the second input campaign's findings (issue 35): each failed on 0.1's code.

1. ``layout="columns"`` on an ``ndim=2`` storage was refused only when ``fit`` saw that very buffer; an augmenter
   fitted elsewhere sampled it silently with a wrong ``index``.
2. A bare ``ResidualMLP`` (which ``as_residual_function`` accepts) was rejected by the user-model check.
3. Validation ran after work (the done-row check, the expert rows of ``write_labels``, the label cache), so torch's
   error or a silent write came first; non-buffer arguments and out-of-range seeds met torch's errors.
4. A prefetching buffer (``prefetch=k``: TorchRL samples in a thread pool) gives correct batches and loses no count.
"""

import copy
import os
import pickle

import numpy as np
import pytest
import torch
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_ccil import CCIL_MASK_KEY, CCILAugment
from torchrl_ccil.data import TransitionError, load_pickle_trajectories
from torchrl_ccil.dynamics import ResidualMLP
from torchrl_ccil.suite import make_env
from torchrl_ccil.validation import CCILError, OptionError, OptionTypeError

from conftest import entry_point_calls, linear_dynamics, linear_transitions

FAST = dict(hidden_sizes=(8,), epochs=1, progress=False)


def buffer(td, **storage):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(td.shape[0], **storage), batch_size=8)
    rb.extend(td)
    return rb


@pytest.fixture
def data():
    td, A, B = linear_transitions(n=40, d=4, k=1, seed=2)
    return td, linear_dynamics(A, B)


# ------------------------------------------------------------------ 1
@pytest.mark.parametrize("fitted_on", ["tensordict", "flat buffer"])
def test_columns_refuse_an_ndim2_buffer_the_augmenter_was_not_fitted_on(data, fitted_on):
    td, model = data
    source = td if fitted_on == "tensordict" else buffer(td)
    aug = CCILAugment("backtrack", dynamics=model, progress=False).fit(source)
    rb = buffer(td.reshape(4, 10), ndim=2)
    rb.append_transform(aug)
    with pytest.raises(TransitionError, match="ndim=2 storage.*layout='beside'"):
        rb.sample()
    # the same augmenter, laid out beside, samples it with the right rows
    beside = CCILAugment("backtrack", dynamics=model, layout="beside", progress=False).fit(source)
    rb2 = buffer(td.reshape(4, 10), ndim=2)
    rb2.append_transform(beside)
    batch = rb2.sample()
    stored = rb2.storage[:]["observation"]
    assert torch.equal(batch["observation"], stored[tuple(batch["index"].unbind(-1))])


def test_a_flat_buffer_still_samples_in_columns_after_a_fit_on_an_ndim2_one(data):
    td, model = data
    with pytest.warns(UserWarning, match="ndim=2"):
        aug = CCILAugment("backtrack", dynamics=model, progress=False).fit(buffer(td.reshape(4, 10), ndim=2))
    rb = buffer(td)
    rb.append_transform(aug)
    batch = rb.sample()
    assert batch.shape == (8, 2) and torch.equal(batch["observation"][:, 0], td["observation"][batch["index"][:, 0]])


# ------------------------------------------------------------------ 2
def test_a_bare_residual_mlp_is_a_dynamics_model(data):
    td, _ = data
    net = ResidualMLP(4, 1, hidden_sizes=(8,))
    aug = CCILAugment("backtrack", dynamics=net, progress=False).fit(buffer(td))
    labels = aug.generate(buffer(td))
    assert labels.shape[0] == 40
    with torch.no_grad():
        expected = td["observation"] - net.residual(td["observation"], td["action"])
    torch.testing.assert_close(labels["observation"], expected)


# ------------------------------------------------------------------ 3
def misshaped_next(td, done: bool):
    bad = td.clone()
    bad.set(("next", "observation"), torch.randn(td.shape[0], 5))
    if done:
        bad.set(("next", "done"), torch.zeros(td.shape[0], 1, dtype=torch.bool))
    return bad


@pytest.mark.parametrize("done", [False, True], ids=["no-done", "done"])
@pytest.mark.parametrize("technique", ["backtrack", "disturbed_action"])
def test_a_misshaped_next_observation_is_named_on_every_path(data, done, technique):
    td, model = data
    bad = misshaped_next(td, done)
    aug = CCILAugment(technique, dynamics=model, num_labels=2, delta=0.1, progress=False).fit(buffer(td))
    match = r"\('next', 'observation'\) has shape \(40, 5\) but observation has \(40, 4\)"
    with pytest.raises(TransitionError, match=match):
        aug.generate(buffer(bad))
    with pytest.raises(TransitionError, match=match):
        aug.write_labels(buffer(bad), include_expert=True)
    rb = buffer(bad)
    rb.append_transform(aug)
    with pytest.raises(TransitionError, match=r"sampled batch: \('next', 'observation'\) has shape \(8, 5\)"):
        rb.sample()
    with pytest.raises(TransitionError, match=r"\('next', 'observation'\) has shape"):
        CCILAugment(technique, dynamics=model, progress=False).fit(buffer(bad))


def test_the_label_cache_validates_before_its_lookup(data):
    td, model = data
    aug = CCILAugment("backtrack", dynamics=model, cache_labels=True, progress=False).fit(buffer(td))
    rb = buffer(misshaped_next(td, False))
    rb.append_transform(aug)
    with pytest.raises(TransitionError, match="sampled batch"):
        rb.sample()


@pytest.mark.parametrize("epsilon", [None, 1e-30], ids=["labels", "no-label-accepted"])
def test_expert_rows_are_written_only_with_their_next_observation(data, epsilon):
    td, model = data
    aug = CCILAugment("backtrack", epsilon=epsilon, dynamics=model, progress=False).fit(buffer(td))
    no_next = td.exclude("next")
    assert aug.generate(buffer(no_next)).shape[0] == (40 if epsilon is None else 0)  # backtrack needs none
    with pytest.raises(TransitionError, match=r"missing key\(s\) \('next', 'observation'\)"):
        aug.write_labels(buffer(no_next), include_expert=True)
    assert len(aug.write_labels(buffer(td), include_expert=True)) == (80 if epsilon is None else 40)


NOT_BUFFERS = ["demos.pkl", [1.0, 2.0], {"observation": np.zeros((4, 3))}, np.zeros((4, 3)), 3, None]


@pytest.mark.parametrize("arg", NOT_BUFFERS, ids=lambda a: type(a).__name__)
def test_non_buffers_get_a_clear_error_at_every_entry_point(data, arg):
    td, model = data
    aug = CCILAugment("backtrack", dynamics=model, progress=False).fit(buffer(td))
    calls = entry_point_calls(aug, model, arg)
    if isinstance(arg, (list, dict, np.ndarray, int)):  # a str is a folder here: its own error (no meta.json)
        from torchrl_ccil.distributed import write_labels_distributed

        calls["write_labels_distributed"] = lambda: write_labels_distributed(aug, arg, "unused", progress=False)
    if arg is not None:  # out=None makes a buffer
        calls["write_labels out"] = lambda: aug.write_labels(buffer(td), arg)
    for name, call in calls.items():
        with pytest.raises(CCILError, match="TensorDict|ReplayBuffer|buffer|LazyMemmapStorage") as e:
            call()
        assert isinstance(e.value, (OptionTypeError, TransitionError, OptionError)), name


@pytest.mark.parametrize("seed", [2**64, -(2**63) - 1])
def test_seeds_beyond_what_torch_takes_are_refused_up_front(data, seed):
    td, model = data
    with pytest.raises(OptionError, match=r"seed must be an integer in \[-2\*\*63, 2\*\*64 - 1\]"):
        CCILAugment(seed=seed)
    aug = CCILAugment("disturbed_action", dynamics=model, progress=False).fit(buffer(td))
    for call in (lambda: aug.generate(buffer(td), seed=seed), lambda: aug.write_labels(buffer(td), seed=seed)):
        with pytest.raises(OptionError, match="seed must be"):
            call()
    with pytest.raises(OptionError, match="seed must be"):
        make_env("pendulum", seed=seed)
    assert CCILAugment(seed=2**64 - 1, progress=False).seed == 2**64 - 1  # the edges are accepted


def test_make_env_takes_one_seed_range_for_every_task():
    for seed in (-1, 2**32):
        with pytest.raises(OptionError, match="seed must be"):
            make_env("pendulum", seed=seed)
    make_env("pendulum", seed=2**32 - 1)


def test_a_pickle_with_fewer_rewards_than_steps_is_refused(tmp_path):
    path = os.path.join(tmp_path, "demo.pkl")
    traj = {"observations": np.zeros((5, 3), np.float32), "actions": np.zeros((5, 1), np.float32)}
    with open(path, "wb") as f:
        pickle.dump([{**traj, "rewards": np.zeros(3)}], f)
    with pytest.raises(TransitionError, match="3 rewards for 4 transitions"):
        load_pickle_trajectories(path, allow_pickle=True)
    with open(path, "wb") as f:
        pickle.dump([{**traj, "rewards": np.zeros((5, 2))}], f)
    with pytest.raises(TransitionError, match="one number per step"):
        load_pickle_trajectories(path, allow_pickle=True)


# ------------------------------------------------------------------ 4
def test_a_prefetching_buffer_gets_correct_batches_and_loses_no_count():
    """TorchRL's ``prefetch=k`` samples in a pool of k threads, each running the transform: every batch's expert
    column is its storage rows, every valid label is finite and within ε, and the counts add up to every label."""
    td, A, B = linear_transitions(n=512, d=4, k=2, seed=4)
    aug = CCILAugment("disturbed_action", epsilon=0.5, label_ratio=3, delta=0.3, dynamics=linear_dynamics(A, B),
                      progress=False).fit(td)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(512), sampler=RandomSampler(), batch_size=64, prefetch=4)
    rb.extend(td)
    rb.append_transform(aug)
    batches = [rb.sample() for _ in range(40)]
    for batch in batches:
        expert, index = batch[:, 0], batch["index"][:, 0]
        assert torch.equal(expert["observation"], td["observation"][index])
        assert torch.equal(expert["action"], td["action"][index])
        valid = batch.get(CCIL_MASK_KEY)[:, 1:]
        labels = batch[:, 1:]
        assert torch.isfinite(labels["observation"][valid]).all()
        assert (labels["ccil", "distance"][valid] <= 0.5 + 1e-6).all()
    c = aug.sample_counts
    # the pool may have sampled a few batches ahead of the 40 taken
    assert c.generated % (64 * 3) == 0 and c.generated >= 40 * 64 * 3
    assert c.generated == c.accepted + c.rejected + c.unconverged + c.nonfinite + c.unusable + c.discontinuous


def test_one_prefetch_thread_keeps_the_label_stream_deterministic():
    """``prefetch=1`` with the buffer's own generator: one worker thread samples in order, drawing indices from
    the buffer's generator and label noise from the augmenter's, so two runs give the same batches. (With the
    global generator, the worker's index draws interleave with whatever else the program draws meanwhile; with
    ``prefetch >= 2`` the threads take the augmenter's noise in the order they are scheduled: every batch stays
    correct, but which batch gets which indices and noise is not reproducible.)"""
    td, A, B = linear_transitions(n=256, d=3, k=1, seed=5)

    def run():
        aug = CCILAugment("disturbed_action", epsilon=None, delta=0.2, dynamics=linear_dynamics(A, B), seed=7,
                          progress=False).fit(td)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(256), batch_size=32, prefetch=1,
                                    generator=torch.Generator().manual_seed(0))
        rb.extend(td)
        rb.append_transform(aug)
        torch.rand(100)  # the main thread's own draws do not reach the worker's
        batches = [rb.sample() for _ in range(10)]
        rb.shutdown()
        return batches

    for a, b in zip(run(), run()):
        assert (a == b).all()


def test_an_augmenter_copies_and_pickles_with_its_own_lock(data):
    td, model = data
    aug = CCILAugment("backtrack", dynamics=model, progress=False).fit(buffer(td))
    twin = copy.deepcopy(aug)
    assert twin._tally._lock is not aug._tally._lock
    again = pickle.loads(pickle.dumps(aug))
    assert torch.equal(again.generate(buffer(td))["observation"], aug.generate(buffer(td))["observation"])


def test_trajectories_of_different_sizes_are_refused_naming_them(tmp_path):
    """Found by the long campaign after issue 35's fixes: a pickle whose trajectories differ in observation size
    crashed in torch.cat."""
    path = os.path.join(tmp_path, "demo.pkl")
    with open(path, "wb") as f:
        pickle.dump([{"observations": np.zeros((3, 2), np.float32), "actions": np.zeros((3, 2), np.float32)},
                     {"observations": np.zeros((3, 1)), "actions": np.zeros((3, 2), np.float32)}], f)
    with pytest.raises(TransitionError, match="trajectory 1: observations of size 1, but trajectory 0's have size 2"):
        load_pickle_trajectories(path, allow_pickle=True)
