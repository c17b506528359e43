"""Ensembles of dynamics models: one batched pass, disagreement that tracks the true error, label filtering."""

import io

import pytest
import torch
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil import CCILAugment, DynamicsConfig, fit_dynamics
from torchrl_ccil.dynamics import DynamicsModel
from torchrl_ccil.dynamics.ensemble import EnsembleResidualMLP
from torchrl_ccil.labels import FATES

from conftest import linear_transitions

OPTS = dict(hidden_sizes=(32, 32), epochs=15, progress=False, lipschitz="sampled")


def _buffer(td, storage=LazyTensorStorage):
    rb = TensorDictReplayBuffer(storage=storage(td.shape[0]), batch_size=64)
    rb.extend(td)
    return rb


def test_members_are_independent_and_run_batched():
    torch.manual_seed(0)
    net = EnsembleResidualMLP(3, 1, size=4, hidden_sizes=(8,))
    assert all(p.shape[0] == 4 for p in net.stacked)  # stacked parameters, no per-member modules
    z = torch.randn(4, 10, 4)
    out = net.member_outputs(z)
    assert out.shape == (4, 10, 3)
    assert not torch.allclose(out[0], out[1])  # different initializations
    # member k's output is an ordinary MLP's with member k's weights
    from torch.func import functional_call

    params_k = {n: p[2] for n, p in zip(net._names, net.stacked)}
    ref = functional_call(net._template[0], params_k, (z[2],))
    assert torch.allclose(out[2], ref * net.out_mask, atol=1e-6)


def test_disagreement_is_low_on_the_data_high_off_it_and_tracks_the_true_error():
    td, A, B = linear_transitions(3000, d=3, k=1, seed=1)
    model, report = fit_dynamics(td, DynamicsConfig(ensemble=5, **OPTS))
    assert isinstance(model.residual_net, EnsembleResidualMLP) and report.disagreement["p95"] > 0
    net = model.residual_net
    g = torch.Generator().manual_seed(2)

    def true_error(s, a):
        return (net.residual(s, a) - (s @ A.T + a @ B.T)).norm(dim=-1)

    s_on, a_on = td["observation"][:1000], td["action"][:1000]
    s_off = 4.0 + torch.randn(1000, 3, generator=g)  # far outside the data (N(0, 1))
    a_off = torch.randn(1000, 1, generator=g)
    with torch.no_grad():
        d_on, d_off = net.disagreement(s_on, a_on), net.disagreement(s_off, a_off)
        e_on, e_off = true_error(s_on, a_on), true_error(s_off, a_off)
    assert e_off.mean() > 2 * e_on.mean()  # the model is wrong off the data...
    assert d_off.mean() > 3 * d_on.mean()  # ...and the members say so
    d, e = torch.cat([d_on, d_off]), torch.cat([e_on, e_off])
    rank = lambda x: x.argsort().argsort().float()  # noqa: E731
    spearman = torch.corrcoef(torch.stack([rank(d), rank(e)]))[0, 1]
    assert spearman > 0.5


@pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage])
@pytest.mark.parametrize("technique", ["backtrack", "disturbed_action"])
def test_filtering_counts_add_up_on_both_paths(storage, technique):
    td, _, _ = linear_transitions(1500)
    rb = _buffer(td, storage)
    kw = dict(epsilon=2.0, num_labels=4, delta=0.3) if technique == "disturbed_action" else {}
    aug = CCILAugment(technique, ensemble=4, max_disagreement="p50", **kw, **OPTS).fit(rb)
    labels = aug.generate(rb)
    c = aug.counts
    assert c.generated == sum(getattr(c, f) for f in FATES)  # every candidate has exactly one fate
    assert c.uncertain > 0 and c.accepted == labels.shape[0]
    limit = aug.report.disagreement["p50"]
    assert (labels["ccil", "disagreement"] <= limit).all()  # nothing above the limit is ever written
    # the sampling path: the same rule, counted the same way
    rb.append_transform(aug)
    batch = rb.sample()
    lab = batch[:, 1:]
    valid = lab["ccil", "valid"]
    assert (lab["ccil", "disagreement"][valid] <= limit).all()
    s = aug.sample_counts
    assert s.generated == sum(getattr(s, f) for f in FATES) and s.uncertain == int((~valid).sum())
    assert (batch[:, 0]["ccil", "disagreement"] == 0).all()  # expert rows: data, not a model's prediction
    written = aug.write_labels(rb, include_expert=True).storage[:]
    expert = written[~written["is_corrective"]]
    assert (expert["ccil", "disagreement"] == 0).all() and torch.equal(expert["observation"], td["observation"])
    # an absolute limit below every spread rejects everything, as uncertain
    strict = CCILAugment(technique, dynamics=aug.dynamics, max_disagreement=1e-9, **kw, progress=False).fit(rb)
    assert strict.generate(rb).shape[0] == 0 and strict.counts.uncertain == strict.counts.generated


def test_ensemble_state_round_trips_and_single_models_refuse_filtering():
    td, _, _ = linear_transitions(800)
    rb = _buffer(td)
    aug = CCILAugment("backtrack", ensemble=3, max_disagreement="p90", **OPTS).fit(rb)
    buf = io.BytesIO()
    torch.save(aug.state_dict(), buf)
    buf.seek(0)
    fresh = CCILAugment("backtrack", ensemble=3, max_disagreement="p90", **OPTS)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert isinstance(fresh.dynamics, DynamicsModel) and isinstance(fresh.dynamics.residual_net, EnsembleResidualMLP)
    assert (fresh.generate(rb) == aug.generate(rb)).all()
    single = CCILAugment("backtrack", max_disagreement="p95", **OPTS).fit(rb)
    with pytest.raises(Exception, match="needs an ensemble"):
        single.generate(rb)


def test_a_slack_ensemble_shares_its_slack_network_and_still_flags_the_discontinuity():
    from conftest import jump_transitions

    rb = _buffer(jump_transitions(2000))
    aug = CCILAugment("backtrack", ensemble=3, hidden_sizes=(32, 32), epochs=40, lipschitz="slack", progress=False,
                      max_disagreement="p99").fit(rb)
    reg = aug.report.regularizer
    assert type(reg).__name__ == "SlackWeights" and isinstance(aug.dynamics.residual_net, EnsembleResidualMLP)
    aug.generate(rb)
    c = aug.counts
    assert c.generated == sum(getattr(c, f) for f in FATES)
    buf = io.BytesIO()
    torch.save(aug.state_dict(), buf)
    buf.seek(0)
    fresh = CCILAugment("backtrack", ensemble=3, hidden_sizes=(32, 32), lipschitz="slack", progress=False,
                        max_disagreement="p99")
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert (fresh.generate(rb) == aug.generate(rb)).all()
    with pytest.raises(Exception, match="max_disagreement must be one of"):
        CCILAugment(max_disagreement="q95")


def test_selection_by_the_bound_picks_the_model_the_bound_prefers():
    """Two candidates on a known linear system: an underfit one (1 epoch, 4 units) and a good one."""
    from torchrl_ccil.dynamics import bound_objective, paper_grid, select_dynamics

    td, _, _ = linear_transitions(2000, seed=3)
    bad = {"hidden_sizes": (4,), "epochs": 1, "lipschitz": "none", "lr": 1e-4}
    good = {"hidden_sizes": (32, 32), "epochs": 30, "lipschitz": "sampled", "L": 2.0}
    res = select_dynamics(td, [bad, good], technique="backtrack", base=DynamicsConfig(progress=False), progress=False)
    assert res.best == 1 and res.table[0]["epsilon"] > 3 * res.table[1]["epsilon"]
    for row in res.table:  # the score is the stated objective of the measured numbers
        assert row["objective"] == pytest.approx(bound_objective("backtrack", row["epsilon"], row["lipschitz"],
                                                                 res.step))
    assert res.step == pytest.approx(float((td["next", "observation"] - td["observation"]).norm(dim=-1).mean()),
                                     rel=1e-5)
    assert "★" in res.to_markdown().splitlines()[3]
    assert bound_objective("disturbed_action", 0.1, 4.0, 1.0) == pytest.approx(0.001 * 4 + 5 * 0.1)
    assert len(paper_grid()) == 25
    # the same through the augmenter
    rb = _buffer(td)
    aug = CCILAugment("backtrack", dynamics="select", candidates=[bad, good], progress=False).fit(rb)
    assert aug.selection.best == 1 and aug.report is aug.selection.report
    assert aug.generate(rb).shape[0] == 2000
    with pytest.raises(Exception, match="needs candidates"):
        CCILAugment(dynamics="select")


def test_a_spectral_ensemble_clamps_every_members_layers():
    td, _, _ = linear_transitions(1000)
    rb = _buffer(td)
    aug = CCILAugment("backtrack", ensemble=3, hidden_sizes=(32, 32), epochs=5, lipschitz="spectral", L=0.5,
                      progress=False).fit(rb)
    net = aug.dynamics.residual_net
    weights = [w for w in net.stacked if w.dim() == 3]
    assert len(weights) == 3 and not net._spectral  # baked: plain members, no power-iteration state left
    for w in weights:
        assert (torch.linalg.matrix_norm(w.detach(), ord=2) <= 0.5 + 1e-5).all()
    buf = io.BytesIO()
    torch.save(aug.state_dict(), buf)
    buf.seek(0)
    fresh = CCILAugment("backtrack", ensemble=3, hidden_sizes=(32, 32), lipschitz="spectral", L=0.5, progress=False)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert (fresh.generate(rb) == aug.generate(rb)).all()


def test_batched_candidate_sweep_matches_sequential_fits_and_picks_the_known_answer():
    """The paper-grid kind of sweep (sampled penalty's L, λ, σ, plus none) in one vmap pass."""
    import dataclasses

    from torchrl_ccil.dynamics import batchable, fit_candidates, fit_dynamics, select_dynamics

    td, _, _ = linear_transitions(3000, seed=5)
    base = DynamicsConfig(hidden_sizes=(32, 32), epochs=25, progress=False, patience=10**6)
    configs = [dataclasses.replace(base, lipschitz="none"),
               dataclasses.replace(base, lipschitz="sampled", L=2.0, lam=0.3, sigma=3e-4),
               # a constant far below the system's own (~0.3 per step in normalized units): it cannot fit
               dataclasses.replace(base, lipschitz="sampled", L=1e-3, lam=50.0, sigma=5e-2)]
    assert batchable(configs) and not batchable([base, dataclasses.replace(base, hidden_sizes=(16,))])
    assert not batchable([base, dataclasses.replace(base, lipschitz="spectral")])
    batched = fit_candidates(td, configs, progress=False)
    alone = [fit_dynamics(td, c) for c in configs]
    for (_, rb_), (_, ra) in zip(batched, alone):
        assert rb_.n_train == ra.n_train and rb_.epochs_run == ra.epochs_run == 25
        assert rb_.val_error["mean"] == pytest.approx(ra.val_error["mean"], rel=0.1)
        assert rb_.lipschitz_state["p95"] == pytest.approx(ra.lipschitz_state["p95"], rel=0.1)
    over = batched[2][1]
    assert over.val_error["mean"] > 3 * batched[0][1].val_error["mean"]
    assert over.lipschitz_state["p95"] < batched[0][1].lipschitz_state["p95"]
    res = select_dynamics(td, configs, technique="backtrack", progress=False)
    assert res.batched and res.best in (0, 1)
    seq = select_dynamics(td, configs, technique="backtrack", progress=False, batched=False)
    assert not seq.batched and seq.best == res.best
    with pytest.raises(Exception, match="differ only in"):
        fit_candidates(td, [base, dataclasses.replace(base, epochs=3)])


def test_a_killed_batched_candidate_pass_resumes_to_the_uninterrupted_models(tmp_path, monkeypatch):
    """``fit_candidates(..., checkpoint=)``: killed at the start of epoch 5 (after the epoch-4 save), resumed, the
    candidates' models and histories equal an uninterrupted pass's; a finished pass is read back; a resume file of
    other candidates is an error."""
    import dataclasses

    import torchrl_ccil.dynamics.selection as selection
    from torchrl_ccil.dynamics import fit_candidates
    from torchrl_ccil.validation import OptionError

    td, _, _ = linear_transitions(600, seed=4)
    base = DynamicsConfig(hidden_sizes=(16,), epochs=8, patience=10**6, progress=False)
    configs = [dataclasses.replace(base, lipschitz="none"),
               dataclasses.replace(base, lipschitz="sampled", L=0.5, lam=1.0, sigma=0.1)]
    whole = fit_candidates(td, configs, progress=False)
    ckpt = tmp_path / "pass.pt"
    real_tqdm = selection.progress_bar

    def killed_at(epoch):
        def fake(iterable, **kw):
            for e in real_tqdm(iterable, **kw):
                if e == epoch:
                    raise KeyboardInterrupt
                yield e
        return fake

    monkeypatch.setattr(selection, "progress_bar", killed_at(5))
    with pytest.raises(KeyboardInterrupt):
        fit_candidates(td, configs, progress=False, checkpoint=ckpt, checkpoint_seconds=0)
    assert torch.load(ckpt, weights_only=True)["epoch"] == 4
    monkeypatch.setattr(selection, "progress_bar", real_tqdm)
    resumed = fit_candidates(td, configs, progress=False, checkpoint=ckpt)
    for (m1, r1), (m2, r2) in zip(whole, resumed):
        for (k, v1), v2 in zip(m1.state_dict().items(), m2.state_dict().values()):
            assert torch.equal(v1, v2), k
        assert [h["val_mse"] for h in r1.history] == [h["val_mse"] for h in r2.history]
        assert r1.val_error == r2.val_error and r2.epochs_run == 8
    monkeypatch.setattr(selection, "progress_bar", killed_at(0))  # finished: read back, nothing trained
    again = fit_candidates(td, configs, progress=False, checkpoint=ckpt)
    assert again[1][1].val_error == whole[1][1].val_error
    with pytest.raises(OptionError, match="other options or other data"):
        fit_candidates(td, configs[::-1], progress=False, checkpoint=ckpt)


def test_resumable_selection_and_augmenter_keep_one_resume_file_per_fit(tmp_path):
    """``checkpoint=`` through the public surface: a rerun reads the finished fits instead of training."""
    from torchrl_ccil.dynamics import select_dynamics

    td, _, _ = linear_transitions(600, seed=2)
    base = DynamicsConfig(hidden_sizes=(16,), epochs=3, progress=False, checkpoint=tmp_path / "sel.pt")
    grid = [{"lipschitz": "none"}, {"lipschitz": "sampled", "L": 2.0}]
    first = select_dynamics(td, grid, technique="backtrack", base=base, progress=False)
    assert not first.batched  # resumable candidates train one by one, each with its own file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sel.pt.candidate0", "sel.pt.candidate1"]
    again = select_dynamics(td, grid, technique="backtrack", base=base, progress=False)
    assert [r["epsilon"] for r in again.table] == [r["epsilon"] for r in first.table]
    batched = select_dynamics(td, grid, technique="backtrack", base=base, progress=False, batched=True)
    assert batched.batched and (tmp_path / "sel.pt.batched").exists()  # one resume file for the batched pass
    again = select_dynamics(td, grid, technique="backtrack", base=base, progress=False, batched=True)
    assert [r["epsilon"] for r in again.table] == [r["epsilon"] for r in batched.table]

    kw = dict(hidden_sizes=(16,), epochs=3, progress=False, checkpoint=str(tmp_path / "aug.pt"))
    a = CCILAugment("backtrack", **kw).fit(td)
    b = CCILAugment("backtrack", **kw).fit(td)
    for v1, v2 in zip(a.dynamics.state_dict().values(), b.dynamics.state_dict().values()):
        assert torch.equal(v1, v2)
    assert CCILAugment(**a.options()).dynamics_config.checkpoint == kw["checkpoint"]
