"""Lipschitz options for the dynamics model, one small class each, selectable by name.

Every regularizer turns a batch of normalized inputs ``z`` and normalized residual
targets ``y`` into a scalar training loss. They all act on the network in normalized
space (``ResidualMLP.normalized_net``), so perturbations and outputs are compared in
the same space (the authors' sampled penalty mixed normalized and raw outputs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import torch
from torch import nn
from torch.nn.utils import parametrize
from torchrl.modules import MLP

from ..validation import OptionError, check_float, check_int, check_sizes
from .functional import batched_jacobian

__all__ = [
    "JacobianPenalty",
    "LIPSCHITZ_OPTIONS",
    "LipschitzConfig",
    "LipschitzParams",
    "LipschitzRegularizer",
    "NoRegularizer",
    "LearnedSlack",
    "SampledPenalty",
    "SampledSlackPenalty",
    "SlackPenalty",
    "SlackWeights",
    "SpectralClamp",
    "SpectralRegularizer",
    "make_regularizer",
    "resolve_lipschitz_name",
]

ALIASES = {
    "none": "none",
    "spectral": "spectral",
    "spectral_norm": "spectral",
    "spectral_normalization": "spectral",
    "sampled": "sampled",
    "soft_sampling": "sampled",
    "jacobian": "jacobian",
    "soft_jac": "jacobian",
    "slack": "slack",
    "sampled_slack": "sampled_slack",
    "soft_sampling_slack": "sampled_slack",
    "slack_lipschitz": "slack_lipschitz",
}
LIPSCHITZ_OPTIONS = ("none", "spectral", "sampled", "jacobian", "slack", "sampled_slack", "slack_lipschitz")



@dataclass
class LipschitzParams:
    """The numbers of the Lipschitz options (shared by :class:`LipschitzConfig` and ``DynamicsConfig``).

    Attributes:
        L: the Lipschitz constant (per layer for ``spectral``, of the whole network otherwise).
        lam: penalty weight λ for ``sampled``/``jacobian``.
        sigma: std of the input perturbations (normalized units) for ``sampled``/``slack``.
        n_samples: perturbations per sample for ``sampled``/``slack``.
        beta: sharpness β of the smooth-L0 surrogate ``1 - exp(-β|λ_j - λ̄|)`` (``slack``).
        slack_baseline: λ̄, the slack every sample is pulled toward (``slack``).
        slack_weight: weight of the smooth-L0 term (``slack``).
        slack_hidden: hidden sizes of the slack network (``slack``; the authors use the model's own sizes).
        jacobian_rows: rows per batch on which ``jacobian`` evaluates its penalty (cost control).
    """

    L: float = 2.0
    lam: float = 1e-3
    sigma: float = 3e-4
    n_samples: int = 5
    beta: float = 0.1
    slack_baseline: float = 0.1
    slack_weight: float = 1.0
    slack_hidden: tuple[int, ...] = (64, 64)
    jacobian_rows: int = 64

    def __post_init__(self) -> None:
        for name in ("L", "sigma", "beta"):
            setattr(self, name, check_float(name, getattr(self, name), minimum=0.0, strict_minimum=True))
        for name in ("lam", "slack_weight", "slack_baseline"):
            setattr(self, name, check_float(name, getattr(self, name), minimum=0.0))
        for name in ("n_samples", "jacobian_rows"):
            setattr(self, name, check_int(name, getattr(self, name), minimum=1))
        self.slack_hidden = check_sizes("slack_hidden", self.slack_hidden)

    def lipschitz_params(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(LipschitzParams)}


def resolve_lipschitz_name(name: str) -> str:
    """Canonical option name (the authors' names are accepted as aliases)."""
    if name not in ALIASES:
        raise OptionError(f"unknown Lipschitz option {name!r}; choose one of {LIPSCHITZ_OPTIONS}.")
    return ALIASES[name]


@dataclass
class LipschitzConfig(LipschitzParams):
    """A Lipschitz option and its numbers (see :class:`LipschitzParams`).

    ``kind``: ``none``, ``spectral``, ``sampled``, ``jacobian``, ``slack``, ``sampled_slack`` or
    ``slack_lipschitz`` (the authors' names ``spectral_normalization``, ``soft_sampling``, ``soft_jac``,
    ``soft_sampling_slack`` also work).

    Examples:
        >>> LipschitzConfig(kind="soft_sampling", L=3.0).kind
        'sampled'
    """

    kind: str = "none"

    def __post_init__(self) -> None:
        self.kind = resolve_lipschitz_name(self.kind)
        super().__post_init__()


def _mse_per_sample(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (pred - target).pow(2).mean(-1)


class LipschitzRegularizer(nn.Module):
    """Base class: plain MSE on the normalized residual."""

    def __init__(self, config: LipschitzConfig) -> None:
        super().__init__()
        self.config = config

    def layer_class(self) -> Callable[..., nn.Module] | None:
        """Factory for the MLP's linear layers (``None``: plain ``nn.Linear``)."""
        return None

    def forward(
        self, net: Callable[[torch.Tensor], torch.Tensor], z: torch.Tensor, y: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        mse = _mse_per_sample(net(z), y).mean()
        return mse, {"mse": mse.detach()}


class NoRegularizer(LipschitzRegularizer):
    """``none``: plain MSE."""


class SpectralClamp(nn.Module):
    """Parametrization ``W -> W / max(‖W‖₂ / L, 1)`` (Eq. 6), for a 2-D (linear) weight.

    torch's ``spectral_norm`` divides by σ exactly (‖W‖₂ = 1) and offers no clamp, so the
    power iteration is written out here (a few lines; torch's own lives in a private
    class). It follows torch's: persistent unit vectors ``u``/``v`` (buffers, so they
    are in the state dict), 15 warm-up iterations at construction, ``n_power_iterations``
    per forward in training mode, σ read as ``uᵀWv``.

    Examples:
        >>> import torch
        >>> from torch.nn.utils import parametrize
        >>> layer = torch.nn.Linear(8, 8)
        >>> with torch.no_grad():
        ...     _ = layer.weight.mul_(10.0)
        >>> _ = parametrize.register_parametrization(layer, "weight", SpectralClamp(layer.weight, L=2.0))
        >>> _ = [layer(torch.zeros(1, 8)) for _ in range(50)]  # training mode: the iteration converges
        >>> round(torch.linalg.matrix_norm(layer.weight.detach(), ord=2).item(), 3)
        2.0
    """

    eps = 1e-12

    def __init__(self, weight: torch.Tensor, L: float, n_power_iterations: int = 1) -> None:
        super().__init__()
        if weight.ndim != 2:
            raise OptionError(f"SpectralClamp expects a 2-D weight (a linear layer), got shape {tuple(weight.shape)}.")
        self.L = float(L)
        self.n_power_iterations = check_int("n_power_iterations", n_power_iterations, minimum=1)
        h, w = weight.shape
        self.register_buffer("u", nn.functional.normalize(weight.new_empty(h).normal_(0, 1), dim=0, eps=self.eps))
        self.register_buffer("v", nn.functional.normalize(weight.new_empty(w).normal_(0, 1), dim=0, eps=self.eps))
        self._power_iteration(weight.detach(), 15)

    @torch.no_grad()
    def _power_iteration(self, mat: torch.Tensor, iterations: int) -> None:
        for _ in range(iterations):  # in place: the buffers stay the same tensors (state dict, DDP)
            nn.functional.normalize(torch.mv(mat, self.v), dim=0, eps=self.eps, out=self.u)
            nn.functional.normalize(torch.mv(mat.H, self.u), dim=0, eps=self.eps, out=self.v)

    def forward(self, weight: torch.Tensor) -> torch.Tensor:
        if self.training:
            self._power_iteration(weight.detach(), self.n_power_iterations)
        u, v = self.u.clone(memory_format=torch.contiguous_format), self.v.clone(memory_format=torch.contiguous_format)
        # σ = uᵀWv read from u, v directly: one mat-vec, where W/σ then two Frobenius norms
        # would cost three extra passes over W (measured by benchmarks/train_speed.py)
        sigma = torch.vdot(u, torch.mv(weight, v))
        return weight / torch.clamp(sigma / self.L, min=1.0)


class SpectralRegularizer(LipschitzRegularizer):
    """``spectral``: every linear layer has ‖W‖₂ ≤ L, so the network is ≤ L^layers globally."""

    def layer_class(self) -> Callable[..., nn.Module]:
        L = self.config.L

        def clamped_linear(in_features: int, out_features: int, **kwargs) -> nn.Module:
            layer = nn.Linear(in_features, out_features, **kwargs)
            parametrize.register_parametrization(layer, "weight", SpectralClamp(layer.weight, L))
            return layer

        return clamped_linear


class SampledPenalty(LipschitzRegularizer):
    """``sampled`` (Eq. 7): ``λ·E relu(‖f(z+Δ) − f(z)‖ − L‖Δ‖)``, ``Δ ~ N(0, σ²)``."""

    def violation(self, net, z: torch.Tensor, out: torch.Tensor, L=None, sigma=None) -> torch.Tensor:
        """Per-sample mean violation over ``n_samples`` perturbations, ``[B]``.

        ``L``/``sigma`` override the config's (numbers or 0-dim tensors: a batched sweep of
        candidates passes one per member under ``vmap``).
        """
        c = self.config
        L = c.L if L is None else L
        sigma = c.sigma if sigma is None else sigma
        zz = z.unsqueeze(0).expand(c.n_samples, *z.shape)
        dz = sigma * torch.randn_like(zz)
        diff = net((zz + dz).reshape(-1, z.shape[-1])).reshape(c.n_samples, *out.shape) - out
        ratio_gap = diff.norm(dim=-1) - L * dz.norm(dim=-1)
        return torch.relu(ratio_gap).mean(0)

    def penalized(self, net, z, y, L=None, lam=None, sigma=None):
        """``MSE + λ·penalty`` with the config's numbers, or those given (see :meth:`violation`)."""
        out = net(z)
        mse = _mse_per_sample(out, y).mean()
        pen = self.violation(net, z, out, L, sigma).mean()
        return mse + (self.config.lam if lam is None else lam) * pen, {"mse": mse.detach(), "penalty": pen.detach()}

    def forward(self, net, z, y):
        return self.penalized(net, z, y)


class JacobianPenalty(LipschitzRegularizer):
    """``jacobian``: ``λ·E relu(‖∂f/∂z‖₂ − L)`` with per-sample Jacobians (``torch.func``)."""

    def forward(self, net, z, y):
        out = net(z)
        mse = _mse_per_sample(out, y).mean()
        rows = z[: self.config.jacobian_rows]
        jac = batched_jacobian(net, rows)  # [b, out, in], differentiable
        norms = torch.linalg.matrix_norm(jac, ord=2)
        pen = torch.relu(norms - self.config.L).mean()
        return mse + self.config.lam * pen, {"mse": mse.detach(), "penalty": pen.detach()}


class LearnedSlack(SampledPenalty):
    """Base of the slack options: a second network ``λ(z)`` (normalized state-action in, one value per row out),
    trained with the model. Subclasses say how it enters the loss and what it says about a row (:meth:`trust`)."""

    restore_with_best = True  # early stopping returns the slack network of the chosen epoch with its model

    def __init__(self, config: LipschitzConfig, in_features: int) -> None:
        super().__init__(config)
        self.slack_net = MLP(
            in_features=in_features,
            out_features=1,
            num_cells=list(config.slack_hidden),
            activation_class=nn.ReLU,
        )

    def raw(self, z: torch.Tensor) -> torch.Tensor:
        """The network's output per row, ``[B]``."""
        return self.slack_net(z).squeeze(-1)

    def trust(self, z: torch.Tensor) -> torch.Tensor | None:
        """Per-row trust (higher: the model found the dynamics continuous there), ``[B]``, what
        ``CCILAugment(slack_threshold=...)`` is compared with; ``None``: this option says nothing per row."""
        return None


class SlackWeights(LearnedSlack):
    """``slack``, as the authors' code computes it: a learned per-row weight on the squared error.

    ``w_j = sigmoid(λ(z_j)) ∈ (0, 1)``, ``loss = mean_j ‖w_j · (f(z_j) − y_j)²‖₂ − slack_weight · mean_j w_j``:
    a row whose error norm exceeds ``slack_weight`` is cheaper to down-weight than to fit, so a few
    discontinuous rows (a bounce off a wall) stop pulling the fit, and the model stays smooth everywhere
    else. No Lipschitz penalty term (the authors' choice). ``L``, ``lam``, ``sigma`` are unused.

    Examples:
        >>> import torch
        >>> reg = make_regularizer(LipschitzConfig(kind="slack", slack_weight=0.1, slack_hidden=(8,)), in_features=3)
        >>> loss, logs = reg(torch.nn.Linear(3, 2), torch.randn(16, 3), torch.randn(16, 2))
        >>> sorted(logs)
        ['mse', 'weight_mean']
    """

    def weight(self, z: torch.Tensor) -> torch.Tensor:
        """The learned weight of each row's error, ``[B]`` in (0, 1)."""
        return torch.sigmoid(self.raw(z))

    def trust(self, z: torch.Tensor) -> torch.Tensor:
        return self.weight(z)

    def forward(self, net, z, y):
        err = (net(z) - y).pow(2)
        w = self.weight(z)
        loss = (w * err.norm(dim=-1)).mean() - self.config.slack_weight * w.mean()
        return loss, {"mse": err.detach().mean(), "weight_mean": w.detach().mean()}


class SampledSlackPenalty(LearnedSlack):
    """``sampled_slack`` (the authors' ``soft_sampling_slack``): plain MSE plus the sampled penalty scaled per row.

    ``loss = MSE + λ·mean_j(s_j·Lip_j + 1 − exp(−0.1·mean|s|))`` with ``s_j = λ(z_j)`` unbounded (no sigmoid)
    and ``Lip_j`` the sampled violation of :class:`SampledPenalty`. (The authors' tensors broadcast ``[B, 1]``
    slacks against ``[B·n_samples]`` violations, which makes ``s_j·Lip_j`` a product of means; here each row's
    slack meets its own violations, as the equation reads.) The slack is unbounded below, so it carries no
    per-row trust (:meth:`trust` is ``None``).
    """

    def forward(self, net, z, y):
        out = net(z)
        mse = _mse_per_sample(out, y).mean()
        lip_j = self.violation(net, z, out)
        s = self.raw(z)
        pen = (s * lip_j).mean() + 1.0 - torch.exp(-0.1 * s.abs().mean())
        return mse + self.config.lam * pen, {"mse": mse.detach(), "penalty": lip_j.detach().mean(),
                                             "slack_mean": s.detach().mean()}


class SlackPenalty(LearnedSlack):
    """``slack_lipschitz``: this library's 0.1 reading of Eq. 8, a per-row slack ``λ_j`` on the sampled penalty.

    ``loss_j = MSE_j + λ_j·Lip_j + w·(1 − exp(−β|λ_j − λ̄|))``, ``λ_j = 2λ̄·sigmoid(g(z_j))``. Not the authors':
    the squared error stays unweighted, so a few discontinuous rows still dominate the fit (on a synthetic wall
    its error on the smooth rows is 4.5× a model's trained without the bounce rows, worse than plain MSE;
    ``tests/test_slack.py``). Kept so that the cells made with it (marked as such in the results) reproduce.
    """

    restore_with_best = False  # 0.1 returned the last epoch's slack network beside the best epoch's model

    def __init__(self, config: LipschitzConfig, in_features: int) -> None:
        super().__init__(config, in_features)
        # every slack starts at the baseline λ̄ (sigmoid(0) = 1/2)
        with torch.no_grad():
            self.slack_net[-1].weight.mul_(0.01)
            self.slack_net[-1].bias.zero_()

    def slack(self, z: torch.Tensor) -> torch.Tensor:
        """Per-sample slack ``λ_j ∈ [0, 2λ̄]``, ``[B]`` (bounded: an unbounded one collapses to 0 early on)."""
        return 2.0 * self.config.slack_baseline * torch.sigmoid(self.raw(z))

    def trust(self, z: torch.Tensor) -> torch.Tensor:
        """``λ_j / λ̄`` in ``[0, 2]`` (the baseline slack reads 1)."""
        return self.slack(z) / self.config.slack_baseline

    def forward(self, net, z, y):
        c = self.config
        out = net(z)
        mse_j = _mse_per_sample(out, y)
        lip_j = self.violation(net, z, out)
        lam_j = self.slack(z)
        l0 = 1.0 - torch.exp(-c.beta * (lam_j - c.slack_baseline).abs())
        loss = (mse_j + lam_j * lip_j + c.slack_weight * l0).mean()
        return loss, {
            "mse": mse_j.detach().mean(),
            "penalty": lip_j.detach().mean(),
            "slack_mean": lam_j.detach().mean(),
        }


def make_regularizer(config: LipschitzConfig, in_features: int) -> LipschitzRegularizer:
    """Build the regularizer for ``config.kind``.

    Examples:
        >>> reg = make_regularizer(LipschitzConfig(kind="soft_sampling", L=2.0), in_features=4)
        >>> type(reg).__name__
        'SampledPenalty'
    """
    kind = config.kind
    if kind == "none":
        return NoRegularizer(config)
    if kind == "spectral":
        return SpectralRegularizer(config)
    if kind == "sampled":
        return SampledPenalty(config)
    if kind == "jacobian":
        return JacobianPenalty(config)
    if kind == "slack":
        return SlackWeights(config, in_features)
    if kind == "sampled_slack":
        return SampledSlackPenalty(config, in_features)
    return SlackPenalty(config, in_features)
