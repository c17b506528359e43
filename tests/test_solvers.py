"""Solvers against systems whose answers are known in closed form."""

import torch
from torch import nn

from torchrl_ccil.dynamics import as_residual_function
from torchrl_ccil.dynamics.functional import ResidualFunction
from torchrl_ccil.labels import solve_newton, solve_one_step

from conftest import linear_dynamics, linear_transitions


def test_newton_reaches_exact_linear_root():
    td, A, B = linear_transitions(n=1000, d=5, k=2, seed=1)
    f = as_residual_function(linear_dynamics(A, B))
    target, a = td["next", "observation"], td["action"]
    res = solve_newton(f, target, a, td["observation"], tol=1e-6)
    exact = torch.linalg.solve(torch.eye(5) + A, (target - a @ B.T).T).T
    assert res.converged.all()
    assert (res.x - exact).abs().max() < 1e-5
    assert (res.residual <= 1e-6).all()
    assert res.iterations.max() <= 3  # linear: one Newton step, up to float round-off


def test_one_step_error_matches_analysis():
    # for f(x) = A x + B a: one-step label x1 = t - f(t, a), residual g(x1) = -A f(t, a),
    # and its error to the exact root is -(I + A)^-1 A f(t, a)
    td, A, B = linear_transitions(n=500, d=4, k=1, seed=2)
    f = as_residual_function(linear_dynamics(A, B))
    t, a = td["observation"], td["action"]
    res = solve_one_step(f, t, a)
    ft = t @ A.T + a @ B.T
    predicted_residual = (-(ft @ A.T)).norm(dim=-1)
    torch.testing.assert_close(res.residual, predicted_residual, atol=1e-5, rtol=1e-4)
    exact = torch.linalg.solve(torch.eye(4) + A, (t - a @ B.T).T).T
    predicted_error = -torch.linalg.solve(torch.eye(4) + A, (ft @ A.T).T).T
    torch.testing.assert_close(res.x - exact, predicted_error, atol=1e-5, rtol=1e-4)


class Atan(nn.Module):
    """g(x) = x + f(x) - t with f(x) = atan(x) - x: Newton from |x0| > 1.39 diverges undamped."""

    def forward(self, s, a):
        return torch.atan(s) - s


def test_newton_line_search_rescues_divergent_steps():
    f = ResidualFunction(Atan(), Atan())
    x0 = torch.tensor([[3.0], [-5.0], [10.0], [0.5]])
    target = torch.zeros(4, 1)
    res = solve_newton(f, target, torch.zeros(4, 1), x0, tol=1e-6, max_iter=100)
    assert res.converged.all()
    assert res.x.abs().max() < 1e-5


def test_newton_flags_unconverged_and_nonfinite():
    f = ResidualFunction(Atan(), Atan())
    x0 = torch.tensor([[10.0], [float("nan")], [0.1]])
    res = solve_newton(f, torch.zeros(3, 1), torch.zeros(3, 1), x0, tol=1e-8, max_iter=1, warm_start=False)
    assert res.converged.tolist() == [False, False, False]
    res = solve_newton(f, torch.zeros(3, 1), torch.zeros(3, 1), x0, tol=1e-6, max_iter=50)
    assert res.converged.tolist() == [True, False, True]


def test_newton_warm_start_saves_iterations_same_roots():
    f = ResidualFunction(Atan(), Atan())
    x0 = torch.linspace(-1.0, 1.0, 64).unsqueeze(-1)  # contraction region of x <- -f(x)... close to the root 0
    cold = solve_newton(f, torch.zeros(64, 1), torch.zeros(64, 1), x0, tol=1e-7, warm_start=False)
    warm = solve_newton(f, torch.zeros(64, 1), torch.zeros(64, 1), x0, tol=1e-7)
    assert cold.converged.all() and warm.converged.all()
    assert (warm.residual <= 1e-7).all()
    torch.testing.assert_close(warm.x, cold.x, atol=1e-6, rtol=0)
    assert warm.iterations.float().mean() < cold.iterations.float().mean()


def test_newton_on_trained_mlp_is_exact():
    from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics

    td, _, _ = linear_transitions(n=1024, d=3, seed=3)
    td["next", "observation"] = td["next", "observation"] + 0.05 * torch.sin(3 * td["observation"])
    model, _ = fit_dynamics(td, DynamicsConfig(hidden_sizes=(64, 64), epochs=10, progress=False))
    f = as_residual_function(model)
    t, a = td["observation"], td["action"]
    with torch.no_grad():
        res = solve_newton(f, t, a, t, tol=1e-5)
        g = res.x + f(res.x, a) - t
    assert res.converged.float().mean() > 0.99
    assert g[res.converged].norm(dim=-1).max() <= 1e-5


def test_fixed_point_matches_newton_roots():
    from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics
    from torchrl_ccil.labels import solve_fixed_point

    td, _, _ = linear_transitions(n=1024, d=3, seed=3)
    td["next", "observation"] = td["next", "observation"] + 0.05 * torch.sin(3 * td["observation"])
    model, _ = fit_dynamics(td, DynamicsConfig(hidden_sizes=(64, 64), epochs=10, progress=False))
    f = as_residual_function(model)
    t, a = td["observation"], td["action"]
    fp = solve_fixed_point(f, t, a, t, tol=1e-6)
    nt = solve_newton(f, t, a, t, tol=1e-6)
    assert fp.converged.all() and (fp.residual <= 1e-6).all()
    assert (fp.x - nt.x).abs().max() < 1e-4


def test_fixed_point_falls_back_to_newton_where_it_does_not_contract():
    from torchrl_ccil.labels import solve_fixed_point

    # f(x) = -2x: the map x <- t - f(x) = t + 2x diverges; Newton solves x - 2x = t at once
    class Expanding(nn.Module):
        def forward(self, s, a):
            return -2.0 * s

    f = ResidualFunction(Expanding(), Expanding())
    t = torch.randn(50, 2)
    res = solve_fixed_point(f, t, torch.zeros(50, 1), t, tol=1e-6, max_iter=10)
    assert res.converged.all()
    torch.testing.assert_close(res.x, -t, atol=1e-5, rtol=0)


def test_newton_jacobian_reuse_same_roots_fewer_jacobians():
    from torchrl_ccil.dynamics import ResidualMLP, as_residual_function

    torch.manual_seed(0)
    net = ResidualMLP(4, 2, hidden_sizes=(32, 32))
    base = as_residual_function(net)
    calls = {"rows": 0}

    class Counting(type(base)):
        def jacobian_state(self, obs, action):
            calls["rows"] += obs.shape[0]
            return base.jacobian_state(obs, action)

    f = Counting.__new__(Counting)
    f.__dict__.update(base.__dict__)
    t, a = torch.randn(256, 4), torch.randn(256, 2)
    out = {}
    for reuse in (False, True):
        calls["rows"] = 0
        out[reuse] = (solve_newton(f, t, a, t, tol=1e-6, reuse_jacobian=reuse), calls["rows"])
    (plain, j_plain), (chord, j_chord) = out[False], out[True]
    assert plain.converged.all() and chord.converged.all()
    assert (chord.residual <= 1e-6).all()
    torch.testing.assert_close(chord.x, plain.x, atol=1e-5, rtol=0)
    assert j_chord < j_plain
