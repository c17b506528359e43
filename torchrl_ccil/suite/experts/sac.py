"""Neural experts: SAC networks for ``recipes/train_expert.py`` and the committed expert files.

An expert is a :class:`DeterministicTanhPolicy`: ``observation`` → (optional
standardization) → MLP → ``tanh`` of the first ``act_dim`` outputs, scaled to the action
box. For SAC that is the mode of the TanhNormal actor (the MLP is the actor's trunk, its
second half of outputs the unused scale); for a distilled BC expert the MLP has
``act_dim`` outputs. Files hold ``{"policy": state_dict, "meta": {...}}`` and load with
``weights_only=True`` (no pickled code).

>>> import torch
>>> from tensordict import TensorDict
>>> actor = make_sac_actor(obs_dim=17, act_dim=6)
>>> td = actor(TensorDict(observation=torch.zeros(4, 17), batch_size=[4]))
>>> td["action"].shape
torch.Size([4, 6])
>>> policy = DeterministicTanhPolicy(actor_backbone(actor), act_dim=6)
>>> expert = expert_from_state_dict(policy.state_dict(), {"obs_dim": 17, "act_dim": 6, "out_features": 12})
>>> expert(TensorDict(observation=torch.zeros(4, 17), batch_size=[4]))["action"].abs().max() <= 1
tensor(True)
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

__all__ = [
    "DeterministicTanhPolicy",
    "actor_backbone",
    "expert_from_state_dict",
    "load_expert_file",
    "make_qvalue",
    "make_sac_actor",
    "mlp_backbone",
]


def mlp_backbone(obs_dim: int, out_features: int, hidden_sizes: Sequence[int] = (256, 256)) -> nn.Module:
    """A ReLU MLP ``obs_dim`` → ``out_features`` (TorchRL's ``MLP``)."""
    return MLP(in_features=obs_dim, out_features=out_features, num_cells=list(hidden_sizes), activation_class=nn.ReLU)


def make_sac_actor(
    obs_dim: int,
    act_dim: int,
    hidden_sizes: Sequence[int] = (256, 256),
    low: float | torch.Tensor = -1.0,
    high: float | torch.Tensor = 1.0,
) -> ProbabilisticActor:
    """A TanhNormal SAC actor (``observation`` → ``action``, plus ``loc``/``scale``)."""
    net = nn.Sequential(
        mlp_backbone(obs_dim, 2 * act_dim, hidden_sizes), NormalParamExtractor(scale_mapping="biased_softplus_1.0")
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=False,
    )


def actor_backbone(actor: ProbabilisticActor) -> nn.Module:
    """The trunk MLP inside an actor built by :func:`make_sac_actor`."""
    return actor.module[0].module[0]


def make_qvalue(obs_dim: int, act_dim: int, hidden_sizes: Sequence[int] = (256, 256)) -> ValueOperator:
    """A Q network ``(observation, action)`` → ``state_action_value``."""
    net = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(hidden_sizes), activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=["observation", "action"])


class DeterministicTanhPolicy(nn.Module):
    """``observation`` → ``low + (high − low)·(tanh(MLP((obs − loc)/scale)[:act_dim]) + 1)/2``."""

    def __init__(
        self,
        backbone: nn.Module,
        act_dim: int,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        obs_loc: torch.Tensor | None = None,
        obs_scale: torch.Tensor | None = None,
    ):
        super().__init__()
        self.backbone, self.act_dim = backbone, act_dim
        obs_dim = backbone[0].in_features
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).expand(act_dim).clone())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).expand(act_dim).clone())
        loc = torch.zeros(obs_dim) if obs_loc is None else torch.as_tensor(obs_loc, dtype=torch.float32)
        scale = torch.ones(obs_dim) if obs_scale is None else torch.as_tensor(obs_scale, dtype=torch.float32)
        self.register_buffer("obs_loc", loc.clone())
        self.register_buffer("obs_scale", scale.clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        z = self.backbone((observation - self.obs_loc) / self.obs_scale)[..., : self.act_dim]
        return self.low + (self.high - self.low) * (torch.tanh(z) + 1) / 2


def expert_from_state_dict(state: dict[str, torch.Tensor], meta: dict) -> TensorDictModule:
    """Rebuild a frozen expert module from a policy ``state_dict`` and its ``meta`` dims."""
    out_features = meta.get("out_features", 2 * meta["act_dim"])
    backbone = mlp_backbone(meta["obs_dim"], out_features, meta.get("hidden_sizes", (256, 256)))
    policy = DeterministicTanhPolicy(backbone, meta["act_dim"])
    policy.load_state_dict(state)
    policy.eval()
    for p in policy.parameters():
        p.requires_grad_(False)
    return TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])


def load_expert_file(path: str | os.PathLike) -> TensorDictModule:
    """Load an expert file written by ``recipes/train_expert.py`` (``weights_only=True``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"expert weights {path} not found: train them with `python recipes/train_expert.py --task <task>`."
        )
    blob = torch.load(path, map_location="cpu", weights_only=True)
    return expert_from_state_dict(blob["policy"], blob["meta"])
