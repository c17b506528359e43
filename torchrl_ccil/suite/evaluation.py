"""Policy evaluation under disturbance: E episodes per seed, batched in one env."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import torch
from tensordict import LazyStackedTensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ..validation import check_int
from .environments import make_env
from .registry import task_spec

__all__ = ["EvalResult", "evaluate", "expert_evaluation", "expert_mean_return", "normalized_score",
           "rollout_first_episodes"]


@dataclass
class EvalResult:
    """Per-episode returns and success flags of one evaluation (one seed)."""

    returns: torch.Tensor
    success: torch.Tensor | None

    @property
    def mean(self) -> float:
        return self.returns.mean().item()

    @property
    def std(self) -> float:
        return self.returns.std(unbiased=False).item() if self.returns.numel() > 1 else 0.0

    @property
    def success_rate(self) -> float | None:
        return None if self.success is None else self.success.float().mean().item()

    def to_dict(self) -> dict:
        return {"return_mean": self.mean, "return_std": self.std, "success_rate": self.success_rate,
                "episodes": self.returns.numel()}


@torch.no_grad()
def evaluate(
    policy,
    task: str,
    *,
    episodes: int = 100,
    seed: int = 0,
    obs_noise: float = 0.0,
    act_noise: float = 0.0,
    noise_mode: str = "mix",
    obs_noise_dims: Sequence[int] | torch.Tensor | None = None,
    device: str | torch.device = "cpu",
    max_steps: int | None = None,
) -> EvalResult:
    """Run ``episodes`` full episodes of ``policy`` (deterministic) on ``task``.

    All episodes run in one batched env, seeded by ``seed`` (reset states and noise),
    each counted up to its first ``done`` (a terminated episode's env is reset and ignored; the rollout stops
    once every episode has ended, so a policy that crashes everywhere costs its episodes' length, not
    ``max_steps``; ``success`` sees that rollout),
    with the disturbance ``obs_noise``/``act_noise`` (see :func:`torchrl_ccil.suite.envs.make_env`;
    ``obs_noise_dims`` keeps the sensor noise to some observation dims). ``max_steps`` caps an episode
    (default: the task's length; shorter only for quick checks, since success tests read the episode's end).
    Gymnasium tasks reuse their simulators across calls (``make_env(..., reuse=True)``):
    the result depends only on the arguments, not on what ran before.

    Examples:
        >>> from torchrl_ccil.suite import make_expert
        >>> res = evaluate(make_expert("pendulum"), "pendulum", episodes=4, seed=0)
        >>> res.success_rate
        1.0
    """
    spec = task_spec(task)
    max_steps = spec.max_steps if max_steps is None else check_int("max_steps", max_steps, minimum=1)
    env = make_env(
        task, batch_size=[episodes], seed=seed, obs_noise=obs_noise, act_noise=act_noise,
        noise_mode=noise_mode, obs_noise_dims=obs_noise_dims, device=device, reuse=True,
        max_steps=max_steps,  # the episode's last step is truncated, as at the task's own length
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = rollout_first_episodes(env, policy, max_steps)
    # envs that end early (a fallen Hopper) are reset and run on: count each env's first episode only
    done = rollout.get(("next", "done")).reshape(*rollout.shape, -1).any(-1)
    first_episode = (done.cumsum(-1) - done.to(torch.long)) == 0
    reward = rollout.get(("next", "reward")).reshape(*rollout.shape, -1).sum(-1) * first_episode
    # zeros where the full rollout's masked steps were: the same sum, bit for bit, as over all max_steps
    returns = torch.nn.functional.pad(reward, (0, max_steps - reward.shape[-1])).sum(-1).cpu()
    success = spec.success(rollout).cpu() if spec.success is not None else None
    return EvalResult(returns, success)


def rollout_first_episodes(env: EnvBase, policy, max_steps: int) -> TensorDictBase:
    """``env.rollout(max_steps, policy, break_when_any_done=False)``, cut short once every env has been done.

    Each step is the one of TorchRL's non-stop rollout (``step_and_maybe_reset``, the last step a plain
    ``step``), so the steps it returns are bit for bit those of the full rollout, which it stops early only
    where every env's first episode is over (``[*env.batch_size, T]``, ``T <= max_steps``). Why by hand:
    TorchRL's ``break_when_all_done`` stops stepping finished envs through partial steps (``"_step"``),
    which batched simulators do not implement, and its non-stop loop cannot be cut short.

    Examples:
        >>> from torchrl_ccil.suite import make_env
        >>> env = make_env("pendulum", batch_size=[3], seed=0)
        >>> rollout_first_episodes(env, env.rand_action, 20).shape  # the pendulum never ends early
        torch.Size([3, 20])
    """
    # TorchRL's "done" is "terminated" or "truncated": reading the done entries alone is enough
    done_keys = [k for k in env.done_keys if (k if isinstance(k, str) else k[-1]) == "done"] or env.done_keys
    td = env.reset()
    steps, ended = [], None
    for i in range(max_steps):
        td.update(policy(td))
        if i == max_steps - 1:
            out = env.step(td)
        else:
            out, td = env.step_and_maybe_reset(td)
        steps.append(out)
        nxt = out.get("next")
        for key in done_keys:
            done = nxt.get(key).reshape(*out.shape, -1).any(-1)
            ended = done if ended is None else ended | done
        if bool(ended.all()):
            break
    return LazyStackedTensorDict.maybe_dense_stack(steps, len(env.batch_size)).refine_names(..., "time")


@lru_cache(maxsize=16)
def _expert_evaluation(task: str, episodes: int, seed: int) -> EvalResult:
    from .experts import make_expert

    return evaluate(make_expert(task), task, episodes=episodes, seed=seed)


def expert_evaluation(task: str, episodes: int = 100, seed: int = 0) -> EvalResult:
    """The task expert's noise-free evaluation over ``episodes`` episodes (``seed``), cached per process.

    Evaluation is deterministic in its arguments, so the racing score's reference and a test of the expert
    itself can share one run (an f1tenth evaluation takes about a minute here). Each call returns its own
    copy: changing it never changes the cache.

    Examples:
        >>> res = expert_evaluation("pendulum", episodes=2, seed=1)
        >>> res.returns.shape, expert_evaluation("pendulum", episodes=2, seed=1).mean == res.mean
        (torch.Size([2]), True)
    """
    res = _expert_evaluation(task, int(episodes), int(seed))
    return EvalResult(res.returns.clone(), None if res.success is None else res.success.clone())


def expert_mean_return(task: str, episodes: int = 100, seed: int = 0) -> float:
    """The task expert's mean return over ``episodes`` noise-free episodes (cached per process)."""
    return expert_evaluation(task, episodes, seed).mean


def normalized_score(result: EvalResult, task: str, *, expert_episodes: int = 100, expert_seed: int = 0) -> float:
    """The paper's racing "Avg. Score": each episode's return ÷ the expert's mean return, averaged.

    The expert is recorded over ``expert_episodes`` random starts (``expert_seed``), so the
    expert's own score is 1.00 by construction.

    Examples:
        >>> from torchrl_ccil.suite import make_expert
        >>> res = evaluate(make_expert("pendulum"), "pendulum", episodes=4, seed=1)
        >>> 0.9 < normalized_score(res, "pendulum", expert_episodes=4, expert_seed=1) < 1.1
        True
    """
    ref = expert_mean_return(task, expert_episodes, expert_seed)
    return (result.returns / ref).mean().item()
