"""CCILAugment on TorchRL replay buffers: contract, both storages, techniques, solvers, paths."""

import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.modules import MLP, Actor
from torchrl.objectives import BCLoss

from torchrl_ccil import (
    CCIL_MASK_KEY,
    CCILAugment,
    ConstantObservationWarning,
    ExtrapolatedActionWarning,
    ModelSkillWarning,
    SolverErrorWarning,
)
from torchrl_ccil.data import TransitionError, trajectories_to_tensordict
from torchrl_ccil.validation import OptionError

from conftest import jump_transitions, linear_dynamics, linear_transitions

FAST = dict(hidden_sizes=(32, 32), epochs=5, progress=False)
LABEL_KEYS = {"observation", "action", ("next", "observation"), "is_corrective"}
CCIL_KEYS = {"distance", "residual", "bound", "converged", "source_index", "iterations", "valid"}


def make_rb(td, storage="tensor", tmp_path=None, batch_size=32):
    st = LazyTensorStorage(len(td)) if storage == "tensor" else LazyMemmapStorage(len(td), scratch_dir=tmp_path)
    rb = TensorDictReplayBuffer(storage=st, batch_size=batch_size)
    rb.extend(td)
    return rb


@pytest.fixture(scope="module")
def demos():
    td, A, B = linear_transitions(n=400, d=3, k=2, seed=5)
    return td, A, B


def keys_of(td):
    return {k for k in td.keys(include_nested=True, leaves_only=True)}


@pytest.mark.parametrize("storage", ["tensor", "memmap"])
@pytest.mark.parametrize("technique", ["backtrack", "disturbed_action"])
@pytest.mark.parametrize("solver", ["one_step", "newton", "fixed_point"])
def test_generate_and_sample_everywhere(storage, technique, solver, demos, tmp_path):
    td, _, _ = demos
    rb = make_rb(td, storage, tmp_path)
    before = rb.storage[:].clone()
    aug = CCILAugment(technique, solver=solver, epsilon=1.0, num_labels=3, delta=0.05, seed=1, **FAST).fit(rb)
    labels = aug.generate(rb)
    per_row = 3 if technique == "disturbed_action" else 1
    c = aug.counts
    assert c.generated == 400 * per_row
    assert c.generated == c.accepted + c.rejected + c.unconverged + c.nonfinite + c.unusable + c.discontinuous
    assert labels.batch_size == (c.accepted,) and c.accepted > 0
    assert LABEL_KEYS <= keys_of(labels)
    assert {("ccil", k) for k in CCIL_KEYS} <= keys_of(labels)
    assert labels["is_corrective"].all() and labels["ccil", "converged"].all()
    assert (labels["ccil", "distance"] <= 1.0).all()
    src = before[labels["ccil", "source_index"]]
    torch.testing.assert_close(labels["ccil", "distance"], (labels["observation"] - src["observation"]).norm(dim=-1))
    if technique == "backtrack":
        assert torch.equal(labels["next", "observation"], src["observation"])
        assert torch.equal(labels["action"], src["action"])
    else:
        assert torch.equal(labels["next", "observation"], src["next", "observation"])
        noise = labels["action"] - src["action"]
        assert 0.03 < noise.std().item() < 0.07
    if solver != "one_step":
        assert (labels["ccil", "residual"] <= aug.label_config.tol).all()
    # expert data bit-identical after generate
    assert (rb.storage[:] == before).all()

    rb.append_transform(aug)
    batch = rb.sample()
    assert batch.batch_size == (32, 2)
    assert (rb.storage[:] == before).all()
    expert = batch[:, 0]
    idx = expert["index"]
    for key in ("observation", "action", ("next", "observation")):
        assert torch.equal(expert[key], before[idx][key])  # bit-identical expert rows
    assert not expert["is_corrective"].any() and expert[CCIL_MASK_KEY].all()
    lab = batch[:, 1]
    assert lab["is_corrective"].all()
    assert torch.isfinite(lab["observation"]).all()
    # BCLoss trains on the batch as it is, masking rejected labels
    actor = Actor(MLP(in_features=3, out_features=2, num_cells=[16]), in_keys=["observation"])
    loss = BCLoss(actor)
    loss.loss_mask_key = CCIL_MASK_KEY
    value = loss(batch)["loss_bc"]
    value.backward()
    assert torch.isfinite(value)


def test_rejected_labels_are_counted_masked_and_never_written(demos):
    td, _, _ = demos
    rb = make_rb(td)
    aug = CCILAugment("backtrack", epsilon=1e-9, **FAST).fit(rb)
    labels = aug.generate(rb)
    assert labels.batch_size == (0,)
    assert aug.counts.rejected == 400 and aug.counts.accepted == 0
    rb.append_transform(aug)
    batch = rb.sample()
    lab = batch[:, 1]
    assert not lab[CCIL_MASK_KEY].any()
    # a rejected row repeats the expert row (masked), so no invented state is in the batch
    assert torch.equal(lab["observation"], batch[:, 0]["observation"])
    assert aug.sample_counts.rejected == 32


def test_nonfinite_solver_steps_are_rejected_and_counted(demos):
    td, A, B = demos

    class Poisoned(nn.Module):
        def forward(self, s, a):
            out = s + s @ A.T + a @ B.T
            return torch.where(s[:, :1] > 1.0, torch.full_like(out, float("nan")), out)

    dyn = TensorDictModule(Poisoned(), in_keys=["observation", "action"], out_keys=[("next", "observation")])
    clean = td[td["observation"][:, 0] <= 1.0]
    rb = make_rb(td)
    n_bad = int((td["observation"][:, 0] > 1.0).sum())
    # without the residual, only f(s_t, a_t) is evaluated: exactly the poisoned rows fail
    aug = CCILAugment("backtrack", dynamics=dyn, compute_residual=False, progress=False).fit(make_rb(clean))
    labels = aug.generate(rb)
    assert aug.counts.nonfinite == n_bad > 0
    assert labels.batch_size == (400 - n_bad,)
    # with it, a label whose residual check lands in the poisoned region fails too
    aug = CCILAugment("backtrack", dynamics=dyn, progress=False).fit(make_rb(clean))
    labels = aug.generate(rb)
    assert aug.counts.nonfinite >= n_bad and aug.counts.accepted + aug.counts.nonfinite == 400
    assert torch.isfinite(labels["observation"]).all() and torch.isfinite(labels["ccil", "residual"]).all()


def test_newton_unconverged_labels_are_counted(demos):
    td, _, _ = demos
    rb = make_rb(td)
    aug = CCILAugment("backtrack", solver="newton", tol=1e-12, max_iter=1, **FAST).fit(rb)
    labels = aug.generate(rb)
    assert aug.counts.unconverged > 0
    assert labels.batch_size == (aug.counts.accepted,)


def test_episode_boundaries_and_zeroed_rows(demos):
    td, _, _ = demos
    data = td.clone()
    data["next", "done"] = torch.zeros(400, 1, dtype=torch.bool)
    data["next", "done"][99::100] = True
    data["next", "observation"][99::100] = 0.0  # D4RL's zeroed final rows
    rb = make_rb(data)
    aug = CCILAugment("disturbed_action", num_labels=2, **FAST).fit(rb)
    labels = aug.generate(rb)
    assert aug.report.n_train + aug.report.n_val == 396
    assert aug.counts.unusable == 8
    assert not torch.isin(labels["ccil", "source_index"], torch.arange(99, 400, 100)).any()
    crossing = trajectories_to_tensordict(
        [{"observations": torch.randn(11, 3).numpy(), "actions": torch.randn(10, 2).numpy()}]
    )
    crossing["next", "step_count"][4] = 0
    with pytest.raises(TransitionError, match="cross an episode end"):
        aug.generate(make_rb(crossing))


def test_given_dynamics_is_calibrated_once_and_bounds_hold():
    # true f(s, a) = A s + B a; the model is slightly wrong (Â = A + 0.03 I)
    td, A, B = linear_transitions(n=500, d=3, k=1, seed=7, A=0.1 * torch.eye(3), B=torch.tensor([[0.3], [0.0], [-0.2]]))
    A_hat = A + 0.03 * torch.eye(3)
    rb = make_rb(td)
    for technique in ("backtrack", "disturbed_action"):
        for solver in ("one_step", "newton", "fixed_point"):
            aug = CCILAugment(
                technique, solver=solver, dynamics=linear_dynamics(A_hat, B), num_labels=4, delta=0.1,
                bound_percentile=100, progress=False,
            ).fit(rb)
            assert aug.report.train_error["p100"] > 0
            labels = aug.generate(rb)
            s_g = labels["observation"]
            true_err = (s_g @ (A_hat - A).T).norm(dim=-1)  # ‖f(s_G, a) − f̂(s_G, a)‖
            assert (true_err <= labels["ccil", "bound"] + 1e-5).all(), technique


def test_exact_per_label_constants(demos):
    td, A, B = demos
    rb = make_rb(td)
    aug = CCILAugment("disturbed_action", dynamics=linear_dynamics(A, B), num_labels=2, delta=0.1,
                      bound_lipschitz="exact", progress=False).fit(rb)
    labels = aug.generate(rb)
    ks, ka = torch.linalg.matrix_norm(A, ord=2), torch.linalg.matrix_norm(B, ord=2)
    noise = (labels["action"] - td["action"][labels["ccil", "source_index"]]).norm(dim=-1)
    expected = ka * noise + (1 + ks) * labels["ccil", "distance"] + labels["ccil", "residual"]
    torch.testing.assert_close(labels["ccil", "bound"], expected, rtol=1e-4, atol=1e-6)


def test_determinism_under_a_seed(demos):
    td, _, _ = demos
    runs = []
    for _ in range(2):
        rb = make_rb(td)
        aug = CCILAugment("disturbed_action", num_labels=2, delta=0.1, seed=11, **FAST).fit(rb)
        runs.append((aug.generate(rb), aug.forward(td[:16].clone())))
    assert (runs[0][0] == runs[1][0]).all()
    assert (runs[0][1] == runs[1][1]).all()
    # a different seed gives different action noise
    rb = make_rb(td)
    other = CCILAugment("disturbed_action", num_labels=2, delta=0.1, seed=12, **FAST).fit(rb).generate(rb)
    assert not torch.equal(other["action"][:10], runs[0][0]["action"][:10])


def test_fresh_noise_every_sample_and_label_ratio(demos):
    td, _, _ = demos
    rb = make_rb(td)
    aug = CCILAugment("disturbed_action", delta=0.1, label_ratio=4, **FAST).fit(rb)
    rows = td[:8].clone()
    first, second = aug.forward(rows.clone()), aug.forward(rows.clone())
    assert first.batch_size == (8, 5)
    assert not torch.equal(first[:, 1:]["action"], second[:, 1:]["action"])
    assert torch.equal(first[:, 0]["action"], rows["action"])


def test_plain_replay_buffer_and_extra_keys(demos):
    td, _, _ = demos
    data = td.clone()
    data["next", "reward"] = torch.ones(400, 1)
    rb = ReplayBuffer(storage=LazyTensorStorage(400), batch_size=16)
    rb.extend(data)
    aug = CCILAugment("backtrack", **FAST).fit(rb)
    rb.append_transform(aug)
    batch = rb.sample()
    assert batch.batch_size == (16, 2)
    assert (batch[:, 0]["next", "reward"] == 1).all()
    assert (batch[:, 1]["next", "reward"] == 0).all()  # unknown for a label: not invented


@pytest.mark.parametrize("include_expert", [False, True])
def test_offline_write_labels(include_expert, demos, tmp_path):
    td, _, _ = demos
    rb = make_rb(td, "memmap", tmp_path / "src")
    aug = CCILAugment("disturbed_action", num_labels=2, delta=0.05, epsilon=1.0, **FAST).fit(rb)
    out = aug.write_labels(rb, include_expert=include_expert)
    assert isinstance(out.storage, LazyMemmapStorage)
    stored = out.storage[:]
    n_expert = 400 if include_expert else 0
    assert len(out) == aug.counts.accepted + n_expert
    assert int((~stored["is_corrective"]).sum()) == n_expert
    if include_expert:
        exp = stored[~stored["is_corrective"]]
        order = exp["ccil", "source_index"]
        assert torch.equal(exp["observation"], td["observation"][order])
        assert torch.equal(exp["next", "observation"], td["next", "observation"][order])
    # the written buffer trains with BCLoss as it is
    actor = Actor(MLP(in_features=3, out_features=2, num_cells=[16]), in_keys=["observation"])
    loss = BCLoss(actor)
    loss.loss_mask_key = CCIL_MASK_KEY
    assert torch.isfinite(loss(out.sample(64))["loss_bc"])
    # into a user-given buffer
    dst = TensorDictReplayBuffer(storage=LazyTensorStorage(2000), batch_size=8)
    aug.write_labels(rb, dst)
    assert len(dst) == aug.counts.accepted


def test_write_labels_never_overwrites_rows(demos, tmp_path):
    """A full TorchRL storage wraps around: an out too small for what a call may write, or the source buffer
    itself, would lose rows silently, so both are refused before anything is written."""
    td, _, _ = demos
    rb = make_rb(td, "tensor", tmp_path / "src")
    aug = CCILAugment("disturbed_action", num_labels=2, delta=0.05, epsilon=1.0, **FAST).fit(rb)
    before = rb.storage[:].clone()
    with pytest.raises(OptionError, match="out is rb's own storage"):
        aug.write_labels(rb, rb)
    assert len(rb) == 400 and (rb.storage[:] == before).all()
    small = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=8)
    small.extend(td[:10].select("observation", "action"))
    with pytest.raises(OptionError, match=r"room for 990 more rows \(capacity 1000, 10 filled\) and this call may "
                                          r"write 1200 \(400 rows × \(2 labels \+ the expert row\)\).*at least 1210"):
        aug.write_labels(rb, small, include_expert=True)
    assert len(small) == 10
    exact = TensorDictReplayBuffer(storage=LazyTensorStorage(1200), batch_size=8)  # room for the most it may write
    aug.write_labels(rb, exact, include_expert=True)
    assert len(exact) == aug.counts.accepted + 400
    assert torch.equal(exact.storage[:][~exact.storage[:]["is_corrective"]]["observation"], td["observation"])


def test_bad_inputs_raise_clearly(demos, tmp_path):
    td, _, _ = demos
    with pytest.raises(TransitionError, match="empty"):
        CCILAugment(**FAST).fit(TensorDictReplayBuffer(storage=LazyTensorStorage(10)))
    with pytest.raises(TransitionError, match="missing key"):
        CCILAugment(**FAST).fit(make_rb(td.exclude("action")))
    with pytest.raises(RuntimeError, match="not fitted"):
        CCILAugment(**FAST).generate(make_rb(td))
    with pytest.raises(TypeError, match="unknown option"):
        CCILAugment(hiden_sizes=(3,))
    with pytest.raises(ValueError, match="technique"):
        CCILAugment("forward")
    with pytest.raises(ValueError, match="solver"):
        CCILAugment(solver="lbfgs")
    with pytest.raises(ValueError, match="label_ratio"):
        CCILAugment("backtrack", label_ratio=3)
    aug = CCILAugment(**FAST).fit(make_rb(td))
    other, _, _ = linear_transitions(n=50, d=4, k=2)
    with pytest.raises(TransitionError, match="dynamics model expects 3"):
        aug.generate(make_rb(other))
    nan = td.clone()
    nan["observation"][7, 0] = float("nan")
    with pytest.raises(TransitionError, match="NaN/inf"):
        aug.generate(make_rb(nan))
    with pytest.warns(UserWarning, match="casting"):
        aug.generate(make_rb(td.clone().apply(lambda x: x.double())))
    with pytest.raises(TransitionError, match=r"\[B\]"):
        aug.forward(td[:8].reshape(2, 4))


def test_the_01_slack_model_discards_discontinuous_regions():
    td = jump_transitions()
    n = td.shape[0]
    rb = make_rb(td)
    opts = dict(
        lipschitz="slack_lipschitz", L=0.5, sigma=0.2, slack_baseline=1.0, beta=1.0, slack_weight=0.1,
        hidden_sizes=(64, 64), epochs=100, patience=1000, progress=False,
    )
    aug = CCILAugment("backtrack", **opts).fit(rb)
    labels = aug.generate(rb)
    c = aug.counts
    assert c.discontinuous > 0
    assert c.generated == c.accepted + c.rejected + c.unconverged + c.nonfinite + c.unusable + c.discontinuous
    src = td["observation"][labels["ccil", "source_index"], 0]
    dropped = torch.ones(n, dtype=torch.bool)
    dropped[labels["ccil", "source_index"]] = False
    # what is dropped sits at the jump; what is kept is mostly away from it
    assert td["observation"][dropped, 0].abs().max() < 0.75
    assert (src.abs() > 0.5).float().mean() > 0.7
    off = CCILAugment("backtrack", slack_threshold=None, dynamics=aug.dynamics, progress=False).fit(rb)
    off.generate(rb)
    assert off.counts.discontinuous == 0 and off.counts.accepted == n


@pytest.mark.parametrize("technique", ["backtrack", "disturbed_action"])
def test_transform_path_host_syncs(technique, demos, monkeypatch):
    """One host sync per sampled batch (the input-validation flag), none for the counts:
    on CUDA the sample-time path never waits on the device otherwise."""
    td, _, _ = demos
    rb = make_rb(td)
    aug = CCILAugment(technique, epsilon=1.0, num_labels=2, **FAST).fit(rb)
    batch = rb.sample()
    aug(batch)  # warm-up
    syncs = []
    for name in ("__bool__", "item", "tolist", "__int__", "__float__", "nonzero", "cpu", "numpy"):
        orig = getattr(torch.Tensor, name)

        def counted(self, *a, _orig=orig, _name=name, **kw):
            syncs.append(_name)
            return _orig(self, *a, **kw)

        monkeypatch.setattr(torch.Tensor, name, counted)
    out = aug(batch)
    monkeypatch.undo()
    assert out.shape == (32, 2)
    assert syncs == ["__bool__"], syncs
    before = aug.sample_counts.generated
    aug(batch)
    assert aug.sample_counts.generated == before + 32  # counts read lazily, still exact


def test_label_cache_matches_fresh_labels_and_detects_stale_rows(demos):
    td, _, _ = demos
    rb = make_rb(td, batch_size=64)
    fresh = CCILAugment("backtrack", epsilon=0.05, **FAST).fit(rb)
    cached = CCILAugment("backtrack", epsilon=0.05, dynamics=fresh.dynamics, cache_labels=True, progress=False)
    cached.calibrate(rb)
    assert cached._cache is not None and cached._cache["observation"].shape[0] == len(rb)
    batch = rb.sample()
    a, b = fresh(batch.clone()), cached(batch.clone())
    assert torch.equal(a[:, 0]["observation"], b[:, 0]["observation"])  # expert rows untouched
    torch.testing.assert_close(a[:, 1]["observation"], b[:, 1]["observation"], atol=1e-5, rtol=0)
    assert torch.equal(a[CCIL_MASK_KEY], b[CCIL_MASK_KEY])
    assert fresh.sample_counts == cached.sample_counts
    # rows that changed in storage (or carry no index) are solved afresh, never served stale
    stale = batch.clone()
    stale["observation"] = stale["observation"] + 0.5
    torch.testing.assert_close(cached(stale.clone())[:, 1]["observation"], fresh(stale.clone())[:, 1]["observation"],
                               atol=1e-5, rtol=0)
    torch.testing.assert_close(cached(batch.exclude("index"))[:, 1]["observation"], a[:, 1]["observation"],
                               atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="backtrack"):
        CCILAugment("disturbed_action", cache_labels=True)


@pytest.mark.parametrize("scale, solver, share", [(2.0, "one_step", 2.0), (2.0, "newton", 0.0),
                                                  (0.01, "one_step", 0.01)])
def test_labels_that_are_mostly_solver_error_are_measured_and_warned(scale, solver, share):
    """``label_summary.solver_share`` (mean residual / mean offset) is exact on a linear model, s' = s + scale·s:
    one-step backtrack puts s_G at s − f(s) = (1 − scale)·s, missing its target by scale²·‖s‖, an exact solve
    at s / (1 + scale). One ``SolverErrorWarning`` per pass where the one-step error dominates, none otherwise;
    the summary survives a state_dict round trip."""
    A, B = scale * torch.eye(3), torch.zeros(3, 1)
    td, _, _ = linear_transitions(n=64, d=3, k=1, A=A, B=B)
    rb = make_rb(td)
    aug = CCILAugment("backtrack", solver=solver, epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(rb)
    for run in (aug.generate, aug.write_labels):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            run(rb)
        summary = aug.label_summary
        assert summary.labels == 64
        assert summary.distance_mean == pytest.approx((td["observation"].norm(dim=-1) * scale / (
            1.0 if solver == "one_step" else 1.0 + scale)).double().mean().item(), rel=1e-4)
        assert summary.solver_share == pytest.approx(share, abs=1e-4)
        warned = [w for w in caught if issubclass(w.category, SolverErrorWarning)]
        assert len(warned) == int(solver == "one_step" and share >= 0.5)
        if warned:
            assert "solver='fixed_point'" in str(warned[0].message)
    restored = CCILAugment("backtrack", solver=solver, epsilon=None, dynamics=linear_dynamics(A, B), progress=False)
    restored.load_state_dict(aug.state_dict())
    assert restored.label_summary == aug.label_summary


def test_sampling_path_summarizes_its_labels_like_generate():
    """``sample_summary`` over sampled batches: the same solver share as ``generate`` on the same linear model."""
    A, B = 2.0 * torch.eye(3), torch.zeros(3, 1)
    td, _, _ = linear_transitions(n=64, d=3, k=1, A=A, B=B)
    rb = make_rb(td, batch_size=16)
    aug = CCILAugment("backtrack", solver="one_step", epsilon=None, dynamics=linear_dynamics(A, B),
                      progress=False).fit(rb)
    rb.append_transform(aug)
    for _ in range(3):
        rb.sample()
    assert aug.sample_summary.labels == 48 and aug.sample_summary.solver_share == pytest.approx(2.0, rel=1e-4)
    state = aug.state_dict()
    aug.reset_sample_counts()
    assert aug.sample_summary.labels == 0
    aug.load_state_dict(state)
    assert aug.sample_summary.labels == 48


def test_observation_dims_constant_in_the_demos_are_reported_and_warned():
    """A dim that never changes (MetaWorld's unused object slots) is listed in the report, once, with a warning."""
    td, _, _ = linear_transitions(n=256, d=3, k=1)
    obs, nxt = td["observation"].clone(), td["next", "observation"].clone()
    obs[:, 1], nxt[:, 1] = 0.5, 0.5  # a slot the demonstrations never move
    td["observation"], td["next", "observation"] = obs, nxt
    with pytest.warns(ConstantObservationWarning, match="1 observation dims never change") as caught:
        aug = CCILAugment("backtrack", **FAST).fit(make_rb(td))
    assert sum(w.category is ConstantObservationWarning for w in caught) == 1
    assert aug.report.constant_observation_dims == [1]
    assert aug.report.to_dict()["constant_observation_dims"] == [1]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConstantObservationWarning)
        assert CCILAugment("backtrack", **FAST).fit(make_rb(linear_transitions(n=256, d=3, k=1)[0])).report \
            .constant_observation_dims == []


def test_a_model_no_better_than_nothing_changes_is_measured_and_warned():
    """``report.skill`` compares the model with predicting s' = s on the same rows; fit warns below half of it."""
    td, A, B = linear_transitions(n=256, d=3, k=1)
    step = (td["next", "observation"] - td["observation"]).norm(dim=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelSkillWarning)
        exact = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(A, B), progress=False).fit(make_rb(td))
    r = exact.report
    assert r.skill == pytest.approx(1.0, abs=1e-5) and r.beats_no_change == 1.0
    assert r.no_change_error["mean"] == pytest.approx(step.mean().item(), rel=1e-5)
    assert r.to_dict()["no_change_error"] == r.no_change_error
    assert r.skill_by_dim == pytest.approx([1.0, 1.0, 1.0], abs=1e-5)
    # a model that predicts no motion at all is exactly the baseline; one that predicts the opposite motion is worse
    for scale, skill in ((0.0, 0.0), (-1.0, -1.0)):
        with pytest.warns(ModelSkillWarning, match="nothing changes.*predicts the motion of 0 of the 3 moving dims"):
            aug = CCILAugment("backtrack", epsilon=None, dynamics=linear_dynamics(scale * A, scale * B),
                              progress=False).fit(make_rb(td))
        assert aug.report.skill == pytest.approx(skill, abs=1e-5) and aug.report.beats_no_change == 0.0
        # per dim, 1 − Σ(predicted − true step)² / Σ(true step)²: 0 for no motion, 1 − 2² for the opposite one
        assert aug.report.skill_by_dim == pytest.approx([1.0 - (1.0 - scale) ** 2] * 3, abs=1e-5)
    # a trained model reports the same comparison on its validation rows
    trained = CCILAugment("backtrack", hidden_sizes=(64, 64), epochs=60, progress=False).fit(make_rb(td))
    assert trained.report.no_change_error["mean"] > 0 and trained.report.skill > 0.5


def _bounded_buffer(n=256):
    td, A, B = linear_transitions(n=n, d=3, k=2)
    td["action"] = td["action"].clamp(-1, 1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=64)
    rb.extend(td)
    return td, rb, linear_dynamics(A, B)


@pytest.mark.parametrize("bounds", ["pair", "spec"])
def test_action_bounds_clip_disturbed_actions_on_both_paths(bounds):
    """With action_bounds every label's action is one the env can execute, its solve uses that action (the
    label is exactly the linear system's preimage of its target under it), and the clipped ones are counted."""
    from torchrl.data import Bounded

    td, rb, dyn = _bounded_buffer()
    given = (-1.0, 1.0) if bounds == "pair" else Bounded(-1.0, 1.0, shape=(2,))
    free = CCILAugment("disturbed_action", epsilon=None, num_labels=4, delta=0.5, dynamics=dyn, progress=False).fit(rb)
    with pytest.warns(ExtrapolatedActionWarning, match="outside the demonstrations' range"):
        unclipped = free.generate(rb)
    assert unclipped["action"].abs().max() > 1 and free.label_summary.clipped == 0
    low, high = (torch.tensor(b) for b in free.report.action_range)
    assert torch.equal(low, td["action"].amin(0)) and torch.equal(high, td["action"].amax(0))
    beyond = ((unclipped["action"] < low) | (unclipped["action"] > high)).any(-1)
    assert free.label_summary.beyond_data == int(beyond.sum()) > 0
    aug = CCILAugment("disturbed_action", epsilon=None, num_labels=4, delta=0.5, action_bounds=given, dynamics=dyn,
                      solver="newton", progress=False).fit(rb)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ExtrapolatedActionWarning)  # the data fills the box: nothing beyond it
        labels = aug.generate(rb)
    assert labels["action"].abs().max() <= 1 and aug.label_summary.beyond_data <= aug.label_summary.clipped
    outside = (unclipped["action"].abs() > 1).any(-1)  # the same noise stream: the same draws
    assert aug.label_summary.clipped == int(outside.sum()) > 0
    assert torch.equal(labels["action"][~outside], unclipped["action"][~outside])
    # the solve used the executed action: s_G + f(s_G, a) reaches the target
    pred = dyn(labels.select("observation", "action").clone())["next", "observation"]
    assert torch.allclose(pred, labels["next", "observation"], atol=1e-4)
    # the transform path clips and counts too, and the expert column is untouched
    rb.append_transform(aug)
    batch = rb.sample()
    assert batch["action"][:, 1:].abs().max() <= 1 and aug.sample_summary.clipped > 0
    assert torch.equal(batch["action"][:, 0], td["action"][batch["index"][:, 0]])
    width = 1 if bounds == "pair" else 2  # a spec gives one bound per dim
    assert CCILAugment(**aug.options()).action_bounds == ((-1.0,) * width, (1.0,) * width)


@pytest.mark.parametrize("bounds", ["pair", "spec"])
def test_state_bounds_reject_labels_outside_the_envs_states_on_both_paths(bounds):
    """A label whose state lies outside state_bounds is never written, counted as infeasible; every other label
    is the one labelling without bounds gives; the counts add up; an unbounded dim (inf) bounds nothing."""
    from torchrl.data import Bounded

    td, rb, dyn = _bounded_buffer()
    free = CCILAugment("backtrack", epsilon=None, dynamics=dyn, progress=False).fit(rb)
    all_labels = free.generate(rb)
    edge = float(all_labels["observation"][:, 0].quantile(0.8))  # a box that cuts off a fifth of the labels
    low, high = [-float("inf"), -float("inf"), -float("inf")], [edge, float("inf"), float("inf")]
    given = (low, high) if bounds == "pair" else Bounded(torch.tensor(low), torch.tensor(high), shape=(3,))
    aug = CCILAugment("backtrack", epsilon=None, dynamics=dyn, state_bounds=given, progress=False).fit(rb)
    labels = aug.generate(rb)
    outside = all_labels["observation"][:, 0] > edge
    assert aug.counts.infeasible == int(outside.sum()) > 0
    assert labels.shape[0] == all_labels.shape[0] - aug.counts.infeasible
    assert torch.equal(labels["observation"], all_labels["observation"][~outside])  # the others unchanged
    c = aug.counts.to_dict()
    assert c["generated"] == sum(v for k, v in c.items() if k != "generated")
    # the transform path: such labels are masked out of the batch and counted; expert rows untouched
    rb.append_transform(aug)
    batch = rb.sample()
    valid = batch[CCIL_MASK_KEY][:, 1:]
    assert (batch["observation"][:, 1:, 0][valid] <= edge).all()
    assert aug.sample_counts.infeasible == int((batch["observation"][:, 1:, 0] > edge).sum())
    assert torch.equal(batch["observation"][:, 0], td["observation"][batch["index"][:, 0]])
    twin = CCILAugment(**aug.options(), dynamics=dyn)  # a user-given model travels outside the options
    assert twin.state_bounds == aug.state_bounds
    # a state saved before this fate existed (one count fewer) loads, the new count at zero
    state = aug.state_dict()
    extra = next(k for k in state if k.endswith("_extra_state"))
    state[extra]["sample_tally"] = state[extra]["sample_tally"][:-1]
    state[extra]["counts"].pop("infeasible")
    twin.load_state_dict(state)
    assert twin.counts.infeasible == 0 and twin.sample_counts.infeasible == 0
    with pytest.raises(OptionError, match="NaN"):
        CCILAugment(state_bounds=([float("nan")], [1.0]))
    with pytest.raises(OptionError, match="2 values per side but the observations have 3"):
        CCILAugment("backtrack", epsilon=None, dynamics=dyn, state_bounds=([0, 0], [1, 1]), progress=False
                    ).fit(rb).generate(rb)


@pytest.mark.parametrize("bad, match", [((1.0, -1.0), "low > high"), ((-float("inf"), 1.0), "finite"),
                                        ((0.0,), r"\(low, high\)"), (([-1, -1, -1], [1, 1]), "one per")])
def test_bad_action_bounds_name_the_problem(bad, match):
    with pytest.raises((OptionError, TypeError), match=match):
        CCILAugment("disturbed_action", action_bounds=bad)


def test_action_bounds_of_the_wrong_width_are_refused_at_labelling():
    _, rb, dyn = _bounded_buffer()
    aug = CCILAugment("disturbed_action", epsilon=None, num_labels=2, delta=0.5,
                      action_bounds=([-1, -1, -1], [1, 1, 1]), dynamics=dyn, progress=False).fit(rb)
    with pytest.raises(OptionError, match="3 values per side but the actions have 2"):
        aug.generate(rb)
