"""The racing domain: acceptance checks R1–R4 of ../shared/docs/domains-drone-racing.md, specs, data."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_ccil.suite import make_env, task_spec
from torchrl_ccil.suite.envs.f1tenth import F1TenthEnv, f1tenth_data_dir

pytest.importorskip("scipy")
pytest.importorskip("PIL")
pytestmark = pytest.mark.skipif(
    not (f1tenth_data_dir() / "map0.yaml").exists(),
    reason=f"the racing track is not in {f1tenth_data_dir()} (../shared absent)",
)


def _reference():
    from torchrl_ccil.data import load_pickle_trajectories

    return load_pickle_trajectories(f1tenth_data_dir() / "f1.pkl", allow_pickle=True)


def test_specs_batched_and_single():
    check_env_specs(make_env("f1tenth", batch_size=[3], seed=0))
    check_env_specs(make_env("f1tenth", seed=0, obs_noise=1e-3, act_noise=1e-3))
    td = make_env("f1tenth", batch_size=[2], seed=0).rollout(2)
    assert td["observation"].shape == (2, 2, 62) and td["action"].shape == (2, 2, 2)


def test_r1_first_two_speeds():
    """From rest with (0, 4.0): 0.4184 and 0.894 m/s after control steps 1 and 2 (f1.pkl)."""
    env = F1TenthEnv(batch_size=[2], seed=3)
    td = env.reset()
    speeds = []
    for _ in range(2):
        td["action"] = torch.tensor([[0.0, 4.0]] * 2)
        td = env.step(td)["next"].clone()
        speeds.append(td["observation"][:, 0])
    ref = _reference()["observation"][:3, 0]
    torch.testing.assert_close(speeds[0], torch.full((2,), 0.4184), atol=2e-4, rtol=0)
    torch.testing.assert_close(speeds[1], torch.full((2,), 0.894), atol=1e-3, rtol=0)
    torch.testing.assert_close(torch.stack([speeds[0][0], speeds[1][0]]), ref[1:3].float(), atol=1e-3, rtol=0)


def test_r2_expert_succeeds_from_100_starts():
    from torchrl_ccil.suite.evaluation import expert_evaluation

    res = expert_evaluation("f1tenth", episodes=100, seed=0)
    assert res.success_rate == 1.0
    assert abs(res.mean - 3153.37) < 0.02 * 3153.37  # f1.pkl's return


def test_r3_observation_statistics_match_the_authors_demo():
    from torchrl_ccil.suite.experts import make_expert

    env = make_env("f1tenth", seed=1)
    ro = env.rollout(task_spec("f1tenth").max_steps, policy=make_expert("f1tenth"))
    obs = ro["observation"]
    ref = _reference()["observation"].float()
    assert obs.shape == (800, 62)
    lidar, ref_lidar = obs[:, 1:61], ref[:, 1:61]
    assert abs(lidar.mean() - ref_lidar.mean()) < 0.05 * ref_lidar.mean()
    assert abs(lidar.min() - ref_lidar.min()) < 0.05 * ref_lidar.min()
    assert abs(lidar.max() - ref_lidar.max()) < 0.01 * ref_lidar.max()
    side = [9, 10, 11, 12, 13, 47, 48, 49, 50, 51, 52]
    assert abs(lidar[:, side].mean() - ref_lidar[:, side].mean()) < 0.05 * ref_lidar[:, side].mean()
    assert abs(lidar[:, 30].mean() - ref_lidar[:, 30].mean()) < 0.1 * ref_lidar[:, 30].mean()
    assert abs(obs[:, 0].mean() - 3.97) < 0.05
    assert (obs[:, 61] == 0).all()


@pytest.mark.parametrize("full_scan", [False, True])
def test_r4_wall_crash_ends_the_episode(full_scan):
    """Full throttle straight ahead hits a wall: collision flag, zero speed, done before 800 steps.
    ``full_scan=True`` (every beam, every physics step) gives the same outcome as the fast path."""
    env = make_env("f1tenth", batch_size=[2], seed=5, full_scan=full_scan)
    td = env.reset()
    steps = 0
    while not td["done"].any() and steps < 400:
        td["action"] = torch.tensor([[0.0, 8.0]] * 2)
        td = env.step(td)["next"].clone()
        steps += 1
    assert td["done"].any() and steps < 800
    crashed = td["done"].squeeze(-1)
    assert td["collision"][crashed].all() and td["terminated"][crashed].all()
    assert (td["observation"][crashed, 0] == 0).all() and (td["observation"][crashed, 61] == 1).all()
    rollout = TensorDict({"next": td}, batch_size=td.batch_size).unsqueeze(1)  # [2, 1] like a rollout
    assert not task_spec("f1tenth").success(rollout)[crashed].any()
    if not full_scan:
        test_r4_wall_crash_ends_the_episode.steps = steps
    else:
        assert steps == getattr(test_r4_wall_crash_ends_the_episode, "steps", steps)


def test_a_diverging_car_ends_its_episode_with_finite_numbers():
    """The single-track model blows up when reversing at speed (state measured from a BC policy in the campaign):
    the car stops at its last finite state, the episode ends as a crash flagged ``diverged``, nothing is NaN."""
    env = make_env("f1tenth", batch_size=[2], seed=5)
    td = env.reset()
    blown = torch.tensor([76.835, -63.695, -0.2293, -4.355, -7.04e34, -2.01e36, 7.47e34])
    env._state[0] = blown
    td["action"] = torch.tensor([[0.4189, -5.0], [0.0, 2.0]])
    out = env.step(td)["next"]
    assert out["diverged"][0].item() and out["done"][0].item() and out["collision"][0].item()
    assert not out["diverged"][1].item() and not out["done"][1].item()  # the other car drives on
    for key in ("observation", "state", "reward"):
        assert torch.isfinite(out[key]).all(), key
    assert out["observation"][0, 0] == 0  # stopped, as at a collision
    assert not env.reset()["diverged"].any()


def test_reference_demo_loads_only_with_opt_in(tmp_path):
    from torchrl_ccil.suite import load_demos

    with pytest.raises(ValueError, match="allow_pickle=True"):
        load_demos("f1tenth", source="reference", cache_dir=tmp_path)
    ref = load_demos("f1tenth", source="reference", allow_pickle=True, cache_dir=tmp_path).storage[:]
    assert ref.batch_size[0] == 799 and ref["observation"].shape[-1] == 62
    assert (ref["action"][:, 1] == 4.0).all()


def test_r5_score_pipeline():
    """Score = return ÷ the expert's mean return (expert = 1.00 by construction); success = 800 steps.
    The cached reference stands for any run with its arguments because the env is deterministic in
    its seed: two fresh 60-step expert rollouts are compared first."""
    from torchrl_ccil.suite.evaluation import evaluate, expert_evaluation, normalized_score
    from torchrl_ccil.suite.experts import make_expert

    runs = [make_env("f1tenth", batch_size=[2], seed=0).rollout(60, policy=make_expert("f1tenth")) for _ in range(2)]
    assert torch.equal(runs[0]["next", "observation"], runs[1]["next", "observation"])
    assert torch.equal(runs[0]["next", "reward"], runs[1]["next", "reward"])

    # r2's run, read from the cache (one file's tests share a process, --dist loadfile), and the reference's
    res = expert_evaluation("f1tenth", episodes=100, seed=0)
    assert normalized_score(res, "f1tenth", expert_episodes=100, expert_seed=0) == pytest.approx(1.0, abs=1e-6)
    crash = evaluate(lambda td: td.set("action", torch.zeros(td.shape + (2,)) + torch.tensor([0.0, 8.0])),
                     "f1tenth", episodes=2, seed=0)
    assert crash.success_rate == 0.0
    assert normalized_score(crash, "f1tenth", expert_episodes=100, expert_seed=0) < 0.5


def test_a_scan_stopped_at_a_limit_is_the_full_scan_below_it():
    """``Lidar.scan(limit=...)``: every range under its limit is the full march's, bit for bit; every range the
    limit stopped lies above the limit and at most the true range (what the iTTC check needs)."""
    env = F1TenthEnv(batch_size=[64], seed=2)
    env.reset()
    pose = env._state[:, [0, 1, 4]]
    full = env.lidar.scan(pose)
    limit = torch.rand(64, 1080, generator=torch.Generator().manual_seed(0)) * 3.0
    cut = env.lidar.scan(pose, limit=limit)
    below = full <= limit
    assert below.any() and (~below).any()
    assert torch.equal(cut[below], full[below])
    assert (cut[~below] > limit[~below]).all() and (cut[~below] <= full[~below]).all()


def test_collisions_with_the_stopped_scan_are_the_full_scans():
    """Cars weaving into walls, forwards and in reverse, over 40 control steps: the states, collisions and
    observations of the fast iTTC path (near cars only, rays stopped past the hit bound) are ``full_scan``'s."""
    gen = torch.Generator().manual_seed(7)
    actions = torch.stack([torch.rand(40, 16, generator=gen) * 0.84 - 0.42,
                           torch.rand(40, 16, generator=gen) * 14.0 - 3.0], -1)
    runs = []
    for full_scan in (False, True):
        env = F1TenthEnv(batch_size=[16], seed=11, full_scan=full_scan)
        td = env.reset()
        seen = []
        for a in actions:
            td["action"] = a
            td = env.step(td)["next"].clone()
            seen.append(td.select("observation", "state", "collision"))
            if td["done"].any():
                td = env.reset(td.set("_reset", td["done"].clone()))
        runs.append(torch.stack(seen))
    assert runs[0]["collision"].sum() > 5  # the check is exercised
    assert (runs[0] == runs[1]).all()
