"""An ensemble of K residual dynamics models evaluated in one batched pass.

The K members are ordinary :class:`~torchrl_ccil.dynamics.ResidualMLP` networks
(independent initializations) whose parameters are stacked with
``torch.func.stack_module_state`` and run with ``functional_call`` under ``vmap``: one
batched matmul per layer for all members, not a Python loop over models. They share the
data normalization. Labels are solved with the members' mean; the members' spread at a
label, :meth:`EnsembleResidualMLP.disagreement`, estimates how far the model can be trusted
there.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from ..validation import OptionError, check_int
from .model import ResidualMLP

__all__ = ["EnsembleResidualMLP"]

_ROW_CHUNK = 2048


class EnsembleResidualMLP(nn.Module):
    """``K`` residual MLPs with stacked parameters; :meth:`residual` is their mean.

    Examples:
        >>> import torch
        >>> f = EnsembleResidualMLP(3, 1, size=4, hidden_sizes=(16,))
        >>> s, a = torch.zeros(5, 3), torch.zeros(5, 1)
        >>> f.residual(s, a).shape, f.disagreement(s, a).shape
        (torch.Size([5, 3]), torch.Size([5]))
    """

    def __init__(
        self, obs_dim: int, action_dim: int, *, size: int, hidden_sizes: Sequence[int] = (512, 512),
        activation: str | type[nn.Module] = "relu", spectral_L: float | None = None,
    ) -> None:
        super().__init__()
        self.size = check_int("ensemble", size, minimum=2)
        members = [ResidualMLP(obs_dim, action_dim, hidden_sizes=hidden_sizes, activation=activation)
                   for _ in range(self.size)]
        first = members[0]
        self.obs_dim, self.action_dim = first.obs_dim, first.action_dim
        self.hidden_sizes, self.activation_class = first.hidden_sizes, first.activation_class
        params, buffers = stack_module_state([m.net for m in members])
        if buffers:
            raise OptionError("ensemble members must be plain MLPs (no buffers inside the network).")
        # names with dots cannot be attribute names: keep them in order beside a ParameterList
        self._names = list(params)
        self.stacked = nn.ParameterList([nn.Parameter(params[n].detach().clone()) for n in self._names])
        # the network's structure only, no storage: functional_call supplies each member's weights
        self._template = [copy.deepcopy(first.net).to("meta")]
        for name in ("in_shift", "in_scale", "out_shift", "out_scale", "out_mask"):
            self.register_buffer(name, getattr(first, name).clone())
        # the spectral option (Eq. 6) for every member at once: each layer's W_k / max(‖W_k‖₂ / L, 1),
        # σ_k from a batched power iteration (SpectralClamp's procedure, one bmm per layer for all k)
        self.spectral_L = None if spectral_L is None else float(spectral_L)
        self._spectral: list[tuple[int, str, str]] = []
        if self.spectral_L is not None:
            for i, name in enumerate(self._names):
                w = self.stacked[i]
                if w.dim() != 3:
                    continue
                u = nn.functional.normalize(w.new_empty(w.shape[0], w.shape[1]).normal_(0, 1), dim=-1, eps=1e-12)
                v = nn.functional.normalize(w.new_empty(w.shape[0], w.shape[2]).normal_(0, 1), dim=-1, eps=1e-12)
                su, sv = f"_sn_u{i}", f"_sn_v{i}"
                self.register_buffer(su, u)
                self.register_buffer(sv, v)
                self._spectral.append((i, su, sv))
                self._power_iteration(i, su, sv, 15)

    # the normalization is the single model's, shared by every member
    set_normalization = ResidualMLP.set_normalization
    normalize_input = ResidualMLP.normalize_input
    has_closed_form_jacobian = False

    @torch.no_grad()
    def _power_iteration(self, i: int, su: str, sv: str, iterations: int) -> None:
        w, u, v = self.stacked[i].detach(), getattr(self, su), getattr(self, sv)
        for _ in range(iterations):  # in place: the buffers stay the same tensors
            nn.functional.normalize(torch.bmm(w, v.unsqueeze(-1)).squeeze(-1), dim=-1, eps=1e-12, out=u)
            nn.functional.normalize(torch.bmm(w.transpose(1, 2), u.unsqueeze(-1)).squeeze(-1), dim=-1, eps=1e-12,
                                    out=v)

    def _params(self) -> dict[str, torch.Tensor]:
        params = dict(zip(self._names, self.stacked))
        for i, su, sv in self._spectral:
            if self.training:
                self._power_iteration(i, su, sv, 1)
            w = self.stacked[i]
            u, v = getattr(self, su).clone(), getattr(self, sv).clone()
            sigma = torch.einsum("ko,koi,ki->k", u, w, v)
            params[self._names[i]] = w / torch.clamp(sigma / self.spectral_L, min=1.0)[:, None, None]
        return params

    @torch.no_grad()
    def bake(self) -> "EnsembleResidualMLP":
        """Replace the clamped weights by their values (exact norms) and drop the power-iteration state.

        As ``bake_parametrizations`` does for one model: the trained ensemble becomes plain
        members with ‖W‖₂ ≤ L exactly, whose state dict loads into an unclamped ensemble.
        """
        for i, su, sv in self._spectral:
            w = self.stacked[i]
            sigma = torch.linalg.matrix_norm(w, ord=2)
            w.div_(torch.clamp(sigma / self.spectral_L, min=1.0)[:, None, None])
            del self._buffers[su], self._buffers[sv]
        self._spectral, self.spectral_L = [], None
        return self

    def member_outputs(self, z: torch.Tensor) -> torch.Tensor:
        """Each member's masked network output in normalized space: ``[K, B, d_in] -> [K, B, d]``."""
        template, params = self._template[0], self._params()

        def one(p, x):
            return functional_call(template, p, (x,))

        if z.shape[1] <= _ROW_CHUNK:
            return vmap(one)(params, z) * self.out_mask
        # [K, rows, hidden] activations of many rows are memory-bound: 2,048 rows per pass ran 1.4x faster
        # than one pass over 24k rows here (512x512, K = 5, one thread)
        parts = [vmap(one)(params, z[:, lo:lo + _ROW_CHUNK]) for lo in range(0, z.shape[1], _ROW_CHUNK)]
        return torch.cat(parts, 1) * self.out_mask

    def normalized_net(self, z: torch.Tensor) -> torch.Tensor:
        """The members' mean in normalized space, ``[B, d_in] -> [B, d]``."""
        return self.member_outputs(z.unsqueeze(0).expand(self.size, *z.shape)).mean(0)

    def residual(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The ensemble's ``f(s, a) = s' − s`` in data units (the members' mean)."""
        return self.out_shift + self.out_scale * self.normalized_net(self.normalize_input(obs, action))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return obs + self.residual(obs, action)

    def residual_and_spread(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`residual` and :meth:`disagreement` from one pass of the members."""
        z = self.normalize_input(obs, action)
        outs = self.member_outputs(z.unsqueeze(0).expand(self.size, *z.shape))
        residual = self.out_shift + self.out_scale * outs.mean(0)
        return residual, self._spread(outs.detach())

    def _spread(self, outs: torch.Tensor) -> torch.Tensor:
        return (outs.var(0, unbiased=False).sum(-1) / self.out_mask.sum().clamp_min(1.0)).sqrt()

    @torch.no_grad()
    def disagreement(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The members' spread at ``(s, a)`` in the model's normalized output space, ``[B]``.

        The root mean square over the predicted (unmasked) dimensions of the members'
        standard deviation: in units of the data's typical residual, so one threshold
        means the same on every dimension and task.
        """
        z = self.normalize_input(obs, action)
        return self._spread(self.member_outputs(z.unsqueeze(0).expand(self.size, *z.shape)))
