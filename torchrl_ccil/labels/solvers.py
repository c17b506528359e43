"""Batched root solvers for ``g(x) = x + f(x, a) − s_target = 0``.

Every solver works on whole batches of labels at once; iterations only touch the rows
that are still active, so converged labels cost nothing further.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..dynamics.functional import ResidualFunction
from ..validation import OptionError

__all__ = ["SOLVERS", "SolverResult", "solve", "solve_fixed_point", "solve_newton", "solve_one_step"]

SOLVERS = ("one_step", "newton", "fixed_point")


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

    Examples:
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
    warm_start: bool = True,
    reuse_jacobian: bool = True,
    reuse_contraction: float = 0.25,
) -> SolverResult:
    """Newton's method on ``x + f(x, a) = s_target``, batched, with a backtracking line search.

    Each step solves ``(I + ∂f/∂x) Δ = g(x)`` for all active rows at once (batched
    Jacobians, LU factorizations and solves). A step that does not reduce ``‖g‖`` is halved
    up to ``max_backtracks`` times (damping where the full step diverges). Rows stop when
    ``‖g(x)‖ ≤ tol``; those still above after ``max_iter`` steps, or that hit a singular
    Jacobian or a non-finite value, are returned with ``converged=False``.

    Cost savers (both keep the stopping rule, so roots are as exact as plain Newton's):

    - ``warm_start``: each row first tries one backward-Euler step ``x0 − g(x0)`` (the
      one-step label, one model call) and starts from it where it lowers ``‖g‖``.
    - ``reuse_jacobian``: a row whose last step shrank ``‖g‖`` by at least
      ``reuse_contraction`` keeps its LU factors for the next step (a chord step: one
      model call instead of a Jacobian, ~``d`` calls); a row whose reused step fails to
      improve gets a fresh Jacobian before it can be declared stuck.

    ``iterations`` counts steps (full and chord), not the warm start.

    Examples:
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
    dev, dt = x.device, x.dtype
    eye = torch.eye(d, device=dev, dtype=dt)
    g = _residual(f, x, action, target)
    res = g.norm(dim=-1)
    if warm_start:
        x1 = x - g
        g1 = _residual(f, x1, action, target)
        r1 = g1.norm(dim=-1)
        better = r1 < res  # NaN never wins
        x = torch.where(better[:, None], x1, x)
        g = torch.where(better[:, None], g1, g)
        res = torch.where(better, r1, res)
    converged = res <= tol
    failed = ~torch.isfinite(res)
    iters = torch.zeros(n, dtype=torch.int32, device=dev)
    lu = torch.zeros(n, d, d, device=dev, dtype=dt)
    piv = torch.zeros(n, d, dtype=torch.int32, device=dev)
    fresh_lu = torch.zeros(n, dtype=torch.bool, device=dev)  # factors of the current iterate's Jacobian
    have_lu = torch.zeros(n, dtype=torch.bool, device=dev)  # factors worth reusing
    for _ in range(max_iter):
        active = (~converged & ~failed).nonzero().squeeze(-1)
        if active.numel() == 0:
            break
        need = active[~have_lu[active]]
        singular = torch.zeros(n, dtype=torch.bool, device=dev)
        if need.numel():
            jac = eye + f.jacobian_state(x[need], action[need])
            lu_n, piv_n, info = torch.linalg.lu_factor_ex(jac)
            lu[need], piv[need] = lu_n, piv_n
            singular[need] = (info != 0) | ~torch.isfinite(lu_n).all(-1).all(-1)
        fresh_lu[active] = ~have_lu[active]
        xa, aa, ta, ga, ra = x[active], action[active], target[active], g[active], res[active]
        step = torch.linalg.lu_solve(lu[active], piv[active], ga.unsqueeze(-1)).squeeze(-1)
        sing = singular[active] | ~torch.isfinite(step).all(-1)
        alpha = torch.ones(active.numel(), device=dev, dtype=dt)
        x_new = xa - step
        g_new = _residual(f, x_new, aa, ta)
        r_new = g_new.norm(dim=-1)
        for _ in range(max_backtracks):
            worse = ~(r_new < ra) & ~sing  # NaN counts as worse
            if not worse.any():
                break
            w = worse.nonzero().squeeze(-1)
            alpha[w] *= 0.5
            x_try = xa[w] - alpha[w, None] * step[w]
            g_try = _residual(f, x_try, aa[w], ta[w])
            x_new[w], g_new[w], r_new[w] = x_try, g_try, g_try.norm(dim=-1)
        stuck = ~(r_new < ra)
        # keep the last good iterate for rows whose step could not improve
        keep = sing | stuck
        x_new[keep], g_new[keep], r_new[keep] = xa[keep], ga[keep], ra[keep]
        x[active], g[active], res[active] = x_new, g_new, r_new
        iters[active] += 1
        converged[active] = r_new <= tol
        stale = ~fresh_lu[active]
        # a reused (stale) Jacobian that fails gets a fresh one next step, not a verdict
        failed[active] = (keep & ~stale & ~(r_new <= tol)) | ~torch.isfinite(r_new)
        fast = r_new <= reuse_contraction * ra
        have_lu[active] = reuse_jacobian & ~keep & fast & (alpha == 1)
    ok = converged & torch.isfinite(x).all(-1)
    return SolverResult(x, res, ok, iters)


@torch.no_grad()
def solve_fixed_point(
    f: ResidualFunction,
    target: torch.Tensor,
    action: torch.Tensor,
    x0: torch.Tensor,
    *,
    tol: float = 1e-5,
    max_iter: int = 50,
    depth: int = 4,
    newton_max_iter: int = 50,
) -> SolverResult:
    """Exact roots by the backward-Euler fixed point ``x ← s_target − f(x, a)``, Anderson-accelerated.

    Each iteration costs one model call and yields the residual for free
    (``g(x) = x − φ(x)``), where a Newton step costs a Jacobian (about ``d`` calls). With a
    locally Lipschitz model (``‖∂f/∂x‖ < 1``) the map is a contraction and converges in a
    few iterations; Anderson mixing of the last ``depth`` iterates (a small batched least
    squares per row) speeds it up. Rows that do not reach ``tol`` within ``max_iter`` are
    finished by :func:`solve_newton` from their best iterate, so every returned root
    satisfies ``‖g(x)‖ ≤ tol`` exactly like the ``newton`` solver. ``iterations`` counts
    both stages.

    Examples:
        >>> import torch
        >>> from torchrl_ccil.dynamics import ResidualMLP, as_residual_function
        >>> f = as_residual_function(ResidualMLP(3, 1, hidden_sizes=(8,)))
        >>> t, a = torch.randn(5, 3), torch.zeros(5, 1)
        >>> bool((solve_fixed_point(f, t, a, x0=t).residual <= 1e-5).all())
        True
    """
    n, d = x0.shape
    x = x0.clone()
    best_x, best_r = x.clone(), torch.full((n,), float("inf"), device=x.device, dtype=x.dtype)
    iters = torch.zeros(n, dtype=torch.int32, device=x.device)
    active = torch.arange(n, device=x.device)
    xs, rs = [], []  # histories of iterates' images φ(x) and residuals r = φ(x) − x, active rows only
    converged = torch.zeros(n, dtype=torch.bool, device=x.device)
    xa, ta, aa = x, target, action
    for _ in range(max_iter):
        phi = ta - f(xa, aa)
        r = phi - xa  # = −g(xa)
        rn = r.norm(dim=-1)
        rows = active
        better = rn < best_r[rows]
        best_x[rows[better]], best_r[rows[better]] = xa[better], rn[better]
        done = rn <= tol
        converged[rows[done]] = True
        iters[rows] += 1
        bad = ~torch.isfinite(rn)
        keep = ~(done | bad)
        if not keep.any():
            active = active[:0]
            break
        # drop finished rows from the histories
        xs = [h[keep] for h in xs] + [phi[keep]]
        rs = [h[keep] for h in rs] + [r[keep]]
        xs, rs = xs[-(depth + 1):], rs[-(depth + 1):]
        active, xa, ta, aa = active[keep], xa[keep], ta[keep], aa[keep]
        if len(rs) == 1:
            xa = xs[-1]
            continue
        dr = torch.stack([rs[i + 1] - rs[i] for i in range(len(rs) - 1)], -1)  # [b, d, m]
        df = torch.stack([xs[i + 1] - xs[i] for i in range(len(xs) - 1)], -1)
        gram = dr.transpose(1, 2) @ dr
        ridge = 1e-10 * gram.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-30)
        gram = gram + ridge[:, None, None] * torch.eye(gram.shape[-1], device=x.device, dtype=x.dtype)
        gamma, info = torch.linalg.solve_ex(gram, (dr.transpose(1, 2) @ rs[-1].unsqueeze(-1)))
        step = xs[-1] - (df @ gamma).squeeze(-1)
        ok = (info == 0) & torch.isfinite(step).all(-1)
        xa = torch.where(ok[:, None], step, xs[-1])  # plain fixed-point step where mixing failed
    # finish what did not contract (or ran out of iterations) with Newton from the best iterate
    rest = (~converged).nonzero().squeeze(-1)
    x = best_x
    res = best_r
    if rest.numel():
        start = torch.where(torch.isfinite(best_r[rest])[:, None], best_x[rest], x0[rest])
        nt = solve_newton(f, target[rest], action[rest], start, tol=tol, max_iter=newton_max_iter, warm_start=False)
        x[rest], res[rest], converged[rest] = nt.x, nt.residual, nt.converged
        iters[rest] += nt.iterations
    # report the residual of the returned point exactly as Newton does
    return SolverResult(x, res, converged & torch.isfinite(x).all(-1), iters)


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
    """Dispatch to a solver by name (``one_step``, ``newton`` or ``fixed_point``)."""
    if solver == "one_step":
        return solve_one_step(f, target, action, compute_residual=compute_residual)
    if solver == "newton":
        return solve_newton(f, target, action, x0, tol=tol, max_iter=max_iter)
    if solver == "fixed_point":
        return solve_fixed_point(f, target, action, x0, tol=tol, max_iter=max_iter)
    raise OptionError(f"unknown solver {solver!r}; choose one of {SOLVERS}.")
