"""Residual dynamics model ``s' = s + f(s, a)`` as a TensorDictModule."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from ..data.transitions import DEFAULT_KEYS
from ..validation import OptionError

__all__ = ["ACTIVATIONS", "DynamicsModel", "ResidualMLP"]

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU,
}

_ACTIVATION_DERIVATIVES: dict[type[nn.Module], Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    nn.ReLU: lambda pre, post: (pre > 0).to(pre.dtype),
    nn.Tanh: lambda pre, post: 1.0 - post * post,
}

_JACOBIAN_CHUNK = 2048

# Residual dims whose scale is below this are constant in the data: the network's output
# there is masked, so the model predicts the constant (the facts' "masked to zero").
MASK_THRESHOLD = 1e-8


class ResidualMLP(nn.Module):
    """``f(s, a)``: a ``torchrl.modules.MLP`` between fitted input and output normalizers.

    The network sees ``z = ((s, a) - in_shift) / in_scale`` and predicts the normalized
    residual ``(s' - s - out_shift) / out_scale``; shift is the mean and scale the mean
    absolute deviation of the data. Output dims with a near-constant residual are masked.
    All statistics are buffers, so ``state_dict`` round-trips the whole model.

    Examples:
        >>> import torch
        >>> f = ResidualMLP(3, 1, hidden_sizes=(16, 16))
        >>> f(torch.zeros(5, 3), torch.zeros(5, 1)).shape
        torch.Size([5, 3])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        hidden_sizes: Sequence[int] = (512, 512),
        activation: str | type[nn.Module] = "relu",
        layer_class: Callable[..., nn.Module] | None = None,
    ) -> None:
        super().__init__()
        if obs_dim < 1 or action_dim < 1:
            raise OptionError(f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}.")
        if isinstance(activation, str):
            if activation not in ACTIVATIONS:
                raise OptionError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}.")
            activation = ACTIVATIONS[activation]
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.activation_class = activation
        kwargs = {} if layer_class is None else {"layer_class": layer_class}
        self.net = MLP(
            in_features=obs_dim + action_dim,
            out_features=obs_dim,
            num_cells=list(self.hidden_sizes),
            activation_class=activation,
            **kwargs,
        )
        d_in = obs_dim + action_dim
        self.register_buffer("in_shift", torch.zeros(d_in))
        self.register_buffer("in_scale", torch.ones(d_in))
        self.register_buffer("out_shift", torch.zeros(obs_dim))
        self.register_buffer("out_scale", torch.ones(obs_dim))
        self.register_buffer("out_mask", torch.ones(obs_dim))

    @torch.no_grad()
    def set_normalization(
        self,
        in_shift: torch.Tensor,
        in_scale: torch.Tensor,
        out_shift: torch.Tensor,
        out_scale: torch.Tensor,
    ) -> None:
        """Install data statistics (mean and mean absolute deviation per dim)."""
        mask = (out_scale >= MASK_THRESHOLD).to(self.out_mask)
        self.in_shift.copy_(in_shift)
        # constant input dims carry no information: scale 1 keeps them finite
        self.in_scale.copy_(torch.where(in_scale < MASK_THRESHOLD, torch.ones_like(in_scale), in_scale))
        self.out_shift.copy_(out_shift)
        self.out_scale.copy_(torch.where(mask.bool(), out_scale, torch.ones_like(out_scale)))
        self.out_mask.copy_(mask)

    def normalize_input(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (torch.cat([obs, action], -1) - self.in_shift) / self.in_scale

    def normalized_net(self, z: torch.Tensor) -> torch.Tensor:
        """The masked network in normalized space (what the regularizers constrain)."""
        return self.net(z) * self.out_mask

    def residual(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``f(s, a) = s' - s`` in data units."""
        return self.out_shift + self.out_scale * self.normalized_net(self.normalize_input(obs, action))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted next observation ``s + f(s, a)``."""
        return obs + self.residual(obs, action)

    @property
    def has_closed_form_jacobian(self) -> bool:
        """True for Linear/ReLU or Linear/Tanh stacks (the default model)."""
        return self.activation_class in _ACTIVATION_DERIVATIVES and all(
            isinstance(m, (nn.Linear, self.activation_class)) for m in self.net
        )

    def residual_jacobian(
        self, obs: torch.Tensor, action: torch.Tensor, *, wrt: str = "state"
    ) -> torch.Tensor:
        """Per-row Jacobian of :meth:`residual` in data units, in closed form.

        ``wrt="state"`` gives ``∂f/∂s`` ``[B, d, d]``; ``"all"`` gives ``[∂f/∂s, ∂f/∂a]``
        ``[B, d, d + k]``. For a ReLU net this is ``W3·diag(m2)·W2·diag(m1)·W1`` (masks
        from one forward pass), carried forward from the inputs that matter: about
        ``d`` forward passes' worth of matmuls, without autograd (``torch.func`` would
        run one reverse pass per output dim on top).
        """
        if not self.has_closed_form_jacobian:
            raise NotImplementedError("closed-form Jacobian needs a Linear/ReLU or Linear/Tanh MLP.")
        cols = slice(0, self.obs_dim) if wrt == "state" else slice(None)
        deriv = _ACTIVATION_DERIVATIVES[self.activation_class]
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        act = torch.relu if self.activation_class is nn.ReLU else torch.tanh
        out = []
        for lo in range(0, obs.shape[0], _JACOBIAN_CHUNK):  # bounds the [B, d, h] buffers
            x = self.normalize_input(obs[lo : lo + _JACOBIAN_CHUNK], action[lo : lo + _JACOBIAN_CHUNK])
            slopes = []
            for lin in linears[:-1]:
                u = torch.nn.functional.linear(x, lin.weight, lin.bias)
                x = act(u)
                slopes.append(deriv(u, x))
            # reverse accumulation: rows of W_L·diag(m)·…, each layer one [B·d, h] @ [h, h'] GEMM
            b, d = x.shape[0], linears[-1].weight.shape[0]
            g = linears[-1].weight.unsqueeze(0) * slopes[-1].unsqueeze(1)  # [B, d, h]
            for lin, slope in zip(reversed(linears[1:-1]), reversed(slopes[:-1])):
                g = (g.reshape(b * d, -1) @ lin.weight).reshape(b, d, -1) * slope.unsqueeze(1)
            out.append(g @ linears[0].weight[:, cols])  # [B, d, c]
        jac = torch.cat(out, 0)
        scale_out = (self.out_scale * self.out_mask).unsqueeze(-1)
        return scale_out * jac / self.in_scale[cols]


class DynamicsModel(TensorDictModule):
    """A residual dynamics model reading ``observation``/``action``, writing ``("next", "observation")``.

    Pass a selected copy (``td.select("observation", "action")``) when the TensorDict
    already holds the expert target: like every TensorDictModule it writes in place.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = DynamicsModel(ResidualMLP(3, 1, hidden_sizes=(16,)))
        >>> td = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 1), batch_size=[4])
        >>> model(td)["next", "observation"].shape
        torch.Size([4, 3])
    """

    def __init__(self, residual_net: ResidualMLP, *, keys=None) -> None:
        keys = keys or DEFAULT_KEYS
        super().__init__(residual_net, in_keys=[keys.observation, keys.action], out_keys=[keys.next_observation])

    @property
    def residual_net(self) -> ResidualMLP:
        return self.module

    @property
    def obs_dim(self) -> int:
        return self.module.obs_dim

    @property
    def action_dim(self) -> int:
        return self.module.action_dim
