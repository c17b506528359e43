"""DeepMind Control tasks through TorchRL's DMControlEnv: specs, batching, the true step."""

import pytest
import torch

pytest.importorskip("dm_control")
pytest.importorskip("mujoco")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_ccil.suite import make_env, task_spec  # noqa: E402
from torchrl_ccil.suite.envs.dmc import DMC_TASKS  # noqa: E402


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_specs_float32_observation_and_episode_length(task):
    env = make_env(task, seed=0)
    check_env_specs(env)
    ro = env.rollout(3)
    assert ro["observation"].dtype == torch.float32 and ro["observation"].ndim == 2
    assert task_spec(task).max_steps == 1000


def test_batched_envs_are_seeded_apart_and_reproducible():
    a = make_env("dmc-cartpole-swingup", batch_size=[3], seed=5).reset()["observation"]
    b = make_env("dmc-cartpole-swingup", batch_size=[3], seed=5).reset()["observation"]
    assert torch.equal(a, b) and not torch.equal(a[0], a[1])


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_ground_truth_matches_the_env_step(task):
    """Set the state from each observation, step the task's own model, compare with the env's next observation."""
    env = make_env(task, seed=1)
    ro = env.rollout(200)  # random actions
    step = task_spec(task).ground_truth()
    pred = step(ro["observation"], ro["action"])
    nxt = ro["next", "observation"]
    # to 1e-5, relative where an entry exceeds 1: walker's float32 joint velocities reach ~40 (one float32 step
    # there is 4e-6), and contacts amplify the observation's rounding a little (measured: ≤ 7e-6 relative)
    assert ((pred - nxt).abs() / nxt.abs().clamp_min(1.0)).max() < 1e-5
    # the step is a function of the row alone: any order, any batch gives the same rows
    perm = torch.randperm(200)
    assert torch.equal(step(ro["observation"][perm], ro["action"][perm]), pred[perm])


def test_missing_expert_says_how_to_train_one():
    from torchrl_ccil.suite import make_expert

    with pytest.raises(FileNotFoundError, match="recipes/train_expert.py --task dmc-walker-walk"):
        make_expert("dmc-walker-walk")


def _shipped(task: str) -> bool:
    """Whether the task's weights are committed: recipes/train_expert.py writes an expert in training in place."""
    import subprocess

    from torchrl_ccil.suite.experts import expert_weights_path

    weights = expert_weights_path(task)
    try:
        out = subprocess.run(["git", "ls-files", "--error-unmatch", str(weights)], cwd=weights.parent,
                             capture_output=True, check=False)
    except FileNotFoundError:  # no git: an installed package ships only committed weights
        return True
    return out.returncode == 0 or b"not a git repository" in out.stderr


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_a_short_expert_rollout_stays_in_the_box_and_beats_random_actions(task):
    from torchrl_ccil.suite import make_expert

    try:
        expert = make_expert(task)
    except FileNotFoundError as e:
        pytest.skip(f"{task}: expert weights not shipped yet ({str(e).splitlines()[0]})")
    if not _shipped(task):
        pytest.skip(f"{task}: the weights here are an expert still in training (not committed)")
    env = make_env(task, batch_size=[4], seed=7)
    with torch.no_grad():
        ro = env.rollout(300, expert, break_when_any_done=False)
        rand = env.rollout(300, break_when_any_done=False)
    assert ro["action"].abs().max() <= 1.0 and torch.isfinite(ro["observation"]).all()
    # measured (seed 7, 300 steps): cartpole expert 163 vs random 2.7
    ret, rand_ret = ro["next", "reward"].sum((1, 2)).mean(), rand["next", "reward"].sum((1, 2)).mean()
    assert ret >= 10 * rand_ret + 50, (ret, rand_ret)


def test_reacher_succeeds_on_its_reward_event_and_the_others_define_none():
    from torchrl_ccil.suite.envs.dmc import rewarded_tail

    for task in ("dmc-cartpole-swingup", "dmc-walker-walk", "dmc-finger-spin"):
        assert task_spec(task).success is None, task
    env = make_env("dmc-reacher-easy", batch_size=[2], seed=3)
    ro = env.rollout(1000, break_when_any_done=False)  # random actions never hold the target for 100 steps
    assert not task_spec("dmc-reacher-easy").success(ro).any()
    ro.set(("next", "reward"), torch.ones_like(ro["next", "reward"]))
    assert task_spec("dmc-reacher-easy").success(ro).all() and rewarded_tail(ro, steps=1000).all()


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_vector_env_gives_the_serial_env_episodes_bit_for_bit(task):
    from torchrl.envs import SerialEnv

    from torchrl_ccil.suite.envs.dmc import DMCVectorEnv, _single

    steps = 1003 if task == "dmc-cartpole-swingup" else 40  # cartpole: across the time limit and the reset after
    serial, vector = SerialEnv(2, lambda: _single(task)), DMCVectorEnv(task, 2)
    check_env_specs(vector)
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(steps, 2, serial.action_spec.shape[-1], generator=g) * 2 - 1
    runs = []
    for env in (serial, vector):
        env.set_seed(40)
        td, out = env.reset(), []
        for t in range(steps):
            step, td = env.step_and_maybe_reset(td.set("action", actions[t]))
            out.append(step.exclude("action").clone())
        runs.append(torch.stack(out, 1))
    a, b = runs
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key
    if steps > 1000:
        assert a["next", "truncated"].sum() == 2
    serial.close()


def test_reused_simulators_give_the_episodes_of_fresh_ones():
    """make_env(..., reuse=True) keeps the suite envs (evaluate does): a seeded reuse is a fresh env."""
    def run(reuse):
        env = make_env("dmc-finger-spin", batch_size=[2], seed=7, reuse=reuse)
        g = torch.Generator().manual_seed(0)
        td, out = env.reset(), []
        for _ in range(30):
            step, td = env.step_and_maybe_reset(td.set("action", torch.rand(2, 2, generator=g) * 2 - 1))
            out.append(step["next", "observation"].clone())
        return torch.stack(out)

    fresh = run(False)
    first, again = run(True), run(True)  # the second call reuses the first one's simulators, mid-episode
    assert torch.equal(fresh, first) and torch.equal(fresh, again)
