"""Regression tests for the silent corruptions found by the input campaign (findings 3-6).

Findings 1-2 (storage layouts) are in test_storage_layouts.py.
"""

import pickle
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil import CCIL_MASK_KEY, CCILAugment
from torchrl_ccil.data import TransitionError, load_pickle_trajectories
from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics, measure_dynamics
from torchrl_ccil.suite import make_env
from torchrl_ccil.validation import CCILError, OptionError, OptionTypeError

from conftest import linear_dynamics, linear_transitions


@pytest.mark.parametrize("delta", [float("inf"), float("nan"), -1.0])
def test_non_finite_delta_is_refused(delta):
    with pytest.raises(CCILError, match="delta"):
        CCILAugment("disturbed_action", delta=delta)


@pytest.mark.parametrize("epsilon", [float("inf"), float("nan"), 0.0, "0.5"])
def test_bad_epsilon_is_refused(epsilon):
    with pytest.raises(CCILError, match="epsilon"):
        CCILAugment("backtrack", epsilon=epsilon)


def test_numpy_scalars_are_accepted():
    aug = CCILAugment("disturbed_action", delta=np.float32(0.1), epsilon=np.float64(1.0))
    assert aug.label_config.delta == pytest.approx(0.1)


def test_huge_delta_labels_are_never_valid():
    """delta = 1e300 makes a + δ·z overflow: such labels are counted nonfinite, never written."""
    td, A, B = linear_transitions(n=64, d=3, k=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
    rb.extend(td)
    aug = CCILAugment("disturbed_action", epsilon=None, num_labels=2, delta=1e300, dynamics=linear_dynamics(A, B),
                      progress=False).fit(rb)
    labels = aug.generate(rb)
    assert torch.isfinite(labels["action"]).all() and torch.isfinite(labels["observation"]).all()
    assert aug.counts.nonfinite > 0
    c = aug.counts
    assert c.generated == c.accepted + c.rejected + c.unconverged + c.nonfinite + c.unusable + c.discontinuous


@pytest.mark.parametrize("noise", [float("nan"), float("inf"), -0.1, 1.5, "0.1", True])
def test_bad_env_noise_is_refused(noise):
    with pytest.raises(ValueError, match="noise"):
        make_env("pendulum", obs_noise=noise)


def test_float16_overflow_never_reaches_a_valid_row():
    n = 256
    g = torch.Generator().manual_seed(0)
    s, a = 1000 * torch.randn(n, 3, generator=g), torch.randn(n, 1, generator=g)
    td = TensorDict(observation=s.half(), action=a.half(), batch_size=[n],
                    next=TensorDict(observation=(s + 0.01 * a).half(), batch_size=[n]))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=128)
    rb.extend(td)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        aug = CCILAugment("disturbed_action", epsilon=None, delta=30000.0, hidden_sizes=(16,), epochs=1,
                          progress=False).fit(rb)
    rb.append_transform(aug)
    batch = rb.sample()
    valid = batch.get(CCIL_MASK_KEY)
    for key in ("observation", "action", ("next", "observation")):
        assert torch.isfinite(batch[key][valid].float()).all()
    c = aug.sample_counts
    assert c.nonfinite > 0 and c.accepted + c.nonfinite + c.rejected == c.generated


def test_pickle_overflow_is_an_error_naming_the_value(tmp_path):
    path = tmp_path / "big.pkl"
    with open(path, "wb") as f:
        pickle.dump([{"observations": np.full((3, 2), 1e300), "actions": np.zeros((3, 1))}], f)
    with pytest.raises(TransitionError, match="float32"):
        load_pickle_trajectories(path, allow_pickle=True)


def test_transform_refuses_a_buffer_that_already_holds_labels():
    td, A, B = linear_transitions(n=64, d=3, k=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
    rb.extend(td)
    aug = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(rb)
    written = aug.write_labels(rb, include_expert=True)
    before = written.storage[:].clone()
    written.append_transform(aug)
    with pytest.raises(TransitionError, match="write_labels"):
        written.sample()
    assert (written.storage[:] == before).all()


def test_buffer_transforms_that_change_the_rows_run_after_the_augmenter_or_not_at_all():
    """fit/generate read the raw storage, a sampled batch has been through the transforms appended before the
    augmenter: with a normalizer there, labels were solved by the raw-space model on normalized rows, with no
    error. Now fit warns and sampling refuses; first in the buffer (or behind a mere dtype cast) it samples."""
    from torchrl.envs.transforms import DoubleToFloat, ObservationNorm

    td, A, B = linear_transitions(n=64, d=3, k=1)
    keys = ["observation", ("next", "observation")]

    def buffer(*transforms):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
        rb.extend(td.double() if transforms and isinstance(transforms[0], DoubleToFloat) else td)
        for t in transforms:
            rb.append_transform(t)
        return rb

    def fitted(rb):
        return CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(rb)

    rb = buffer(ObservationNorm(loc=1.0, scale=0.5, in_keys=keys, standard_normal=True))
    with pytest.warns(UserWarning, match="ObservationNorm.*insert_transform"):
        aug = fitted(rb)
    rb.append_transform(aug)
    with pytest.raises(TransitionError, match="ObservationNorm.*raw storage"):
        rb.sample()
    restored = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False)
    restored.load_state_dict(aug.state_dict())
    assert restored._foreign_space == aug._foreign_space  # the refusal survives a save and load

    rb = buffer(ObservationNorm(loc=1.0, scale=0.5, in_keys=keys, standard_normal=True))
    with pytest.warns(UserWarning, match="ObservationNorm"):
        aug = fitted(rb)
    rb.insert_transform(0, aug)  # labels first, in the model's space; the normalizer then maps rows and labels
    batch = rb.sample()
    assert batch.shape == (16, 2) and torch.isfinite(batch["observation"]).all()

    rb = buffer(DoubleToFloat(in_keys=["observation", "action", ("next", "observation")]))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*change what CCIL reads")
        aug = fitted(rb)
    rb.append_transform(aug)
    assert rb.sample()["observation"].dtype == torch.float32


def test_labels_are_refused_as_training_data_or_label_sources():
    """A buffer written by write_labels is BC data, not dynamics data: fitting on it would learn the model's own
    predictions and generate() would label labels. Both are refused; exclude='is_corrective' keeps its expert rows."""
    td, A, B = linear_transitions(n=64, d=3, k=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), batch_size=16)
    rb.extend(td)
    aug = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(rb)
    written = aug.write_labels(rb, include_expert=True)
    with pytest.raises(TransitionError, match="are CCIL labels"):
        aug.generate(written)
    with pytest.raises(TransitionError, match="are CCIL labels"):
        fit_dynamics(written, DynamicsConfig(epochs=1, hidden_sizes=(8,)))
    with pytest.raises(TransitionError, match="are CCIL labels"):
        CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(written)
    # opting in: only the expert rows are label sources, and they label exactly as the expert buffer does
    again = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False)
    again.set_keys(exclude="is_corrective").fit(written)
    labels, expected = again.generate(written), aug.generate(rb)
    assert again.counts.unusable == 64 and again.counts.accepted == 64
    assert torch.equal(labels["observation"], expected["observation"])
    assert torch.equal(labels["ccil", "source_index"], expected["ccil", "source_index"])  # the expert rows lead


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16])
def test_fitting_never_casts_the_callers_tensors(dtype):
    td, _, _ = linear_transitions(n=64, d=3, k=1)
    td = td.to(dtype)
    ids = {k: td.get(k).data_ptr() for k in td.keys(True, True)}
    cfg = DynamicsConfig(hidden_sizes=(8,), epochs=1, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model, _ = fit_dynamics(td, cfg)
        measure_dynamics(model, td)
        CCILAugment("backtrack", hidden_sizes=(8,), epochs=1, progress=False).fit(td)
    for k in td.keys(True, True):
        assert td.get(k).dtype == dtype and td.get(k).data_ptr() == ids[k]


@pytest.mark.parametrize("option, exc", [
    (dict(epsilon="0.5"), OptionTypeError), (dict(num_labels=None), OptionTypeError),
    (dict(hidden_sizes=32), OptionTypeError), (dict(seed=None), OptionTypeError),
    (dict(label_ratio=float("nan")), OptionTypeError), (dict(num_labels=2.5), OptionTypeError),
    (dict(epochs=1.5), OptionTypeError), (dict(batch_size=2.5), OptionTypeError),
    (dict(bound_percentile=95.0), OptionTypeError), (dict(hidden_sizes=(-1,)), OptionError),
    (dict(activation=None), OptionError), (dict(dynamics="model"), OptionTypeError),
    (dict(lipschitz=3), OptionTypeError), (dict(L="2"), OptionTypeError), (dict(lr=0.0), OptionError),
])
def test_bad_options_name_the_argument(option, exc):
    """Each bad option fails at construction with the project's error naming it (TypeError/ValueError too)."""
    name = next(iter(option))
    with pytest.raises(exc, match=name.split("_")[0]) as info:
        CCILAugment("disturbed_action", **option)
    assert isinstance(info.value, (TypeError, ValueError))


def test_missing_mujoco_names_the_project_extra(monkeypatch):
    """With gymnasium but no mujoco, the error names torchrl_ccil[envs], not gymnasium's unpinned extra."""
    pytest.importorskip("gymnasium")
    import builtins

    real_import = builtins.__import__

    def no_mujoco(name, *args, **kwargs):
        if name == "mujoco" or name.startswith("mujoco."):
            raise ImportError("No module named 'mujoco'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_mujoco)
    with pytest.raises(ImportError, match=r"torchrl_ccil\[envs\]"):
        make_env("hopper")


def test_write_labels_with_a_chunk_of_only_zeroed_rows():
    """A chunk whose rows are all D4RL-zeroed writes nothing (it crashed extending an empty TensorDict)."""
    td, A, B = linear_transitions(n=16, d=2, k=1)
    done = torch.zeros(16, 1, dtype=torch.bool)
    done[:8] = True
    td.set(("next", "done"), done)
    nxt = td.get(("next", "observation")).clone()
    nxt[:8] = 0.0
    td.set(("next", "observation"), nxt)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(16), batch_size=4)
    rb.extend(td)
    aug = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), chunk_size=8, progress=False).fit(rb)
    out = aug.write_labels(rb, include_expert=True)
    assert len(out) == 16 and aug.counts.unusable == 8  # 8 usable expert rows + their 8 labels


def test_empty_tensordicts_are_recognised():
    """TensorDict.numel() is 1 for batch [0] in tensordict 0.15: the code tests shape[0] instead."""
    assert TensorDict({}, batch_size=[0]).shape[0] == 0


def test_val_fraction_that_leaves_no_training_row_is_a_clear_error():
    td, _, _ = linear_transitions(n=20)
    with pytest.raises(OptionError, match="val_fraction"):
        CCILAugment("backtrack", hidden_sizes=(8,), epochs=1, val_fraction=0.99, progress=False).fit(td)


def _episodes(shifted: bool, reset: bool = True):
    """Two 50-step episodes of a slow linear system; ``shifted``: next observations made by shifting the
    observations across the episode end (the classic concatenation bug); ``reset=False``: one continuing run
    whose time limit flags row 49 without resetting."""
    g = torch.Generator().manual_seed(0)
    a = 0.1 * torch.randn(100, 1, generator=g)
    s = torch.zeros(101, 2)
    s[0] = torch.tensor([1.0, 0.0])
    for t in range(100):
        if t == 50 and reset:
            s[t] = torch.tensor([-5.0, 3.0])  # the second episode's reset, far from where the first ended
        s[t + 1] = s[t] + 0.05 * torch.stack([s[t, 1], -s[t, 0]]) + 0.05 * torch.cat([a[t], a[t]])
    nxt = s[1:101].clone()
    if not shifted and reset:
        nxt[49] = s[49] + 0.05 * torch.stack([s[49, 1], -s[49, 0]]) + 0.05 * torch.cat([a[49], a[49]])
    done = torch.zeros(100, 1, dtype=torch.bool)
    done[49] = done[99] = True
    return TensorDict(observation=s[:100], action=a, next=TensorDict(observation=nxt, done=done, batch_size=[100]),
                      batch_size=[100])


def test_transitions_shifted_across_an_episode_end_are_refused():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=16)
    rb.extend(_episodes(shifted=True))
    with pytest.raises(TransitionError, match="shifted across the episode end"):
        fit_dynamics(rb, DynamicsConfig(epochs=1, hidden_sizes=(8,), progress=False))
    with pytest.raises(TransitionError, match="first at row 49"):
        CCILAugment("disturbed_action", epsilon=None, dynamics=linear_dynamics(torch.eye(2), torch.ones(2, 1)),
                    progress=False).fit(rb).generate(rb)


@pytest.mark.parametrize("reset", [True, False])
def test_proper_episode_ends_and_continuing_runs_pass(reset):
    """Each episode's own final step, and a continuing run whose time-limit flag is followed by its next
    ordinary step, are real transitions."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=16)
    rb.extend(_episodes(shifted=False, reset=reset))
    _, report = fit_dynamics(rb, DynamicsConfig(epochs=1, hidden_sizes=(8,), progress=False))
    assert report is not None


def _build_slowly(path, barrier, out):
    """One of two processes building the same cache at the same moment."""
    import time

    from tensordict import TensorDict

    from torchrl_ccil.data import memmap_cached

    def build():
        barrier.wait()  # both are inside build(), so both will write
        time.sleep(0.2)
        return TensorDict({"a": torch.arange(1000)}, [1000])

    td = memmap_cached(path, build)
    out.put(td["a"].sum().item())


def test_two_processes_building_one_cache_both_get_it_whole(tmp_path):
    """Two campaign workers (or test workers) that build the same demonstration cache at once: each writes a
    private copy, the first rename wins, the other reads the winner's; no temporary folder is left behind."""
    import multiprocessing as mp

    from torchrl_ccil.data.cache import atomic_write_json

    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_build_slowly, args=(str(tmp_path / "demos"), barrier, out)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert [out.get(timeout=5), out.get(timeout=5)] == [499500, 499500]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]
    atomic_write_json(tmp_path / "x.json", {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "x.json"]


def test_a_killed_writers_half_folder_is_cleared_and_never_read(tmp_path):
    """A folder a dead process left half-written is removed on the next build, never loaded."""
    from tensordict import TensorDict

    from torchrl_ccil.data import memmap_cached

    dead = tmp_path / "demos.tmp-999999999-deadbeef"  # no such pid
    dead.mkdir()
    (dead / "half").write_text("x")
    td = memmap_cached(tmp_path / "demos", lambda: TensorDict({"a": torch.arange(3)}, [3]))
    assert td["a"].tolist() == [0, 1, 2] and not dead.exists()
