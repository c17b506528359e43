"""`evaluate` stops once every episode has ended, and measures exactly what the full rollout measured."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_ccil.suite import make_env, task_spec
from torchrl_ccil.suite.evaluation import evaluate, rollout_first_episodes
from torchrl_ccil.suite.experts import make_expert


def _full(policy, task, episodes, seed):
    """The evaluation as it ran before the early stop: TorchRL's non-stop rollout over ``max_steps``."""
    env = make_env(task, batch_size=[episodes], seed=seed, reuse=True)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(task_spec(task).max_steps, policy=policy, break_when_any_done=False, auto_reset=True)


def _same(a, b):
    assert a.shape == b.shape and set(a.keys(True, True)) == set(b.keys(True, True))
    for k in a.keys(True, True):  # bit for bit (the NaN of a native autoreset's invalid observation included)
        torch.testing.assert_close(a.get(k), b.get(k), rtol=0, atol=0, equal_nan=True, msg=str(k))


def _full_torque(td):
    return td.set("action", torch.ones(td.shape + (3,)))


@pytest.mark.parametrize("case", ["hopper-falls", "pendulum-expert"])
def test_the_cut_rollout_is_the_full_rollouts_prefix_and_gives_the_same_result(case):
    task, kind = case.split("-")
    if task == "hopper":
        pytest.importorskip("mujoco")
    policy = _full_torque if kind == "falls" else make_expert(task)
    episodes, seed = (5, 3) if kind == "falls" else (2, 1)
    full = _full(policy, task, episodes, seed)
    env = make_env(task, batch_size=[episodes], seed=seed, reuse=True)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        cut = rollout_first_episodes(env, policy, task_spec(task).max_steps)
    T = cut.shape[-1]
    if kind == "falls":  # every hopper falls within a few dozen steps: the rest of the 1000 is never run
        assert T < 100 and cut["next", "done"][:, :T].any(-2).all()
    else:  # the pendulum never ends early: the whole episode
        assert T == task_spec(task).max_steps
    _same(full[..., :T], cut)
    # and evaluate() reads the same returns (and success) off it
    res = evaluate(policy, task, episodes=episodes, seed=seed)
    done = full["next", "done"].squeeze(-1)
    first = (done.cumsum(-1) - done.long()) == 0
    assert torch.equal(res.returns, (full["next", "reward"].squeeze(-1) * first).sum(-1))
    success = task_spec(task).success
    assert (res.success is None) == (success is None)
    if success is not None:
        assert torch.equal(res.success, success(full))


def test_a_capped_evaluation_truncates_its_episodes_at_the_cap():
    """``max_steps`` (the recipe's ``--eval.max-steps``, quick checks only): episodes end truncated at the cap, and
    their returns are the first ``max_steps`` rewards of the whole episode."""
    expert = make_expert("pendulum")
    short = evaluate(expert, "pendulum", episodes=2, seed=4, max_steps=60)
    env = make_env("pendulum", batch_size=[2], seed=4, max_steps=60)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        ro = rollout_first_episodes(env, expert, 60)
    assert ro.shape == (2, 60) and ro["next", "truncated"][:, -1].all() and not ro["next", "done"][:, :-1].any()
    whole = _full(expert, "pendulum", 2, 4)
    assert torch.allclose(short.returns, whole["next", "reward"][:, :60].sum((-2, -1)), rtol=1e-6)
    with pytest.raises(Exception, match="max_steps"):
        evaluate(expert, "pendulum", episodes=2, seed=4, max_steps=0)
