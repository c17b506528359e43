"""Dynamics model, Lipschitz options and training: each does its job on a small problem."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_ccil.data import TransitionError, make_replay_buffer
from torchrl_ccil.dynamics import (
    DynamicsConfig,
    DynamicsModel,
    LipschitzConfig,
    ResidualMLP,
    as_residual_function,
    fit_dynamics,
    measure_dynamics,
)

from conftest import jump_transitions, linear_transitions

SMALL = dict(hidden_sizes=(64, 64), progress=False)


def noisy_smooth(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 2, generator=g)
    a = torch.randn(n, 1, generator=g)
    nxt = s + 0.1 * torch.sin(2 * s) + 0.1 * a + 0.05 * torch.randn(n, 2, generator=g)
    return TensorDict(observation=s, action=a, next=TensorDict(observation=nxt, batch_size=[n]), batch_size=[n])


@pytest.fixture(scope="module")
def fitted():
    td = noisy_smooth()
    out = {}
    opts = {
        "none": {},
        "spectral": dict(L=1.0),
        "sampled": dict(L=0.5, lam=10.0, sigma=0.1),
        "jacobian": dict(L=0.5, lam=1.0),
    }
    for kind, kw in opts.items():
        cfg = DynamicsConfig(lipschitz=kind, epochs=150, patience=1000, val_fraction=0.2, **SMALL, **kw)
        out[kind] = fit_dynamics(td, cfg)
    return out


def test_model_is_tensordict_module_and_state_dict_round_trips():
    td, _, _ = linear_transitions(n=256, d=3)
    model, _ = fit_dynamics(td, DynamicsConfig(epochs=3, **SMALL))
    assert model.in_keys == ["observation", "action"] and model.out_keys == [("next", "observation")]
    fresh = DynamicsModel(ResidualMLP(3, 1, hidden_sizes=(64, 64)))
    fresh.load_state_dict(model.state_dict())
    x = td.select("observation", "action")
    torch.testing.assert_close(fresh(x.clone())["next", "observation"], model(x.clone())["next", "observation"])
    # the caller's expert target is untouched when a selected copy is passed
    before = td["next", "observation"].clone()
    model(td.select("observation", "action"))
    assert torch.equal(td["next", "observation"], before)


def test_normalization_fitted_and_constant_dims_masked():
    td, _, _ = linear_transitions(n=512, d=3)
    td["next", "observation"][:, 2] = td["observation"][:, 2] + 0.25  # constant residual on dim 2
    model, _ = fit_dynamics(td, DynamicsConfig(epochs=3, **SMALL))
    net = model.residual_net
    assert net.out_mask.tolist() == [1.0, 1.0, 0.0]
    x = torch.cat([td["observation"], td["action"]], -1)
    torch.testing.assert_close(net.in_shift, x.mean(0), atol=0.05, rtol=0.05)  # train split stats
    with torch.no_grad():
        r = net.residual(torch.randn(100, 3) * 5, torch.randn(100, 1) * 5)
    torch.testing.assert_close(r[:, 2], torch.full((100,), 0.25))


def test_spectral_bounds_every_layer_and_the_network(fitted):
    model, report = fitted["spectral"]
    net = model.residual_net
    layers = [m for m in net.net if isinstance(m, nn.Linear)]
    norms = torch.stack([torch.linalg.matrix_norm(m.weight, ord=2) for m in layers])
    assert (norms <= 1.0 + 1e-5).all(), norms
    # the normalized network's Jacobian is bounded by the product of layer bounds
    z = torch.randn(256, 3) * 3
    jac = torch.func.vmap(torch.func.jacrev(net.normalized_net))(z)
    assert torch.linalg.matrix_norm(jac, ord=2).max() <= 1.0 + 1e-4
    unconstrained = fitted["none"][0].residual_net.net
    assert max(torch.linalg.matrix_norm(m.weight, ord=2) for m in unconstrained if isinstance(m, nn.Linear)) > 1.5


@pytest.mark.parametrize("kind", ["sampled", "jacobian"])
def test_penalties_lower_the_local_constant_at_similar_fit(fitted, kind):
    _, base = fitted["none"]
    _, reg = fitted[kind]
    assert reg.lipschitz_state["p95"] < 0.7 * base.lipschitz_state["p95"]
    assert reg.val_error["mean"] < 1.5 * base.val_error["mean"]


def test_the_01_slack_formulation_still_finds_the_discontinuity():
    """``slack_lipschitz`` (0.1's ``slack``) is kept so its cells reproduce: its behaviour stays as it was."""
    td = jump_transitions()
    s, a = td["observation"], td["action"]
    cfg = DynamicsConfig(
        lipschitz="slack_lipschitz", L=0.5, sigma=0.2, slack_baseline=1.0, beta=1.0, slack_weight=0.1,
        epochs=100, patience=1000, **SMALL,
    )
    model, report = fit_dynamics(td, cfg)
    z = model.residual_net.normalize_input(s, a)
    with torch.no_grad():
        lam = report.regularizer.slack(z)
    near, far = s.abs().squeeze() < 0.1, s.abs().squeeze() > 1.0
    assert lam[near].mean() < 0.2 * lam[far].mean()
    assert lam[far].mean() > 0.9  # the smooth part keeps the baseline slack


def test_lipschitz_option_names_and_validation():
    assert LipschitzConfig(kind="soft_sampling").kind == "sampled"
    assert LipschitzConfig(kind="spectral_normalization").kind == "spectral"
    assert LipschitzConfig(kind="soft_jac").kind == "jacobian"
    with pytest.raises(ValueError, match="unknown Lipschitz option"):
        LipschitzConfig(kind="bogus")
    with pytest.raises(ValueError, match="L must be positive"):
        LipschitzConfig(kind="spectral", L=0)


def test_report_and_early_stopping():
    td, _, _ = linear_transitions(n=400, d=3)
    model, rep = fit_dynamics(td, DynamicsConfig(epochs=500, patience=3, lr=1e-1, **SMALL))
    assert rep.epochs_run < 500  # lr too high: validation error stalls and training stops
    assert rep.best_epoch < rep.epochs_run
    assert rep.n_train + rep.n_val == 400 and rep.n_val == 40
    for stats in (rep.train_error, rep.val_error, rep.lipschitz_state, rep.lipschitz_action):
        assert set(stats) == {"mean", "p50", "p90", "p95", "p99", "p100"}
        assert stats["p50"] <= stats["p95"] <= stats["p100"]
    assert len(rep.history) == rep.epochs_run
    assert "regularizer" not in rep.to_dict()


def test_local_constants_match_a_known_linear_model():
    from conftest import linear_dynamics

    td, A, B = linear_transitions(n=200, d=3)
    rep = measure_dynamics(linear_dynamics(A, B), td)
    assert rep.train_error["p100"] < 1e-5
    assert rep.lipschitz_state["p50"] == pytest.approx(torch.linalg.matrix_norm(A, ord=2).item(), rel=1e-4)
    assert rep.lipschitz_action["p50"] == pytest.approx(torch.linalg.matrix_norm(B, ord=2).item(), rel=1e-4)


def test_training_is_deterministic_under_a_seed():
    td, _, _ = linear_transitions(n=300, d=3)
    m1, _ = fit_dynamics(td, DynamicsConfig(epochs=4, lipschitz="sampled", seed=3, **SMALL))
    m2, _ = fit_dynamics(td, DynamicsConfig(epochs=4, lipschitz="sampled", seed=3, **SMALL))
    for (k, v1), v2 in zip(m1.state_dict().items(), m2.state_dict().values()):
        assert torch.equal(v1, v2), k


def test_trains_from_memmap_buffer_with_logger(tmp_path):
    from torchrl.record.loggers import CSVLogger

    td, _, _ = linear_transitions(n=300, d=3)
    rb = make_replay_buffer(td, storage="memmap", scratch_dir=tmp_path / "mm")
    logger = CSVLogger("dyn", log_dir=str(tmp_path / "logs"))
    _, rep = fit_dynamics(rb, DynamicsConfig(epochs=3, **SMALL), logger=logger)
    assert rep.n_train + rep.n_val == 300
    assert (tmp_path / "logs" / "dyn" / "scalars" / "dynamics" / "val_mse.csv").exists()


def test_zeroed_done_rows_are_excluded_from_training():
    td, _, _ = linear_transitions(n=100, d=3)
    td["next", "done"] = torch.zeros(100, 1, dtype=torch.bool)
    td["next", "done"][::10] = True
    td["next", "observation"][::10] = 0.0  # D4RL layout
    _, rep = fit_dynamics(td, DynamicsConfig(epochs=2, **SMALL))
    assert rep.n_train + rep.n_val == 90


def test_jacobian_helper_matches_vmap_jacrev():
    model = DynamicsModel(ResidualMLP(4, 2, hidden_sizes=(16, 16), activation="tanh"))
    f = as_residual_function(model)
    s, a = torch.randn(7, 4), torch.randn(7, 2)
    Js, Ja = f.jacobians(s, a)
    def one(x, u):
        return model.residual_net.residual(x[None], u[None])[0]

    ref = torch.func.vmap(torch.func.jacrev(one, argnums=(0, 1)))(s, a)
    torch.testing.assert_close(Js, ref[0])
    torch.testing.assert_close(Ja, ref[1])


def test_bad_training_input():
    td, _, _ = linear_transitions(n=50, d=3)
    bad = td.clone()
    bad["observation"][3, 1] = float("nan")
    with pytest.raises(TransitionError, match="NaN/inf"):
        fit_dynamics(bad, DynamicsConfig(epochs=1, **SMALL))
    with pytest.raises(TransitionError, match="missing key"):
        fit_dynamics(td.exclude(("next", "observation")), DynamicsConfig(epochs=1, **SMALL))
    with pytest.raises(ValueError, match="activation"):
        ResidualMLP(3, 1, activation="sigmoidish")
    with pytest.raises(ValueError, match="val_fraction"):
        DynamicsConfig(val_fraction=1.5)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_closed_form_jacobian_matches_autograd(activation):
    net = ResidualMLP(5, 2, hidden_sizes=(32, 16), activation=activation)
    net.set_normalization(torch.randn(7), torch.rand(7) + 0.5, torch.randn(5), torch.rand(5) + 0.1)
    s, a = torch.randn(9, 5), torch.randn(9, 2)
    ref = torch.func.vmap(torch.func.jacrev(lambda x, u: net.residual(x[None], u[None])[0], argnums=(0, 1)))(s, a)
    torch.testing.assert_close(net.residual_jacobian(s, a), ref[0], atol=1e-5, rtol=1e-4)
    full = net.residual_jacobian(s, a, wrt="all")
    torch.testing.assert_close(full, torch.cat(ref, -1), atol=1e-5, rtol=1e-4)
    assert not ResidualMLP(3, 1, activation="elu").has_closed_form_jacobian


def test_out_of_core_training_reads_the_storage_per_batch(tmp_path):
    from torchrl_ccil.dynamics import StorageTransitions, load_transitions

    td, _, _ = linear_transitions(n=600, d=3)
    td["next", "done"] = torch.zeros(600, 1, dtype=torch.bool)
    td["next", "done"][::50] = True
    td["next", "observation"][::50] = 0.0
    rb = make_replay_buffer(td, storage="memmap", scratch_dir=tmp_path / "mm")
    lazy = load_transitions(rb, chunk_size=128, max_in_memory_bytes=1024)
    assert isinstance(lazy, StorageTransitions) and len(lazy) == 588
    cfg = dict(epochs=3, chunk_size=128, **SMALL)
    m_mem, r_mem = fit_dynamics(rb, DynamicsConfig(**cfg))
    m_disk, r_disk = fit_dynamics(rb, DynamicsConfig(max_in_memory_bytes=1024, **cfg))
    assert r_disk.n_train == r_mem.n_train == 529
    for v1, v2 in zip(m_mem.state_dict().values(), m_disk.state_dict().values()):
        torch.testing.assert_close(v1, v2, atol=1e-4, rtol=1e-4)
    assert r_disk.val_error["p95"] == pytest.approx(r_mem.val_error["p95"], rel=1e-3)


@pytest.mark.parametrize("shape", [(20, 30), (30, 20), (1, 7), (64, 64)])
def test_spectral_clamp_power_iteration_matches_the_exact_norm(shape):
    """The clamp's own power iteration (no private torch API) converges to ‖W‖₂ and clamps at L."""
    import torch
    from torch.nn.utils import parametrize

    from torchrl_ccil.dynamics.lipschitz import SpectralClamp

    g = torch.Generator().manual_seed(0)
    W = 3.0 * torch.randn(*shape, generator=g)
    exact = torch.linalg.matrix_norm(W, ord=2)
    clamp = SpectralClamp(W, L=1.0)
    for _ in range(200):
        clamp(W)  # training mode: one iteration per call
    assert torch.allclose(torch.vdot(clamp.u, W @ clamp.v), exact, rtol=1e-4)
    assert set(dict(clamp.named_buffers())) == {"u", "v"}
    # as a parametrization: the layer's effective norm is min(‖W‖₂, L); eval mode freezes u, v
    for L in (0.5 * exact.item(), 2.0 * exact.item()):
        layer = torch.nn.Linear(shape[1], shape[0])
        with torch.no_grad():
            layer.weight.copy_(W)
        parametrize.register_parametrization(layer, "weight", SpectralClamp(layer.weight, L=L))
        for _ in range(200):
            layer.weight  # noqa: B018 - each read runs one power iteration in training mode
        eff = torch.linalg.matrix_norm(layer.weight.detach(), ord=2)
        assert torch.allclose(eff, torch.as_tensor(min(L, exact.item())), rtol=1e-3)
        layer.eval()
        u0 = layer.parametrizations.weight[0].u.clone()
        layer.weight  # noqa: B018
        assert torch.equal(layer.parametrizations.weight[0].u, u0)


class _KillAtEpoch:
    """A logger that stops the fit (as a kill would) when it reaches one epoch."""

    def __init__(self, epoch: int):
        self.epoch = epoch

    def log_scalar(self, name, value, step=None):
        if step == self.epoch:
            raise KeyboardInterrupt


@pytest.mark.parametrize("options", [dict(lipschitz="sampled", L=0.5, lam=1.0, sigma=0.1),
                                     dict(lipschitz="spectral", L=1.0),
                                     dict(lipschitz="slack", slack_weight=0.1),
                                     dict(lipschitz="sampled_slack", lam=1.0),
                                     dict(lipschitz="sampled", L=0.5, lam=1.0, ensemble=3)],
                         ids=["sampled", "spectral", "slack", "sampled_slack", "ensemble"])
def test_a_killed_fit_resumes_to_the_uninterrupted_model(tmp_path, options):
    td = noisy_smooth(n=300)
    cfg = dict(epochs=8, patience=1000, seed=5, **SMALL, **options)
    whole, whole_report = fit_dynamics(td, DynamicsConfig(**cfg))
    ckpt = tmp_path / "fit.pt"
    with pytest.raises(KeyboardInterrupt):  # killed in epoch 5, after the epoch-4 checkpoint
        fit_dynamics(td, DynamicsConfig(**cfg, checkpoint=ckpt, checkpoint_seconds=0), logger=_KillAtEpoch(5))
    assert torch.load(ckpt, weights_only=True)["epoch"] == 4
    resumed, report = fit_dynamics(td, DynamicsConfig(**cfg, checkpoint=ckpt))
    for (k, v1), v2 in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(v1, v2), k
    assert report.epochs_run == whole_report.epochs_run == 8
    assert [h["val_mse"] for h in report.history] == [h["val_mse"] for h in whole_report.history]
    # a finished fit is returned as it was, without training
    again, again_report = fit_dynamics(td, DynamicsConfig(**cfg, checkpoint=ckpt), logger=_KillAtEpoch(0))
    for v1, v2 in zip(whole.state_dict().values(), again.state_dict().values()):
        assert torch.equal(v1, v2)
    assert again_report.val_error == whole_report.val_error


def test_a_resume_file_of_another_fit_is_an_error(tmp_path):
    td = noisy_smooth(n=300)
    ckpt = tmp_path / "fit.pt"
    fit_dynamics(td, DynamicsConfig(epochs=2, checkpoint=ckpt, **SMALL))
    with pytest.raises(ValueError, match="other options or other data"):
        fit_dynamics(td, DynamicsConfig(epochs=3, checkpoint=ckpt, **SMALL))
    changed = td.clone()
    changed["action"][7, 0] += 1e-3  # one number in one row
    with pytest.raises(ValueError, match="other options or other data"):
        fit_dynamics(changed, DynamicsConfig(epochs=2, checkpoint=ckpt, **SMALL))
    # where it runs and how fast it reads do not matter
    fit_dynamics(td, DynamicsConfig(epochs=2, checkpoint=str(ckpt), chunk_size=64, **SMALL))
    with pytest.raises(TypeError, match="checkpoint must be a file path"):
        DynamicsConfig(checkpoint=3)


def test_a_few_huge_steps_can_carry_the_validation_mse_and_val_metric_mean_measures_past_them():
    """Like a drone's reset rows (last-action dims jumping from 0 RPM): a handful of rows with enormous steps."""
    import warnings

    from torchrl_ccil.dynamics import EarlyStoppingWarning
    from torchrl_ccil.dynamics.training import _fit_fingerprint, load_transitions

    td, _, _ = linear_transitions(n=600, d=3)
    nxt = td["next", "observation"].clone()
    nxt[::100, 0] += 1e4  # 6 rows whose step is ~1e4 against a typical 0.5
    td["next", "observation"] = nxt
    kw = dict(epochs=12, patience=12, **SMALL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, mse = fit_dynamics(td, DynamicsConfig(**kw))
        _, mean = fit_dynamics(td, DynamicsConfig(val_metric="mean", **kw))
    assert "val_mean" in mean.history[0] and "val_mean" not in mse.history[0]
    chosen = min(range(len(mean.history)), key=lambda e: mean.history[e]["val_mean"])
    assert mean.best_epoch == chosen  # the returned model is the one with the lowest mean error
    first_best = [w for w in caught if issubclass(w.category, EarlyStoppingWarning)]
    assert (mse.best_epoch == 0) == any("validation mse" in str(w.message) for w in first_best)
    assert mean.val_error["mean"] <= mse.val_error["mean"] + 1e-6
    # the option is part of what a resume file must agree on, except at its default (files written before it)
    data = load_transitions(td)
    default, other = DynamicsConfig(**kw), DynamicsConfig(val_metric="mean", **kw)
    assert _fit_fingerprint(default, data) != _fit_fingerprint(other, data)
    with pytest.raises(ValueError, match="val_metric must be one of"):
        DynamicsConfig(val_metric="median")


def test_a_fit_whose_first_epoch_stayed_best_warns_and_says_which_metric():
    import warnings

    from torchrl_ccil.dynamics import EarlyStoppingWarning
    from torchrl_ccil.dynamics.training import _warn_if_first_epoch_best

    with pytest.warns(EarlyStoppingWarning, match="validation mse was lowest after the first of 21 epochs.*val_metric"):
        _warn_if_first_epoch_best(0, 21, "mse")
    with pytest.warns(EarlyStoppingWarning, match="validation mean was lowest") as caught:
        _warn_if_first_epoch_best(0, 21, "mean")
    assert "val_metric" not in str(caught[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error", EarlyStoppingWarning)
        _warn_if_first_epoch_best(3, 21, "mse")
        _warn_if_first_epoch_best(0, 1, "mse")  # one epoch: nothing to compare


@pytest.mark.parametrize("where", ["tensors", "memmap"])
def test_a_few_huge_steps_are_named_by_their_storage_rows_and_ordinary_data_is_quiet(where, tmp_path):
    import warnings

    from torchrl_ccil import LargeStepWarning

    td = linear_transitions(2000)[0]
    cfg = DynamicsConfig(hidden_sizes=(16,), epochs=1, progress=False,
                         max_in_memory_bytes=1 if where == "memmap" else 4 << 30)  # 1: read from the storage
    source = make_replay_buffer(td, storage="memmap", scratch_dir=tmp_path) if where == "memmap" else td
    with warnings.catch_warnings():
        warnings.simplefilter("error", LargeStepWarning)
        fit_dynamics(source, cfg)  # smooth data: nothing to say
    jumped = td.clone()
    jumped["next", "observation"][[7, 1500]] += 500.0  # two teleports
    source = make_replay_buffer(jumped, storage="memmap", scratch_dir=tmp_path / "j") if where == "memmap" else jumped
    with pytest.warns(LargeStepWarning, match=r"2 of 2000 transitions .* storage rows \[7, 1500\].*exclude_key"):
        fit_dynamics(source, cfg)


def test_more_large_steps_than_are_kept_are_counted_as_at_least(monkeypatch):
    import torchrl_ccil.dynamics.training as training
    from torchrl_ccil import LargeStepWarning

    monkeypatch.setattr(training, "_TOP_ROWS", 4)  # keep 4 of the 6 teleports
    td = linear_transitions(2000)[0]
    td["next", "observation"][[3, 9, 700, 701, 1200, 1999]] += 500.0
    data = training.load_transitions(td, chunk_size=256)
    with pytest.warns(LargeStepWarning, match=r"at least 4 of 2000 transitions"):
        training._warn_if_large_steps(data, 256)
