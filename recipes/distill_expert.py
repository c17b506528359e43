"""Distill a Hopper / Walker2d expert policy from the paper's D4RL expert subsets (BC).

    python recipes/distill_expert.py --task hopper
    python recipes/distill_expert.py --task walker2d --steps 40000

The paper's demonstrations for these tasks are the D4RL expert-v2 subsets themselves
(``load_demos("hopper", allow_pickle=True)``); D4RL's expert policies are not reachable
here. ``make_expert("hopper")`` still has to return a policy (to regenerate more
demonstrations, to compare against), so this recipe fits one by behaviour cloning on the
subset: a standardized-input 256×256 ReLU MLP with a tanh head (TorchRL ``MLP`` +
``BCLoss``), saved with ``weights_only``-loadable state to
``torchrl_ccil/suite/experts/weights/<task>.pt`` and evaluated over 10 noise-free episodes in
Gymnasium ``-v4`` (seeds 0..9). Training uses seed ``--seed``; nothing is tuned on the
evaluation seeds.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
import tyro  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.objectives import BCLoss  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from torchrl_ccil.suite import load_demos  # noqa: E402
from torchrl_ccil.suite.evaluation import evaluate  # noqa: E402
from torchrl_ccil.suite.experts import expert_weights_path  # noqa: E402
from torchrl_ccil.suite.experts.sac import DeterministicTanhPolicy, mlp_backbone  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


# ============================================================================ config
@dataclass
class Config:
    task: Literal["hopper", "walker2d"] = "hopper"
    seed: int = 0
    steps: int = 30_000
    batch_size: int = 256
    lr: float = 1e-3
    hidden_sizes: tuple[int, ...] = (256, 256)
    eval_episodes: int = 10
    weights_out: str = ""
    """default: torchrl_ccil/suite/experts/weights/<task>.pt"""
    progress: bool = sys.stderr.isatty()
    """progress bar (default: on a terminal)"""


def parse_config(argv=None) -> Config:
    cfg = tyro.cli(Config, args=argv, description=__doc__)
    cfg.weights_out = cfg.weights_out or str(expert_weights_path(cfg.task))
    return cfg


def main(cfg: Config) -> None:
    torch.manual_seed(cfg.seed)
    # ------------------------------------------------------------------ data
    rb = load_demos(cfg.task, allow_pickle=True, batch_size=cfg.batch_size)
    data = rb.storage[:]
    obs, act = data["observation"], data["action"]
    obs_dim, act_dim = obs.shape[-1], act.shape[-1]
    loc, scale = obs.mean(0), obs.std(0).clamp_min(1e-3)
    # ------------------------------------------------------------------ policy + BCLoss
    policy = DeterministicTanhPolicy(mlp_backbone(obs_dim, act_dim, cfg.hidden_sizes), act_dim, -1.0, 1.0, loc, scale)
    actor = TensorDictModule(policy, in_keys=["observation"], out_keys=["action"])
    loss_fn = BCLoss(actor, loss_function="l2")
    optim = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, cfg.steps)
    bar = tqdm(range(cfg.steps), desc=f"BC {cfg.task}", disable=not cfg.progress)
    for step in bar:
        batch = rb.sample()
        loss = loss_fn(batch)["loss_bc"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        sched.step()
        if step % 1000 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}")
    policy.eval()
    # ------------------------------------------------------------------ save + evaluate
    out = Path(cfg.weights_out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"obs_dim": obs_dim, "act_dim": act_dim, "out_features": act_dim, "hidden_sizes": list(cfg.hidden_sizes),
            "source": f"BC on the paper's D4RL {cfg.task} expert subset (recipes/distill_expert.py)",
            "steps": cfg.steps, "seed": cfg.seed}
    torch.save({"policy": policy.state_dict(), "meta": meta}, out)
    with torch.no_grad():
        res = evaluate(actor, cfg.task, episodes=cfg.eval_episodes, seed=0)
    weights = str(out.relative_to(ROOT)) if out.is_relative_to(ROOT) else str(out)
    print(json.dumps({"task": cfg.task, "weights": weights, "return_mean": res.mean, "return_std": res.std,
                      "returns": [round(r, 1) for r in res.returns.tolist()]}))


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
