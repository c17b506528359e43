"""Property-test campaign: generated inputs against the public API, invariants asserted.

Each generated input ends one of three ways: a clear error (the project's ``CCILError``:
``TransitionError``, ``OptionError``, ``OptionTypeError``; or ``PermissionError`` /
``FileNotFoundError`` from the pickle opt-in), a success whose output keeps every invariant,
or a failure of this test (a crash without a clear message, or a silent corruption).

Invariants on success: every label written or sampled is finite; expert rows are
bit-identical; ``distance ≤ ε`` for accepted labels; ``source_index`` points at the row
the label came from (for both storages and ``ndim`` 1 and 2); counts add up; nothing is
written past what was allocated; the caller's data is never mutated; the same seed gives
identical labels.

``HYPOTHESIS_PROFILE=long`` runs 10× more examples (a longer local campaign);
``CCIL_RELIABILITY_REPORT=path.json`` writes the tally of outcomes by category.
"""

from __future__ import annotations

import atexit
import json
import os
import pickle
import tempfile
import warnings
from collections import Counter

import numpy as np
import pytest
import torch
from tensordict import TensorDict

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer  # noqa: E402

from torchrl_ccil import CCIL_MASK_KEY, CCILAugment  # noqa: E402
from torchrl_ccil.data import load_pickle_trajectories  # noqa: E402
from torchrl_ccil.data.transitions import usable_rows  # noqa: E402
from torchrl_ccil.suite import make_env  # noqa: E402
from torchrl_ccil.validation import CCILError  # noqa: E402

from conftest import entry_point_calls, linear_dynamics  # noqa: E402

SCALE = 10 if os.environ.get("HYPOTHESIS_PROFILE") == "long" else 1
# CI (CI=true) explores the same inputs every run, so a landing never hinges on a new random draw;
# locally every run draws afresh
FIXED = bool(os.environ.get("CI"))
CAMPAIGN = dict(deadline=None, suppress_health_check=list(HealthCheck), database=None, derandomize=FIXED)
CLEAR = (CCILError, PermissionError, FileNotFoundError)
TALLY: Counter = Counter()


def _report():
    path = os.environ.get("CCIL_RELIABILITY_REPORT")
    if path and TALLY:
        with open(path, "w") as f:
            json.dump({f"{c}|{o}": n for (c, o), n in sorted(TALLY.items())}, f, indent=1)


atexit.register(_report)


def outcome(category: str, fn):
    """Run ``fn``; a clear error is tallied and returns None, anything else propagates."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fn()
    except CLEAR as e:
        assert str(e), f"{category}: {type(e).__name__} without a message"
        TALLY[(category, "clear error")] += 1
        return None
    except Exception as e:  # noqa: BLE001 - the point: anything else is a finding
        TALLY[(category, "crash")] += 1
        raise AssertionError(f"{category}: crash without a clear message: {type(e).__name__}: {e}") from e
    TALLY[(category, "ok")] += 1
    return result


# ------------------------------------------------------------------ buffers
DTYPES = [torch.float32, torch.float32, torch.float64, torch.float16, torch.int64, torch.bool]


@st.composite
def buffers(draw):
    n = draw(st.sampled_from([0, 1, 2, 3, 8, 24, 40]))
    d, k = draw(st.integers(1, 3)), draw(st.integers(1, 2))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    s, a = torch.randn(n, d, generator=g), torch.randn(n, k, generator=g)
    A, B = 0.1 * torch.eye(d), 0.2 * torch.ones(d, k)
    nxt = s + s @ A.T + a @ B.T
    td = TensorDict(observation=s, action=a, next=TensorDict(observation=nxt, batch_size=[n]), batch_size=[n])
    faults = []
    if n and draw(st.booleans()):
        dtype = draw(st.sampled_from(DTYPES))
        key = draw(st.sampled_from(["observation", "action", ("next", "observation")]))
        td.set(key, td.get(key).to(dtype))
        if not dtype.is_floating_point:
            faults.append("dtype")
    if n and draw(st.integers(0, 5)) == 0:
        key = draw(st.sampled_from(["observation", "action", ("next", "observation")]))
        v = td.get(key).clone()
        if v.is_floating_point():
            v.view(-1)[draw(st.integers(0, v.numel() - 1))] = draw(st.sampled_from([float("nan"), float("inf")]))
            td.set(key, v)
            faults.append("nonfinite")
    if n and draw(st.integers(0, 6)) == 0:
        del td[draw(st.sampled_from(["observation", "action"]))]
        faults.append("missing")
    if n and draw(st.integers(0, 6)) == 0:  # a next observation of another width (with or without a done key)
        td.set(("next", "observation"), torch.randn(n, d + draw(st.sampled_from([-1, 1, 2])), generator=g)
               if d > 1 else torch.randn(n, 2, generator=g))
        faults.append("next_shape")
    if n and draw(st.booleans()):  # done flags, some D4RL-style zeroed next states
        done = torch.rand(n, 1, generator=g) < 0.2
        td.set(("next", "done"), done)
        td.set(("next", "terminated"), done.clone())
        if ("next", "observation") in td.keys(True) and draw(st.booleans()):
            nx = td.get(("next", "observation")).clone()
            nx[done.squeeze(-1)] = 0
            td.set(("next", "observation"), nx)
    if n > 1 and draw(st.booleans()):
        td = td[torch.randperm(n, generator=g)]
    storage = draw(st.sampled_from(["tensor", "memmap"]))
    ndim = 2 if n and n % 4 == 0 and draw(st.booleans()) else 1
    return td, A, B, storage, ndim, faults


def same(a: TensorDict, b: TensorDict) -> bool:
    """Bit-equal leaves (NaN equals NaN), the same keys."""
    ka, kb = set(a.keys(True, True)), set(b.keys(True, True))
    if ka != kb:
        return False
    for k in ka:
        x, y = a.get(k), b.get(k)
        if x.shape != y.shape or x.dtype != y.dtype:
            return False
        if x.is_floating_point():
            if not torch.equal(torch.isnan(x), torch.isnan(y)) or not torch.equal(x.nan_to_num(0.0), y.nan_to_num(0.0)):
                return False
        elif not torch.equal(x, y):
            return False
    return True


def make_rb(td, storage, ndim, tmp):
    n = td.shape[0]
    cap = max(n, 1)
    kwargs = dict(ndim=2) if ndim == 2 else {}
    st_ = LazyTensorStorage(cap, **kwargs) if storage == "tensor" else LazyMemmapStorage(cap, scratch_dir=tmp, **kwargs)
    rb = TensorDictReplayBuffer(storage=st_, batch_size=8)
    if n:
        rb.extend(td.reshape(4, n // 4) if ndim == 2 else td)
    return rb


@settings(max_examples=500 * SCALE, **CAMPAIGN)
@given(buffers(), st.sampled_from(["backtrack", "disturbed_action"]), st.sampled_from(["one_step", "newton"]),
       st.sampled_from([None, 0.05, 1.0]))
def test_buffers(case, technique, solver, epsilon):
    td, A, B, storage, ndim, faults = case
    caller = td.clone()
    with tempfile.TemporaryDirectory() as tmp:
        rb = make_rb(td, storage, ndim, tmp)
        before = rb.storage[:].clone() if len(rb) else None

        def run():
            aug = CCILAugment(technique, solver=solver, epsilon=epsilon, num_labels=2, delta=0.1,
                              dynamics=linear_dynamics(A, B), chunk_size=7, seed=3, progress=False).fit(rb)
            labels = aug.generate(rb)
            again = aug.generate(rb)
            out = aug.write_labels(rb, include_expert=True)
            return aug, labels, again, out

        res = outcome("buffers", run)
        assert same(td, caller), "the caller's data was mutated"
        if res is None:
            # a clear error is right for a bad input or a buffer with no usable row (empty, or every row a
            # D4RL-style zeroed done row), never for a good one
            if not faults and td.shape[0] > 0 and bool(usable_rows(td).any()):
                TALLY[("buffers", "valid input rejected")] += 1
                raise AssertionError(f"a valid buffer was refused ({technique}, {solver}, epsilon={epsilon})")
            return
        assert not {"dtype", "missing", "next_shape"} & set(faults), f"bad input {faults} accepted silently"
        aug, labels, again, out = res
        flat = rb.storage[:].reshape(-1)
        assert same(rb.storage[:], before), "the storage was mutated"
        assert same(labels, again), "same seed, other labels"
        c = aug.counts
        assert c.generated == c.accepted + c.rejected + c.unconverged + c.nonfinite + c.unusable + c.discontinuous
        assert labels.shape[0] == c.accepted
        for key in ("observation", "action", ("next", "observation")):
            assert torch.isfinite(labels[key]).all(), "a non-finite label was written"
        if epsilon is not None and labels.shape[0]:
            assert (labels["ccil", "distance"] <= epsilon + 1e-6).all()
        src = labels["ccil", "source_index"]
        assert ((src >= 0) & (src < flat.shape[0])).all()
        if labels.shape[0]:
            target = flat["observation"] if technique == "backtrack" else flat["next", "observation"]
            got = labels["next", "observation"]
            assert torch.equal(got, target[src].to(got.dtype)), "source_index is wrong"
        written = out.storage[:] if len(out) else None
        per = 2 if technique == "disturbed_action" else 1
        assert len(out) <= flat.shape[0] * (1 + per), "written past the allocation"
        if written is not None:
            expert = written[~written["is_corrective"]]
            e_src = expert["ccil", "source_index"]
            for key in ("observation", "action"):
                assert torch.equal(expert[key], flat[key][e_src]), "expert rows changed"
        # the transform path on the same buffer, with this augmenter and with one fitted elsewhere (a flat
        # TensorDict of the same rows: the layout checks must hold on the buffer sampled, not the one fitted)
        elsewhere = CCILAugment(technique, solver=solver, epsilon=epsilon, num_labels=2, delta=0.1,
                                dynamics=linear_dynamics(A, B), chunk_size=7, seed=3, progress=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            elsewhere.fit(flat.clone())
        for name, transform in (("transform", aug), ("fitted elsewhere", elsewhere)):
            rb2 = make_rb(td, storage, ndim, os.path.join(tmp, name.replace(" ", "-")))
            rb2.append_transform(transform)
            check_sampled(rb2, outcome(f"buffers: {name}", lambda: rb2.sample()))


def check_sampled(rb2, batch) -> None:
    """A sampled [B, 1 + k] batch: finite valid labels, and TorchRL's index naming each column's source row."""
    if batch is not None:
        valid = batch.get(CCIL_MASK_KEY)
        assert torch.isfinite(batch["observation"][valid].float()).all()
        # TorchRL writes the sampler's index after the transform: it must still name each column's source row
        expert, index = batch[:, 0], batch["index"]
        assert index.shape[:2] == batch.shape and (index == index[:, :1]).all(), "the sampled index is wrong"
        stored = rb2.storage[:]["observation"]
        rows = stored[tuple(expert["index"].unbind(-1))] if stored.ndim == 3 else stored[expert["index"]]
        assert torch.equal(expert["observation"], rows), "the sampled index names other rows"


# ------------------------------------------------------------------ non-buffers
NOT_BUFFERS = st.one_of(
    st.text(max_size=8), st.binary(max_size=4), st.lists(st.floats(allow_nan=False), max_size=3),
    st.dictionaries(st.sampled_from(["observation", "action"]), st.just(np.zeros((4, 2)))),
    st.builds(lambda r, c: np.zeros((r, c)), st.integers(0, 5), st.integers(1, 3)), st.integers(), st.none(),
    st.just(torch.zeros(4, 3)), st.just(object()),
)
ENTRY_POINTS = ["fit", "generate", "write_labels", "row_ranges", "build_label_cache", "calibrate", "forward",
                "fit_dynamics", "measure_dynamics", "select_dynamics"]


@settings(max_examples=150 * SCALE, **CAMPAIGN)
@given(st.sampled_from(ENTRY_POINTS), NOT_BUFFERS)
def test_non_buffers(entry, arg):
    """Whatever is passed where a buffer or TensorDict belongs, the entry point names it before any work."""
    n, d = 16, 2
    s_, a_ = torch.randn(n, d), torch.randn(n, 1)
    td = TensorDict(observation=s_, action=a_, next=TensorDict(observation=s_ + 0.1 * a_, batch_size=[n]),
                    batch_size=[n])
    model = linear_dynamics(0.1 * torch.eye(d), 0.1 * torch.ones(d, 1))
    aug = CCILAugment("backtrack", dynamics=model, progress=False).fit(td)
    calls = entry_point_calls(aug, model, arg)
    result = outcome("non-buffers", calls[entry])
    assert result is None, f"{entry}({type(arg).__name__}) was accepted"


# ------------------------------------------------------------------ options
OPTION_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 100), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4), st.lists(st.integers(-2, 64), max_size=3), st.just(np.float32(0.5)), st.just((16, 16)),
)
OPTIONS = ["technique", "solver", "epsilon", "num_labels", "delta", "label_ratio", "tol", "max_iter",
           "bound_percentile", "slack_threshold", "chunk_size", "seed", "hidden_sizes", "activation", "lipschitz",
           "L", "lam", "sigma", "epochs", "batch_size", "lr", "val_fraction", "patience", "cache_labels"]


@settings(max_examples=300 * SCALE, **CAMPAIGN)
@given(st.sampled_from(OPTIONS), OPTION_VALUES)
def test_options(name, value):
    def run():
        return CCILAugment(**{"technique": "backtrack", name: value, "progress": False}
                           if name != "technique" else {name: value, "progress": False})

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run()
        TALLY[("options", "ok")] += 1
    except CLEAR as e:
        TALLY[("options", "clear error")] += 1
        assert name.split("_")[0].lower() in str(e).lower() or name in str(e), f"{name}={value!r}: {e}"
    except Exception as e:  # noqa: BLE001
        TALLY[("options", "crash")] += 1
        raise AssertionError(f"{name}={value!r}: {type(e).__name__}: {e}") from e


# ------------------------------------------------------------------ user models
class UserModel(torch.nn.Module):
    def __init__(self, kind):
        super().__init__()
        self.kind = kind

    def forward(self, obs, act):
        out = obs + 0.1 * act.sum(-1, keepdim=True)
        if self.kind == "shape":
            return out[..., :1]
        if self.kind == "float64":
            return out.double()
        if self.kind == "nan":
            return out * float("nan")
        if self.kind == "batch":
            return out[:1]
        return out


@settings(max_examples=100 * SCALE, **CAMPAIGN)
@given(st.sampled_from(["ok", "shape", "float64", "nan", "batch", "wrong_key"]), st.integers(2, 3))
def test_user_models(kind, d):
    from tensordict.nn import TensorDictModule

    n = 16
    s, a = torch.randn(n, d), torch.randn(n, 1)
    td = TensorDict(observation=s, action=a, next=TensorDict(observation=s + 0.1 * a, batch_size=[n]), batch_size=[n])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=4)
    rb.extend(td)
    out_key = "prediction" if kind == "wrong_key" else ("next", "observation")
    model = TensorDictModule(UserModel(kind), in_keys=["observation", "action"], out_keys=[out_key])

    def run():
        aug = CCILAugment("backtrack", dynamics=model, progress=False).fit(rb)
        return aug.generate(rb)

    labels = outcome("user models", run)
    if labels is not None:
        assert kind == "ok", f"a {kind} model was accepted"
        assert torch.isfinite(labels["observation"]).all()


# ------------------------------------------------------------------ pickles
ARRAYS = st.one_of(
    st.builds(lambda t, d: np.random.default_rng(0).normal(size=(t, d)), st.integers(0, 6), st.integers(1, 3)),
    st.just(np.zeros((3, 2), dtype=np.float32)), st.just([[1.0, 2.0], [3.0]]), st.just("text"),
    st.just(np.full((3, 2), 1e300)), st.just(np.array([[np.nan, 1.0]] * 3)), st.just(None),
)
TRAJ = st.one_of(
    st.fixed_dictionaries({"observations": ARRAYS, "actions": ARRAYS}),
    st.fixed_dictionaries({"observations": ARRAYS}), st.just(42), st.just([1, 2]),
    st.fixed_dictionaries({"observations": ARRAYS, "actions": ARRAYS, "terminals": st.sampled_from(
        [True, False, [0, 1], np.zeros(10)])}),
)


@settings(max_examples=150 * SCALE, **CAMPAIGN)
@given(st.one_of(st.lists(TRAJ, max_size=3), TRAJ, st.just(b"not a pickle"), st.just(b"\x80\x04")),
       st.booleans())
def test_pickles(obj, allow):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "demo.pkl")
        with open(path, "wb") as f:
            if isinstance(obj, bytes):
                f.write(obj)
            else:
                pickle.dump(obj, f)
        td = outcome("pickles", lambda: load_pickle_trajectories(path, allow_pickle=allow))
        if td is not None:
            assert allow, "a pickle was read without the opt-in"
            assert td.shape[0] > 0
            for key in ("observation", "action", ("next", "observation")):
                assert td[key].dtype == torch.float32


# ------------------------------------------------------------------ env factories
@settings(max_examples=100 * SCALE, **CAMPAIGN)
@given(st.sampled_from(["pendulum", "pendulum-wall", "nosuch", ["pendulum"], None]),
       st.sampled_from([(), [3], [-1], "abc", [2.5], 2, [2, 2]]),
       st.sampled_from([None, 0, 7, "x", 1.5]), st.sampled_from([0.0, 0.01, float("nan"), -1.0, 2.0]))
def test_env_factories(task, batch_size, seed, noise):
    env = outcome("env factories", lambda: make_env(task, batch_size=batch_size, seed=seed, obs_noise=noise))
    if env is not None:
        td = env.rollout(2)
        assert torch.isfinite(td["next", "observation"]).all()
