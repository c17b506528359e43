"""Batched root solvers for ``g(x) = x + f(x, a) − s_target = 0``.

Every solver works on whole batches of labels at once; iterations only touch the rows
that are still active, so converged labels cost nothing further.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..dynamics.functional import ResidualFunction

__all__ = ["SOLVERS", "SolverResult", "solve", "solve_newton", "solve_one_step"]

SOLVERS = ("one_step", "newton")


@dataclass
class SolverResult:
    """Per-label solution ``x`` with ``residual = ‖x + f(x, a) − s_target‖``.

    ``converged`` is True where the residual met the tolerance (always True for the
    one-step solver, which is not iterative); ``iterations`` counts solver steps.
    """

    x: torch.Tensor
    residual: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor


def _residual(f: ResidualFunction, x: torch.Tensor, a: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return x + f(x, a) - target


@torch.no_grad()
def solve_one_step(
    f: ResidualFunction,
    target: torch.Tensor,
    action: torch.Tensor,
    *,
    compute_residual: bool = True,
) -> SolverResult:
    """Backward Euler (the paper's default): ``x = s_target − f(s_target, a)``.

    One model call per label. With ``compute_residual`` a second call measures how far
    the label is from the exact root (``NaN`` otherwise).

    Example:
        >>> import torch
        >>> from torchrl_ccil.dynamics import ResidualMLP, as_residual_function
        >>> f = as_residual_function(ResidualMLP(3, 1, hidden_sizes=(8,)))
        >>> solve_one_step(f, torch.zeros(5, 3), torch.zeros(5, 1)).x.shape
        torch.Size([5, 3])
    """
    x = target - f(target, action)
    if compute_residual:
        res = _residual(f, x, action, target).norm(dim=-1)
    else:
        res = torch.full(x.shape[:1], float("nan"), device=x.device)
    ok = torch.isfinite(x).all(-1)
    return SolverResult(x, res, ok, torch.ones(x.shape[:1], dtype=torch.int32, device=x.device))


@torch.no_grad()
def solve_newton(
    f: ResidualFunction,
    target: torch.Tensor,
    action: torch.Tensor,
    x0: torch.Tensor,
    *,
    tol: float = 1e-5,
    max_iter: int = 50,
    max_backtracks: int = 8,
) -> SolverResult:
    """Newton's method on ``x + f(x, a) = s_target``, batched, with a backtracking line search.

    Each step solves ``(I + ∂f/∂x) Δ = g(x)`` for all active rows at once (batched
    Jacobians and ``torch.linalg.solve``). A step that does not reduce ``‖g‖`` is halved up
    to ``max_backtracks`` times (damping where the full step diverges). Rows stop when
    ``‖g(x)‖ ≤ tol``; those still above after ``max_iter`` steps, or that hit a singular
    Jacobian or a non-finite value, are returned with ``converged=False``.

    Example:
        >>> import torch
        >>> from torchrl_ccil.dynamics import ResidualMLP, as_residual_function
        >>> f = as_residual_function(ResidualMLP(3, 1, hidden_sizes=(8,)))
        >>> t, a = torch.randn(5, 3), torch.zeros(5, 1)
        >>> res = solve_newton(f, t, a, x0=t, tol=1e-5)
        >>> bool(res.converged.all()), bool((res.residual <= 1e-5).all())
        (True, True)
    """
    x = x0.clone()
    n, d = x.shape
    eye = torch.eye(d, device=x.device, dtype=x.dtype)
    g = _residual(f, x, action, target)
    res = g.norm(dim=-1)
    converged = res <= tol
    failed = ~torch.isfinite(res)
    iters = torch.zeros(n, dtype=torch.int32, device=x.device)
    for _ in range(max_iter):
        active = (~converged & ~failed).nonzero().squeeze(-1)
        if active.numel() == 0:
            break
        xa, aa, ta, ga, ra = x[active], action[active], target[active], g[active], res[active]
        jac = eye + f.jacobian_state(xa, aa)
        step, info = torch.linalg.solve_ex(jac, ga.unsqueeze(-1))
        step = step.squeeze(-1)
        singular = (info != 0) | ~torch.isfinite(step).all(-1)
        alpha = torch.ones(active.numel(), device=x.device, dtype=x.dtype)
        x_new = xa - step
        g_new = _residual(f, x_new, aa, ta)
        r_new = g_new.norm(dim=-1)
        for _ in range(max_backtracks):
            worse = ~(r_new < ra) & ~singular  # NaN counts as worse
            if not worse.any():
                break
            w = worse.nonzero().squeeze(-1)
            alpha[w] *= 0.5
            x_try = xa[w] - alpha[w, None] * step[w]
            g_try = _residual(f, x_try, aa[w], ta[w])
            x_new[w], g_new[w], r_new[w] = x_try, g_try, g_try.norm(dim=-1)
        stuck = ~(r_new < ra)
        # keep the last good iterate for rows whose step could not improve
        keep = singular | stuck
        x_new[keep], g_new[keep], r_new[keep] = xa[keep], ga[keep], ra[keep]
        x[active], g[active], res[active] = x_new, g_new, r_new
        iters[active] += 1
        converged[active] = r_new <= tol
        failed[active] = (keep & ~(r_new <= tol)) | ~torch.isfinite(r_new)
    ok = converged & torch.isfinite(x).all(-1)
    return SolverResult(x, res, ok, iters)


def solve(
    solver: str,
    f: ResidualFunction,
    target: torch.Tensor,
    action: torch.Tensor,
    x0: torch.Tensor,
    *,
    tol: float = 1e-5,
    max_iter: int = 50,
    compute_residual: bool = True,
) -> SolverResult:
    """Dispatch to a solver by name (``one_step`` or ``newton``)."""
    if solver == "one_step":
        return solve_one_step(f, target, action, compute_residual=compute_residual)
    if solver == "newton":
        return solve_newton(f, target, action, x0, tol=tol, max_iter=max_iter)
    raise ValueError(f"unknown solver {solver!r}; choose one of {SOLVERS}.")
