"""The drone domain: acceptance checks D1–D3 of ../shared/docs/domains-drone-racing.md, specs, demos."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

pytest.importorskip("mujoco")

from torchrl_ccil.suite import TASKS, make_env  # noqa: E402
from torchrl_ccil.suite.envs.drone import DRONE_TASKS, HOVER_RPM, MAX_RPM, DroneEnv  # noqa: E402
from torchrl_ccil.suite.experts import make_expert  # noqa: E402


def test_d1_constants():
    assert abs(HOVER_RPM - 14468.4) < 0.1 and abs(MAX_RPM - 21702.6) < 0.1


def _accelerations(rpm) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular (body) acceleration from rest, level, after one 1/240 s step."""
    env = DroneEnv("drone-hover", batch_size=[1], seed=0)
    env.reset()
    env.qvel[:] = 0.0
    env.qpos[:, 3:7] = (1, 0, 0, 0)
    env.step(TensorDict(action=torch.tensor([rpm], dtype=torch.float32), batch_size=[1]))
    return env.qvel[0, :3] * 240, env.qvel[0, 3:6] * 240


def test_d1_hover_thrust_and_torque_signs():
    lin, ang = _accelerations([HOVER_RPM] * 4)
    assert abs(lin[2]) < 1e-3 and np.abs(ang).max() < 1e-9
    _, ang = _accelerations([HOVER_RPM, HOVER_RPM * 1.01, HOVER_RPM, HOVER_RPM * 1.01])  # rpm1, rpm3 up
    assert ang[2] > 0 and abs(ang[0]) < 1e-6 * abs(ang[2]) + 1e-9
    _, ang = _accelerations([HOVER_RPM * 1.01, HOVER_RPM * 1.01, HOVER_RPM, HOVER_RPM])  # rpm0, rpm1 up
    assert ang[0] > 0


@pytest.mark.parametrize("task", DRONE_TASKS)
def test_specs(task):
    check_env_specs(make_env(task, batch_size=[2], seed=0))
    check_env_specs(make_env(task, seed=0, obs_noise=3e-4, act_noise=3e-4))


def test_d2_episode_and_demo_shapes(tmp_path):
    from torchrl_ccil.suite import load_demos

    td = load_demos("drone-gate", num_trajectories=2, seed=1, cache_dir=tmp_path).storage[:]
    obs, act = td["observation"].reshape(2, 4802, 20), td["action"].reshape(2, 4802, 4)
    assert obs.shape == (2, 4802, 20) and act.shape == (2, 4802, 4)
    assert td["next", "done"].reshape(2, 4802)[:, -1].all() and td["next", "done"].sum() == 2
    assert act.min() >= 9440.3 and act.max() <= 21666.4  # the PID's PWM clip in RPM
    # every random perturbation is present: start, start velocity, goal differ between episodes
    assert not torch.equal(obs[0, 0, :3], obs[1, 0, :3])
    assert (obs[:, 0, 10:16].abs() > 0).all()  # N(0, 0.005) start velocities
    assert (obs[:, 0, 16:20] == 0).all()  # no RPM applied yet
    # executed action = recorded (clean) PID action + 0.1·N(0, 1) RPM
    executed = td["next", "observation"][:, 16:20]
    assert 0.08 < (executed - td["action"]).std() < 0.12


@pytest.mark.parametrize("task", DRONE_TASKS)
def test_d3_expert_accuracy(task):
    env = make_env(task, batch_size=[3], seed=7)
    ro = env.rollout(4802, policy=make_expert(task), break_when_any_done=False)
    pos, target = ro["next", "observation"][..., :3], ro["target"]
    ret = ro["next", "reward"].sum((-2, -1))
    assert TASKS[task].success(ro).all()
    if task == "drone-hover":
        assert ((pos[:, -1] - target[:, -1]).norm(dim=-1) < 0.01).all()
        assert (ro["action"][:, -1] - HOVER_RPM).abs().max() < 1.0
        assert (ret - (-470.0)).abs().max() < 0.1 * 470
    elif task == "drone-gate":
        assert (ret - (-4295.0)).abs().max() < 0.1 * 4295 and not ro["next", "contact"].any()
    else:
        err = (pos[:, 240:] - target[:, 240:]).norm(dim=-1)
        assert err.mean() < 0.05 and ret.abs().max() < 20.0


def test_unknown_task_option_is_a_clear_error():
    with pytest.raises(ValueError, match="does not take the option"):
        make_env("pendulum", hover_z=1.0)
    env = make_env("drone-hover", seed=0, hover_z=1.0)  # a drone option reaches the drone env
    env.reset()
    assert abs(env.base_env._goal[0, 2] - 1.0) < 0.01
