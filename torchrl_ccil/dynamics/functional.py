"""Tensor-level view of a dynamics model: ``f(s, a)`` and its batched Jacobians.

Solvers and bounds work on plain tensors for speed; this adapter gives them one
interface for the project's :class:`ResidualMLP` and for any user TensorDictModule that
reads ``observation``/``action`` and writes ``("next", "observation")``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from ..data.transitions import DEFAULT_KEYS
from ..validation import OptionError, OptionTypeError
from .ensemble import EnsembleResidualMLP
from .model import DynamicsModel, ResidualMLP

__all__ = ["ResidualFunction", "as_residual_function", "batched_jacobian", "check_dynamics_module", "resolve_dynamics"]


def batched_jacobian(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Per-row Jacobians ``[B, out, in]`` of a row-wise function ``fn: [B, in] -> [B, out]``.

    Rows are independent, so the Jacobian of ``fn(x).sum(0)`` w.r.t. ``x`` holds every
    per-row Jacobian at once: one reverse pass per output dim (vectorized by
    ``torch.func.jacrev``), not one Jacobian per transition.
    """
    try:
        jac = torch.func.jacrev(lambda z: fn(z).sum(0))(x)  # [out, B, in]
        return jac.permute(1, 0, 2)
    except (RuntimeError, NotImplementedError):
        # modules that functorch cannot transform: one autograd pass per output dim
        with torch.enable_grad():
            z = x.detach().requires_grad_(True)
            out = fn(z)
            rows = [
                torch.autograd.grad(out[:, i].sum(), z, retain_graph=i + 1 < out.shape[1])[0]
                for i in range(out.shape[1])
            ]
        return torch.stack(rows, 1)


class ResidualFunction:
    """``f(s, a) = s' - s`` of a dynamics module, with state and action Jacobians.

    Examples:
        >>> import torch
        >>> from torchrl_ccil.dynamics import DynamicsModel, ResidualMLP
        >>> f = as_residual_function(DynamicsModel(ResidualMLP(3, 1, hidden_sizes=(8,))))
        >>> Js, Ja = f.jacobians(torch.zeros(2, 3), torch.zeros(2, 1))
        >>> Js.shape, Ja.shape
        (torch.Size([2, 3, 3]), torch.Size([2, 3, 1]))
    """

    def __init__(
        self,
        fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        module: nn.Module,
        jacobian_fn: Callable[..., torch.Tensor] | None = None,
        disagreement: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    ):
        self._fn = fn
        self.module = module
        # an ensemble's spread at (s, a), [B] (``None``: one model, no estimate of its own error)
        self.disagreement = disagreement
        # closed-form Jacobian (``jacobian_fn(s, a, wrt="state"|"all")``) where the model has one
        self._jacobian_fn = jacobian_fn

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._fn(obs, action)

    def jacobian_state(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``∂f/∂s`` per row, ``[B, d, d]``."""
        if self._jacobian_fn is not None:
            return self._jacobian_fn(obs, action, wrt="state")
        return batched_jacobian(lambda s: self._fn(s, action), obs)

    def jacobians(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∂f/∂s [B, d, d], ∂f/∂a [B, d, k])`` per row."""
        d = obs.shape[-1]
        if self._jacobian_fn is not None:
            jac = self._jacobian_fn(obs, action, wrt="all")
            return jac[..., :d], jac[..., d:]
        jac = batched_jacobian(lambda x: self._fn(x[:, :d], x[:, d:]), torch.cat([obs, action], -1))
        return jac[..., :d], jac[..., d:]

    @property
    def device(self) -> torch.device:
        for t in list(self.module.parameters()) + list(self.module.buffers()):
            return t.device
        return torch.device("cpu")


def _ensemble_function(net: EnsembleResidualMLP) -> ResidualFunction:
    """An ensemble's mean, remembering the members' spread of its last call.

    A label's residual check and its disagreement are taken at the same ``(s_G, a)``: the
    spread is kept from that one pass of the K members and reused when asked for the very
    same tensors (identity, not value, so it can never be stale), instead of running the
    members again.
    """
    last: list = [None, None, None]

    def fn(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        residual, spread = net.residual_and_spread(obs, action)
        last[:] = [obs, action, spread]
        return residual

    def disagreement(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if obs is last[0] and action is last[1]:
            return last[2]
        return net.disagreement(obs, action)

    return ResidualFunction(fn, net, None, disagreement=disagreement)


def as_residual_function(dynamics: nn.Module, keys=None) -> ResidualFunction:
    """Adapt a dynamics module to :class:`ResidualFunction`.

    Accepts a :class:`DynamicsModel`, a bare :class:`ResidualMLP`, or any
    ``TensorDictModuleBase`` that maps the observation and action keys to the next
    observation key (``keys``: a :class:`~torchrl_ccil.data.TransitionKeys`; default
    ``observation``, ``action`` → ``("next", "observation")``).
    """
    keys = keys or DEFAULT_KEYS
    if isinstance(dynamics, DynamicsModel):
        dynamics = dynamics.residual_net
    if isinstance(dynamics, EnsembleResidualMLP):
        return _ensemble_function(dynamics)
    if isinstance(dynamics, ResidualMLP):
        jac = dynamics.residual_jacobian if dynamics.has_closed_form_jacobian else None
        return ResidualFunction(dynamics.residual, dynamics, jac)
    if isinstance(dynamics, TensorDictModuleBase):
        def norm(k):
            return k if isinstance(k, str) else tuple(k)

        out_keys = [norm(k) for k in dynamics.out_keys]
        if keys.next_observation not in out_keys:
            raise OptionError(
                f"the dynamics module must write {keys.next_observation!r}; its out_keys are {out_keys} (pass "
                f"next_observation_key= if your data names it otherwise)."
            )
        missing = [k for k in (keys.observation, keys.action) if k not in {norm(k_) for k_ in dynamics.in_keys}]
        if missing:
            raise OptionError(
                f"the dynamics module must read {keys.observation!r} and {keys.action!r}; it lacks {missing} (pass "
                f"observation_key=/action_key= if your data names them otherwise)."
            )

        def fn(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            td = TensorDict(batch_size=obs.shape[:1], device=obs.device)
            td.set(keys.observation, obs)
            td.set(keys.action, action)
            return dynamics(td).get(keys.next_observation) - obs

        return ResidualFunction(fn, dynamics)
    raise OptionTypeError(
        f"dynamics must be a TensorDictModule reading observation/action and writing "
        f"('next', 'observation'); got {type(dynamics).__name__}."
    )


def check_dynamics_module(dynamics, rows: TensorDictBase, keys, device) -> None:
    """Run a user's dynamics module once on a few validated rows: right key, shape, dtype and finite
    values, or a clear error naming what is wrong.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_ccil.data import DEFAULT_KEYS
        >>> rows = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 1), batch_size=[4])
        >>> bad = TensorDictModule(lambda s, a: s[:, :2], in_keys=["observation", "action"],
        ...                        out_keys=[("next", "observation")])
        >>> try:
        ...     check_dynamics_module(bad, rows, DEFAULT_KEYS, "cpu")
        ... except Exception as e:
        ...     print(str(e)[:60])
        the dynamics model returned ('next', 'observation') of shape
    """
    k = keys
    obs = rows.get(k.observation).to(device)
    act = rows.get(k.action).to(device)
    td = TensorDict(batch_size=obs.shape[:1], device=device)
    td.set(k.observation, obs)
    td.set(k.action, act)
    try:
        with torch.no_grad():
            out = dynamics(td)
    except Exception as e:  # the user's code: say that it is, and what it was given
        raise OptionError(
            f"the dynamics model failed on a batch of {obs.shape[0]} rows (observation {tuple(obs.shape)}, action "
            f"{tuple(act.shape)}): {type(e).__name__}: {e}"
        ) from e
    pred = out.get(k.next_observation, None) if isinstance(out, TensorDictBase) else None
    if pred is None:
        raise OptionError(f"the dynamics model must write {k.next_observation!r} into its output TensorDict.")
    if pred.shape != obs.shape:
        raise OptionError(
            f"the dynamics model returned {k.next_observation!r} of shape {tuple(pred.shape)} for observations "
            f"of shape {tuple(obs.shape)}: it must predict the next state, one row per row."
        )
    if pred.dtype != torch.float32:
        raise OptionError(f"the dynamics model returned {pred.dtype}; return float32 (e.g. `.float()`).")
    if not bool(torch.isfinite(pred).all()):
        raise OptionError("the dynamics model returned NaN/inf on the expert data: fix the model before CCIL.")


def resolve_dynamics(dynamics, candidates, keys) -> tuple[nn.Module | None, list | None]:
    """``(model, candidates)`` from an augmenter's ``dynamics=`` and ``candidates=``: a module (a bare residual
    net wrapped to read and write ``keys``), ``None`` (train one), or ``"select"`` with candidates to choose from."""
    if dynamics == "select":
        if not candidates:
            raise OptionError("dynamics='select' needs candidates=[...] (dicts of model options, e.g. "
                              "torchrl_ccil.dynamics.paper_grid()).")
        return None, list(candidates)
    if candidates is not None:
        raise OptionError("candidates=... is for dynamics='select'.")
    if dynamics is not None and not isinstance(dynamics, nn.Module):
        raise OptionTypeError(
            f"dynamics must be a TensorDictModule (observation, action -> ('next', 'observation')), None "
            f"to train one in fit(), or 'select' (with candidates=...), got {type(dynamics).__name__}.")
    if isinstance(dynamics, (ResidualMLP, EnsembleResidualMLP)):  # as_residual_function takes a bare net; the
        dynamics = DynamicsModel(dynamics, keys=keys)  # module form reads and writes the augmenter's keys
    return dynamics, None
