"""Pendulum domains, expert, disturbance, demonstrations and evaluation."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_ccil.data import validate_transitions
from torchrl_ccil.suite import load_demos, make_env
from torchrl_ccil.suite.envs import Disturbance, PendulumEnv
from torchrl_ccil.suite.envs import pendulum as P
from torchrl_ccil.suite.evaluation import evaluate
from torchrl_ccil.suite.experts import make_expert, pendulum_expert_action


def rk4_state_space(s, a, dt=P.DT):
    """Independent RK4 on the 3-dim state ODE of App. E.7 (ds/dt in s coordinates)."""

    def f(s):
        sin, cos, w = s.unbind(-1)
        return torch.stack([w * cos, -w * sin, -P.G / P.LENGTH * sin + a[..., 0].clamp(-3, 3)], -1)

    k1 = f(s)
    k2 = f(s + 0.5 * dt * k1)
    k3 = f(s + 0.5 * dt * k2)
    k4 = f(s + dt * k3)
    return s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_transition_matches_an_independent_rk4():
    g = torch.Generator().manual_seed(0)
    theta = 2 * math.pi * torch.rand(2000, generator=g, dtype=torch.float64)
    s = torch.stack([theta.sin(), theta.cos(), 8 * torch.rand(2000, generator=g, dtype=torch.float64) - 4], -1)
    a = 8 * torch.rand(2000, 1, generator=g, dtype=torch.float64) - 4  # beyond the clamp too
    ours = P.transition(s, a)
    ref = rk4_state_space(s, a)
    assert (ours - ref).abs().max() < 1e-6  # both RK4; they differ at O(dt^5)
    assert torch.allclose(ours[:, 0] ** 2 + ours[:, 1] ** 2, torch.ones(2000, dtype=torch.float64))


def test_torque_is_clamped_and_reward_is_the_papers():
    s = torch.tensor([[0.0, -1.0, 0.0]])  # upright, still
    assert torch.equal(P.transition(s, torch.tensor([[10.0]])), P.transition(s, torch.tensor([[3.0]])))
    assert P.reward(s, torch.zeros(1, 1)).item() == pytest.approx(0.0, abs=1e-10)
    down = torch.tensor([[0.0, 1.0, 2.0]])
    assert P.reward(down, torch.tensor([[1.0]])).item() == pytest.approx(-0.5 * (math.pi**2 + 4) - 0.5)


def test_wall_reflects_every_crossing_even_fast_ones():
    # approach the wall at π/3 from below at increasing speeds, up to 20 rad/s (0.4 rad per step)
    w = P.WALL_ANGLE
    for speed in (0.5, 5.0, 20.0):
        theta = torch.tensor([w - 0.5 * speed * P.DT], dtype=torch.float64)
        s = torch.stack([theta.sin(), theta.cos(), torch.tensor([speed], dtype=torch.float64)], -1)
        nxt = P.transition(s, torch.zeros(1, 1, dtype=torch.float64), wall=True)
        th_next = torch.atan2(nxt[0, 0], nxt[0, 1])
        assert th_next < w, speed  # never past the wall
        assert nxt[0, 2] < 0  # velocity reversed
        free = P.transition(s, torch.zeros(1, 1, dtype=torch.float64))
        assert torch.atan2(free[0, 0], free[0, 1]) > w  # without the wall it would have crossed
    # far from the wall, both variants agree; the antipode (θ = π/3 + π) is not a wall
    s = torch.tensor([[math.sin(w + math.pi - 0.01), math.cos(w + math.pi - 0.01), 2.0]], dtype=torch.float64)
    assert torch.allclose(P.transition(s, torch.zeros(1, 1, dtype=torch.float64), wall=True),
                          P.transition(s, torch.zeros(1, 1, dtype=torch.float64)))


@pytest.mark.parametrize("wall", [False, True])
def test_torchrl_env_specs_and_batching(wall):
    for bs in ([], [7]):
        env = PendulumEnv(wall=wall, batch_size=bs)
        check_env_specs(env)
    env = make_env("pendulum-wall" if wall else "pendulum", batch_size=[3], obs_noise=0.01, act_noise=0.01)
    check_env_specs(env)
    r = env.rollout(600, break_when_any_done=False)
    assert r["next", "truncated"].squeeze(-1).sum(-1).tolist() == [1, 1, 1]  # 500-step episodes
    assert r["next", "truncated"][:, 499].all()


@pytest.mark.parametrize("env_id", ["torchrl_ccil/Pendulum-v0", "torchrl_ccil/PendulumWall-v0"])
def test_gymnasium_ids_pass_the_checker(env_id):
    gym = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(pendulum_expert_action(torch.as_tensor(obs)).numpy())
        steps += 1
        if term or trunc:
            break
    assert steps == 500 and info["upright"]  # the expert swings up in the gymnasium version too


@pytest.mark.parametrize("task", ["pendulum", "pendulum-wall"])
def test_expert_swings_up(task):
    res = evaluate(make_expert(task), task, episodes=200, seed=123)
    assert res.success_rate >= 0.99
    assert res.mean > -2500


def test_disturbance_statistics_and_clean_actions():
    obs = torch.zeros(20000, 3)
    env = make_env("pendulum", batch_size=[20000], seed=0)
    d = Disturbance(0.2, 0.0, mode="mix", seed=0)
    env.append_transform(d)
    td = env.reset()
    noisy = td["observation"]
    state = td["state"]
    # mix: (1 - n)·x + n·u with u ~ N(0, 1) for the unbounded observation box
    resid = (noisy - 0.8 * state) / 0.2
    assert resid.mean().abs() < 0.03 and (resid.std() - 1).abs() < 0.03
    # actions: uniform over the [-3, 3] box, mixed; the rollout records the clean action
    env2 = make_env("pendulum", batch_size=[20000], seed=0, act_noise=0.5)
    td = env2.reset()
    td["action"] = torch.ones(20000, 1)
    applied = env2.transform[-1].inv(td.clone())["action"]
    u = (applied - 0.5) / 0.5
    assert u.min() >= -3 and u.max() <= 3 and (u.mean()).abs() < 0.05 and (u.var() - 3.0).abs() < 0.1
    out = env2.step(td)
    assert torch.equal(out["action"], torch.ones(20000, 1))
    g = Disturbance(0.1, mode="gaussian", seed=1)
    x = g._perturb(obs, 0.1, None)
    assert (x.std() - 0.1).abs() < 0.005
    with pytest.raises(ValueError, match="mode"):
        Disturbance(0.1, mode="uniform")


def test_disturbance_on_some_observation_dims_only():
    """obs_noise_dims: the unmasked run's very noise on the chosen dims, the clean reading elsewhere."""
    policy = make_expert("pendulum")
    full = make_env("pendulum", batch_size=[64], seed=3, obs_noise=0.3).rollout(20, policy=policy)
    runs = [make_env("pendulum", batch_size=[64], seed=3, obs_noise=0.3, obs_noise_dims=dims).rollout(20, policy=policy)
            for dims in ([0, 2], torch.tensor([True, False, True]))]
    for part in runs:
        # reset obs: same state, so the noisy dims equal the full run's and dim 1 is the true reading
        assert torch.equal(part["observation"][:, 0, [0, 2]], full["observation"][:, 0, [0, 2]])
        assert torch.equal(part["observation"][..., 1], part["state"][..., 1])
        assert not torch.equal(part["observation"][..., 0], part["state"][..., 0])
    assert torch.equal(runs[0]["observation"], runs[1]["observation"])  # indices and mask mean the same
    with pytest.raises(ValueError, match="out of range"):
        make_env("pendulum", batch_size=[2], obs_noise=0.1, obs_noise_dims=[3]).reset()
    with pytest.raises(ValueError, match="mask of 2 dims"):
        make_env("pendulum", batch_size=[2], obs_noise=0.1, obs_noise_dims=[True, False]).reset()
    with pytest.raises(ValueError, match="set obs_noise"):
        make_env("pendulum", obs_noise_dims=[0])
    with pytest.raises(ValueError, match="set obs_noise"):  # actuator noise alone: the dims would be ignored
        make_env("pendulum", act_noise=0.1, obs_noise_dims=[0])
    with pytest.raises(ValueError, match="list of dim indices"):
        Disturbance(0.1, obs_dims=[0.5])
    none = make_env("pendulum", batch_size=[4], seed=3, obs_noise=0.3, obs_noise_dims=[]).reset()
    assert torch.equal(none["observation"], none["state"])  # no dim chosen: the sensors read true


def test_disturbance_does_not_move_the_true_state():
    env = make_env("pendulum", batch_size=[5], seed=0, obs_noise=0.3)
    r = env.rollout(3, policy=make_expert("pendulum"))
    nxt = P.transition(r["state"][:, 0], r["action"][:, 0])
    assert torch.allclose(r["next", "state"][:, 0], nxt)
    assert not torch.allclose(r["observation"], r["state"])


def test_demos_are_deterministic_cached_and_episode_safe(tmp_path):
    rb = load_demos("pendulum", num_trajectories=4, seed=7, cache_dir=tmp_path)
    td = rb.storage[:]
    assert len(rb) == 2000 and td["episode"].unique().numel() == 4
    keys = ("observation", "action", ("next", "observation"), "step_count", ("next", "step_count"))
    validate_transitions(td.select(*keys).clone())
    assert torch.allclose(td["next", "observation"], P.transition(td["observation"], td["action"]), atol=1e-6)
    again = load_demos("pendulum", num_trajectories=4, seed=7, cache_dir=tmp_path / "other")
    assert (again.storage[:]["observation"] == td["observation"]).all()
    cached = load_demos("pendulum", num_trajectories=4, seed=7, cache_dir=tmp_path)
    assert torch.equal(cached.storage[:]["action"], td["action"])
    with pytest.raises(RuntimeError):
        rb.extend(td[:2])  # read-only dataset


def test_new_expert_weights_never_read_old_demonstrations(tmp_path, monkeypatch):
    """The cache is named by the expert: weights that change (a retrained expert) collect anew."""
    import torchrl_ccil.suite.demos as demos

    load_demos("pendulum", num_trajectories=1, seed=0, cache_dir=tmp_path)
    weights = tmp_path / "pendulum.pt"
    monkeypatch.setattr(demos, "expert_weights_path", lambda task: weights)
    weights.write_bytes(b"expert one")
    load_demos("pendulum", num_trajectories=1, seed=0, cache_dir=tmp_path)
    weights.write_bytes(b"expert two")
    load_demos("pendulum", num_trajectories=1, seed=0, cache_dir=tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir() if p.is_dir())
    assert len(names) == 3 and any("expert-scripted" in n for n in names), names


def test_evaluate_reports_returns_and_success():
    res = evaluate(make_expert("pendulum"), "pendulum", episodes=8, seed=0, obs_noise=0.01, act_noise=0.01)
    assert res.returns.shape == (8,) and res.success.shape == (8,)
    d = res.to_dict()
    assert set(d) == {"return_mean", "return_std", "success_rate", "episodes"}
    zero = evaluate(lambda td: td.set("action", torch.zeros(*td.shape, 1)), "pendulum", episodes=8, seed=0)
    assert zero.success_rate == 0.0 and zero.mean < res.mean
    with pytest.raises(ValueError, match="unknown task"):
        make_env("cartpole")
