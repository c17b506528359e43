"""BASELINE ONLY: a faithful re-implementation of the authors' per-transition label loop.

Used by ``benchmarks/augment_speed.py`` as the speed reference; never used by the library.
As ``../shared/docs/reference-facts.md`` §2 describes their code: one transition at a
time in Python; each Newton step computes one ``torch.autograd.functional.jacobian`` and
one ``numpy.linalg.solve``; their one-step path is one model call per transition (the
disturbed-action one-step path evaluates the transition's ``num_labels`` noisy actions in
one call). Their bugs (unnormalized comparisons, scrambled next states, uncounted
rejections) are not reproduced: only their cost structure is.
"""

from __future__ import annotations

import numpy as np
import torch


class ReferenceLoop:
    """Per-transition label generation with the authors' cost structure."""

    def __init__(self, residual_fn, tol: float = 1e-5, max_iter: int = 50):
        self.f = residual_fn  # f(s [1, d], a [1, k]) -> [1, d]
        self.tol, self.max_iter = tol, max_iter

    @torch.no_grad()
    def backtrack_one_step(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, int]:
        out = []
        for i in range(obs.shape[0]):  # the per-transition loop being measured
            s, a = obs[i : i + 1], act[i : i + 1]
            out.append(s - self.f(s, a))
        return torch.cat(out), 0

    @torch.no_grad()
    def disturbed_one_step(self, nxt: torch.Tensor, act: torch.Tensor, num_labels: int, delta: float, g):
        out = []
        for i in range(nxt.shape[0]):
            a = act[i : i + 1] + delta * torch.randn(num_labels, act.shape[1], generator=g)
            t = nxt[i : i + 1].expand(num_labels, -1)
            out.append(t - self.f(t, a))
        return torch.cat(out), 0

    def _newton(self, target: torch.Tensor, a: torch.Tensor, x0: torch.Tensor) -> tuple[np.ndarray, int]:
        x = x0.clone()
        for it in range(self.max_iter):
            with torch.no_grad():
                g = (x + self.f(x, a) - target).numpy()[0]
            if np.linalg.norm(g) <= self.tol:
                return x.numpy()[0], it
            jac = torch.autograd.functional.jacobian(lambda z: z + self.f(z, a), x)[0, :, 0, :].numpy()
            x = x - torch.as_tensor(np.linalg.solve(jac, g), dtype=x.dtype).unsqueeze(0)
        return x.numpy()[0], self.max_iter

    def backtrack_newton(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, int]:
        out, iters = [], 0
        for i in range(obs.shape[0]):
            x, it = self._newton(obs[i : i + 1], act[i : i + 1], obs[i : i + 1])
            out.append(x)
            iters += it
        return torch.as_tensor(np.stack(out)), iters

    def disturbed_newton(self, obs, nxt, act, num_labels: int, delta: float, g) -> tuple[torch.Tensor, int]:
        out, iters = [], 0
        for i in range(obs.shape[0]):
            for _ in range(num_labels):
                a = act[i : i + 1] + delta * torch.randn(1, act.shape[1], generator=g)
                x, it = self._newton(nxt[i : i + 1], a, obs[i : i + 1])
                out.append(x)
                iters += it
        return torch.as_tensor(np.stack(out)), iters
