"""Sensor and actuator disturbance for robustness evaluation, as an env ``Transform``."""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.envs.transforms import Transform

from ...validation import OptionError

__all__ = ["DISTURBANCE_MODES", "Disturbance"]

DISTURBANCE_MODES = ("mix", "gaussian")


class Disturbance(Transform):
    """Perturb observations (sensor noise) and actions (actuator noise) of an env.

    ``mode="mix"`` (the authors' semantics): ``x ← (1 − n)·x + n·u`` with ``u`` drawn from
    the spec: uniform over a bounded box (actions), standard normal for an unbounded
    observation. ``mode="gaussian"``: ``x ← x + n·N(0, I)``.

    Observations are perturbed on every step *and on reset*; actions just before they
    reach the base env. ``TransformedEnv`` inverts a clone, so rollouts record the
    policy's clean action. Seed it with ``seed`` for reproducible noise.

    ``obs_dims`` limits the sensor noise to some observation dims (indices, or a boolean mask
    over the last dim); the others reach the policy unchanged. The noise is drawn for every dim
    either way, so a masked run sees exactly the unmasked run's noise on its dims. Use it to
    ask which sensors a policy is fragile to (e.g. dims that never move in the demonstrations,
    ``aug.report.constant_observation_dims``).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ccil.suite.envs.pendulum import PendulumEnv
        >>> env = TransformedEnv(PendulumEnv(batch_size=[8]), Disturbance(0.1, 0.1, mode="mix", seed=0))
        >>> env.rollout(5)["observation"].shape
        torch.Size([8, 5, 3])
        >>> only_dim_2 = Disturbance(0.5, obs_dims=[2], seed=0)
        >>> env = TransformedEnv(PendulumEnv(batch_size=[8]), only_dim_2)
        >>> td = env.reset()
        >>> bool((td["observation"][:, :2] == td["state"][:, :2]).all())
        True
    """

    def __init__(
        self,
        obs_noise: float = 0.0,
        act_noise: float = 0.0,
        *,
        mode: str = "mix",
        obs_key: str = "observation",
        act_key: str = "action",
        seed: int | None = None,
        obs_dims: Sequence[int] | torch.Tensor | None = None,
    ) -> None:
        if mode not in DISTURBANCE_MODES:
            raise OptionError(f"mode must be one of {DISTURBANCE_MODES}, got {mode!r}.")
        high = 1.0 if mode == "mix" else float("inf")
        for name, n in (("obs_noise", obs_noise), ("act_noise", act_noise)):
            # `not (0 <= n <= high)` also rejects NaN, which every comparison lets through
            if isinstance(n, bool) or not isinstance(n, numbers.Real) or not (0 <= n <= high) or n == float("inf"):
                raise OptionError(
                    f"{name} must be a finite number >= 0 (and <= 1 for mode='mix'), got {n!r}."
                )
        super().__init__(
            in_keys=[obs_key] if obs_noise else [],
            out_keys=[obs_key] if obs_noise else [],
            in_keys_inv=[act_key] if act_noise else [],
            out_keys_inv=[act_key] if act_noise else [],
        )
        self.obs_noise, self.act_noise, self.mode = float(obs_noise), float(act_noise), mode
        self.obs_key, self.act_key = obs_key, act_key
        self.obs_dims = _check_dims(obs_dims)
        if self.obs_dims is not None and not obs_noise:
            raise OptionError("obs_dims chooses where the sensor noise goes, but obs_noise is 0: set obs_noise too.")
        self._mask: torch.Tensor | None = None  # obs_dims as a mask over the observation, built at the first step
        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))

    def _draw(self, x: torch.Tensor, spec) -> torch.Tensor:
        g = self._generator
        # Unbounded specs carry ±finfo.max as "bounds": only a Bounded box is sampled uniformly
        if self.mode == "gaussian" or not isinstance(spec, Bounded):
            return torch.randn(x.shape, generator=g, dtype=x.dtype).to(x.device)
        low, high = spec.space.low.to(x), spec.space.high.to(x)
        uniform = low + (high - low) * torch.rand(x.shape, generator=g, dtype=x.dtype).to(x.device)
        finite = torch.isfinite(low) & torch.isfinite(high) & ((high - low) < 1e30)
        if bool(finite.all()):
            return uniform
        # a partly unbounded box (e.g. MetaWorld's object coordinates): normal where unbounded
        normal = torch.randn(x.shape, generator=g, dtype=x.dtype).to(x.device)
        return torch.where(finite, uniform, normal)

    def _perturb(self, x: torch.Tensor, n: float, spec) -> torch.Tensor:
        u = self._draw(x, spec)
        return x + n * u if self.mode == "gaussian" else (1.0 - n) * x + n * u

    def _dim_mask(self, obs: torch.Tensor) -> torch.Tensor:
        d = obs.shape[-1]
        if self._mask is None or self._mask.shape[0] != d or self._mask.device != obs.device:  # checked once
            dims = self.obs_dims
            if dims.dtype == torch.bool:
                if dims.numel() != d:
                    raise OptionError(f"obs_dims is a mask of {dims.numel()} dims, but the observation has {d}.")
                mask = dims
            else:
                if bool(((dims < -d) | (dims >= d)).any()):
                    raise OptionError(f"obs_dims {dims.tolist()} is out of range for an observation of {d} dims.")
                mask = torch.zeros(d, dtype=torch.bool)
                mask[dims] = True
            self._mask = mask.to(obs.device)
        return self._mask

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        spec = self.parent.observation_spec[self.obs_key] if self.parent is not None else None
        noisy = self._perturb(obs, self.obs_noise, spec)  # drawn for every dim: a mask never shifts the stream
        return noisy if self.obs_dims is None else torch.where(self._dim_mask(obs), noisy, obs)

    def _inv_apply_transform(self, act: torch.Tensor) -> torch.Tensor:
        spec = self.parent.full_action_spec[self.act_key] if self.parent is not None else None
        return self._perturb(act, self.act_noise, spec)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)  # the reset observation is a sensor reading too


def _check_dims(dims) -> torch.Tensor | None:
    """``obs_dims`` as a 1-D int64 index or bool mask tensor (``None``: every dim)."""
    if dims is None:
        return None
    t = torch.as_tensor(dims)
    if t.numel() == 0 and t.dim() == 1:  # no dim at all (e.g. a task with no constant dims): no sensor noise
        return torch.zeros(0, dtype=torch.int64)
    if t.dim() != 1 or not (t.dtype == torch.bool or not (t.is_floating_point() or t.is_complex())):
        raise OptionError(f"obs_dims must be a list of dim indices or a 1-D boolean mask, got {dims!r}.")
    return t.clone() if t.dtype == torch.bool else t.to(torch.int64)
