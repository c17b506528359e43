"""Ground-truth steps (the label audit's simulator) and the batched evaluation path."""

import pytest
import torch

from torchrl_ccil.suite import TASKS, make_env
from torchrl_ccil.suite.evaluation import evaluate
from torchrl_ccil.suite.experts import make_expert

pytest.importorskip("mujoco")


@pytest.mark.parametrize("task", ["hopper", "walker2d", "halfcheetah", "ant", "drone-hover", "drone-gate"])
def test_ground_truth_step_reproduces_the_env(task):
    """Set the state from an observation, step, compare with the env's own next observation."""
    step = TASKS[task].ground_truth()
    batch = [3] if task.startswith("drone") else []
    td = make_env(task, batch_size=batch, seed=0).rollout(50, make_expert(task), break_when_any_done=False)
    td = td.reshape(-1)
    obs, act, nxt = td["observation"], td["action"], td["next", "observation"]
    keep = step.unclipped(obs) if hasattr(step, "unclipped") else torch.ones(obs.shape[0], dtype=torch.bool)
    keep &= ~td["next", "done"].reshape(-1)  # a reset's first observation is not a step
    assert keep.sum() > 20
    err = (step(obs[keep], act[keep]) - nxt[keep]).abs().max().item()
    # float32 observations; HalfCheetah's larger velocities round at ~1e-4
    assert err < (2e-4 if task == "halfcheetah" else 1e-5), err


def test_hopper_clipped_velocities_are_flagged():
    step = TASKS["hopper"].ground_truth()
    obs = torch.zeros(2, 11)
    obs[1, 7] = 10.0  # the -v4 env clips qvel at ±10: this row does not determine its state
    assert step.unclipped(obs).tolist() == [True, False]


def test_tasks_without_ground_truth_say_why():
    for task in ("f1tenth", "coffee-pull"):
        assert TASKS[task].ground_truth is None and TASKS[task].no_ground_truth_reason


@pytest.mark.parametrize("task", ["hopper", "drawer-close"])
def test_evaluation_reuses_simulators_and_depends_only_on_its_arguments(task):
    """A reused vector env gives the same episodes as a fresh one; other seeds give other episodes."""
    if task == "drawer-close":
        pytest.importorskip("metaworld")
    from torchrl_ccil.suite.envs import gym_tasks

    spec = TASKS[task]
    policy = make_expert(task)
    kwargs = dict(episodes=3, obs_noise=0.01, act_noise=0.01)
    short = type(spec)(**{**spec.__dict__, "max_steps": 40})
    old = TASKS[task]
    TASKS[task] = short
    try:
        gym_tasks._VECTOR_ENVS.pop((task, 3), None)
        first = evaluate(policy, task, seed=5, **kwargs).returns
        other = evaluate(policy, task, seed=6, **kwargs).returns
        again = evaluate(policy, task, seed=5, **kwargs).returns  # reused simulators, after other episodes
        gym_tasks._VECTOR_ENVS.pop((task, 3), None)
        fresh = evaluate(policy, task, seed=5, **kwargs).returns
    finally:
        TASKS[task] = old
    assert torch.equal(first, again) and torch.equal(first, fresh)
    assert not torch.equal(first, other)
