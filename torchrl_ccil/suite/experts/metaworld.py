"""MetaWorld's scripted v3 policies as TensorDictModules.

The scripted policies (``metaworld.policies.Sawyer<Task>V3Policy``) are NumPy functions of
a single observation with per-task branching (reach, grasp, move), so they cannot be
batched as tensors: a batch is evaluated row by row. MetaWorld envs step one observation
at a time anyway, so this costs nothing in collection. Actions are clipped to the
env's box [-1, 1], which the env applies too: the recorded action is the executed one.

>>> expert = metaworld_expert("drawer-close")
>>> expert.in_keys, expert.out_keys
(['observation'], ['action'])
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from ...validation import OptionError

__all__ = ["ScriptedMetaWorldPolicy", "metaworld_expert", "metaworld_policy_name"]


def metaworld_policy_name(task: str) -> str:
    """``"button-press-topdown"`` → ``"SawyerButtonPressTopdownV3Policy"``."""
    return "Sawyer" + "".join(w.capitalize() for w in task.split("-")) + "V3Policy"


class ScriptedMetaWorldPolicy(nn.Module):
    """``observation [..., 39]`` → ``action [..., 4]`` through a scripted MetaWorld policy."""

    def __init__(self, task: str):
        super().__init__()
        try:
            import metaworld.policies as policies
        except ImportError as e:
            raise ImportError("MetaWorld experts need metaworld==3.1.1: pip install 'torchrl_ccil[metaworld]'.") from e
        name = metaworld_policy_name(task)
        if not hasattr(policies, name):
            raise OptionError(f"metaworld has no scripted policy {name} for task {task!r}.")
        self.task, self.policy = task, getattr(policies, name)()

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        obs = observation.detach().cpu().to(torch.float64).numpy()
        flat = obs.reshape(-1, obs.shape[-1])
        # row by row: the scripted policies take one observation (see module doc). Their
        # "Constant(s) may be too high" warning is about the clip below, which is intended.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
            acts = np.stack([self.policy.get_action(o) for o in flat]).astype(np.float32)
        acts = np.clip(acts, -1.0, 1.0).reshape(*obs.shape[:-1], acts.shape[-1])
        return torch.from_numpy(acts).to(observation.device)


def metaworld_expert(task: str) -> TensorDictModule:
    """The scripted expert of a MetaWorld task as a ``TensorDictModule``."""
    return TensorDictModule(ScriptedMetaWorldPolicy(task), in_keys=["observation"], out_keys=["action"])
