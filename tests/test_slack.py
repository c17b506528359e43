"""The ``slack`` option as the authors' code computes it (reference-facts §7), on a synthetic wall.

A pendulum-like system bounces where a step would cross θ = 2 (about 0.3 % of the rows). Those few rows dominate
an unweighted squared error: a plain-MSE model's error on the smooth rows is ~7× a model's trained without them.
The authors' slack learns to give them a small weight and fits the rest as if they were not there.
"""

import pytest
import torch
from tensordict import TensorDict

from torchrl_ccil import CCILAugment, SlackCollapseWarning
from torchrl_ccil.data import make_replay_buffer
from torchrl_ccil.dynamics import DynamicsConfig, LipschitzConfig, fit_dynamics, make_regularizer

COMMON = dict(hidden_sizes=(64, 64), epochs=40, batch_size=256, patience=1000, progress=False)


def wall_transitions(n=16000, seed=0, dt=0.05, wall=2.0):
    """θ'' = u − sin θ, Euler steps of ``dt``; a step that would cross θ = ``wall`` bounces back (ω → −0.8 ω)."""
    g = torch.Generator().manual_seed(seed)
    th = torch.rand(n, generator=g) * 4 - 2
    om = torch.rand(n, generator=g) * 2 - 1
    u = torch.rand(n, 1, generator=g) * 2 - 1
    om2 = om + dt * (u[:, 0] - torch.sin(th))
    th2 = th + dt * om2
    bounce = th2 > wall
    th2 = torch.where(bounce, 2 * wall - th2, th2)
    om2 = torch.where(bounce, -0.8 * om2, om2)
    td = TensorDict(observation=torch.stack([th, om], -1), action=u,
                    next=TensorDict(observation=torch.stack([th2, om2], -1), batch_size=[n]), batch_size=[n])
    return td, bounce


def smooth_error(model, td, smooth):
    with torch.no_grad():
        pred = model(td.select("observation", "action").clone())["next", "observation"]
    return (pred - td["next", "observation"]).norm(dim=-1)[smooth].median().item()


@pytest.fixture(scope="module")
def wall():
    td, bounce = wall_transitions()
    assert 0.001 < bounce.float().mean() < 0.005  # a few rows, as the wall pendulum's 0.29 %
    clean, _ = fit_dynamics(td[~bounce], DynamicsConfig(lipschitz="none", **COMMON))
    return td, bounce, smooth_error(clean, td, ~bounce)


def test_the_authors_slack_weighs_the_bounce_rows_down_and_fits_the_rest_as_if_they_were_absent(wall):
    td, bounce, clean_err = wall
    model, report = fit_dynamics(td, DynamicsConfig(lipschitz="slack", slack_weight=0.1, **COMMON))
    z = model.residual_net.normalize_input(td["observation"], td["action"])
    with torch.no_grad():
        w = report.regularizer.weight(z)
    assert w[bounce].mean() < 0.2 < 0.8 < w[~bounce].mean()  # measured: 0.003 against 0.93
    assert report.slack_weight["p50"] > 0.8 and report.slack_weight["below_half"] < 0.2  # no collapse (0.075: the wall)
    assert smooth_error(model, td, ~bounce) < 2.0 * clean_err  # measured: 1.04×


def test_the_01_formulation_and_plain_mse_are_carried_by_the_bounce_rows(wall):
    """Why ``slack`` changed meaning: the 0.1 formulation (now ``slack_lipschitz``) cannot down-weight a row."""
    td, bounce, clean_err = wall
    for option in ("none", "slack_lipschitz"):
        model, _ = fit_dynamics(td, DynamicsConfig(lipschitz=option, **COMMON))
        assert smooth_error(model, td, ~bounce) > 3.0 * clean_err, option  # measured: 7.0× and 7.6×


def test_labels_are_not_made_where_the_slack_model_gave_up(wall):
    td, bounce, _ = wall
    rb = make_replay_buffer(td)
    aug = CCILAugment("backtrack", lipschitz="slack", slack_weight=0.1, **COMMON).fit(rb)
    labels = aug.generate(rb)
    c = aug.counts
    assert c.generated == c.accepted + c.rejected + c.unconverged + c.nonfinite + c.unusable + c.discontinuous
    made = torch.zeros(td.shape[0], dtype=torch.bool)
    made[labels["ccil", "source_index"]] = True
    assert (~made[bounce]).float().mean() > 0.9  # the bounce rows make no label
    # the smooth rows that make none are the wall's neighbours, moving toward it (the weight network is smooth too:
    # measured, 1,139 of them, θ from 1.22 to 2.0); away from the wall every row makes its label
    th, om = td["observation"].unbind(-1)
    lost = ~made & ~bounce
    assert (th[lost] > 1.0).all() and (om[lost] > -0.2).all()
    assert made[th < 1.0].all()


def test_the_slack_loss_is_the_authors_equation():
    torch.manual_seed(0)
    reg = make_regularizer(LipschitzConfig(kind="slack", slack_weight=0.3, slack_hidden=(8,)), in_features=3)
    net = torch.nn.Linear(3, 2)
    z, y = torch.randn(16, 3), torch.randn(16, 2)
    loss, _ = reg(net, z, y)
    w = torch.sigmoid(reg.slack_net(z))  # [B, 1], as the authors' lambda network
    mse = torch.nn.functional.mse_loss(net(z), y, reduction="none")
    expected = torch.linalg.norm(w * mse, dim=-1).mean() - 0.3 * w.mean()
    torch.testing.assert_close(loss, expected)


def test_sampled_slack_is_the_authors_soft_sampling_slack():
    cfg = LipschitzConfig(kind="soft_sampling_slack", L=2.0, lam=0.5, sigma=0.1, n_samples=3, slack_hidden=(8,))
    assert cfg.kind == "sampled_slack"
    reg = make_regularizer(cfg, in_features=3)
    net = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    z, y = torch.randn(16, 3), torch.randn(16, 2)
    torch.manual_seed(1)
    loss, _ = reg(net, z, y)
    torch.manual_seed(1)  # the same perturbations
    out = net(z)
    lip = reg.violation(net, z, out)
    s = reg.slack_net(z).squeeze(-1)  # raw: no sigmoid
    expected = ((out - y) ** 2).mean() + 0.5 * ((s * lip).mean() + 1 - torch.exp(-0.1 * s.abs().mean()))
    torch.testing.assert_close(loss, expected)
    assert reg.trust(z) is None  # an unbounded slack says nothing about a row: no label is filtered by it


def test_a_slack_whose_weight_is_below_most_rows_error_gives_every_row_up_and_the_fit_says_so():
    """Ant and the drones with the authors' slack_weight 1.0 (results/table/ant/slack_collapse.json): a row whose
    squared-error norm exceeds slack_weight is cheaper to give up than to fit; where most rows start above it, every
    weight falls to ~0 and the model stops learning. Here: the wall's rows at a slack_weight far below their error."""
    td, _ = wall_transitions(n=4000, seed=1)
    rb = make_replay_buffer(td)
    with pytest.warns(SlackCollapseWarning, match="weighs most rows below 1/2"):
        aug = CCILAugment("backtrack", lipschitz="slack", slack_weight=1e-6,
                          **(COMMON | {"epochs": 3})).fit(rb)
    assert aug.report.slack_weight["p50"] < 0.5 and aug.report.slack_weight["below_half"] > 0.5
    skill = {s.name: s for s in aug.diagnose(rb).signals}["model skill"]
    assert "the slack fit gave most rows up" in skill.reading  # the report says why such a model learned little
    aug.generate(rb)
    assert aug.counts.discontinuous > 0.5 * aug.counts.generated  # slack_threshold refuses the rows given up
    relaxed = CCILAugment("backtrack", slack_threshold=None, dynamics=aug.dynamics, progress=False).fit(rb)
    relaxed.report.regularizer = aug.report.regularizer
    relaxed.generate(rb)
    assert relaxed.counts.discontinuous == 0  # None: every row makes labels, as the authors' label script
