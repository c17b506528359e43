"""MuJoCo / MetaWorld tasks, their experts, demonstrations and the D4RL / Minari conversion."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_ccil.data import TransitionError, check_episode_boundaries, convert_offline_dataset
from torchrl_ccil.suite import TASKS, load_demos, make_env, reference_data_dir
from torchrl_ccil.suite.envs import LOCOMOTION, METAWORLD
from torchrl_ccil.suite.experts import NEURAL_EXPERTS, expert_weights_path, make_expert

pytest.importorskip("gymnasium")
mujoco = pytest.importorskip("mujoco")

needs_reference = pytest.mark.skipif(
    not (reference_data_dir() / "hopper-expert-v2_25.pkl").exists(),
    reason=f"the paper's D4RL subsets are not in {reference_data_dir()} (../shared absent)",
)


def _metaworld_available() -> bool:
    try:
        import metaworld  # noqa: F401
    except ImportError:
        return False
    return True


needs_metaworld = pytest.mark.skipif(not _metaworld_available(), reason="metaworld not installed")


@pytest.mark.parametrize("task", list(LOCOMOTION))
def test_locomotion_env_specs(task):
    env = make_env(task, seed=0, obs_noise=0.01, act_noise=0.01)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["observation"].dtype == torch.float32 and td["next", "reward"].dtype == torch.float32
    assert td["observation"].isfinite().all()


@needs_metaworld
@pytest.mark.parametrize("task", list(METAWORLD))
def test_metaworld_env_specs_goal_visible(task):
    env = make_env(task, seed=1, obs_noise=0.01, act_noise=0.01)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["observation"].shape == (3, 39)
    assert td["next", "success"].dtype == torch.bool
    # the goal (last 3 dims) is observable, as in the authors' setup, not zeroed
    assert td["observation"][:, -3:].abs().sum() > 0
    assert TASKS[task].max_steps == 500


@needs_metaworld
def test_metaworld_expert_succeeds_and_demos_layout(tmp_path):
    rb = load_demos("drawer-close", num_trajectories=2, seed=3, cache_dir=tmp_path, progress=False)
    td = rb.storage[:]
    assert td.batch_size[0] == 2 * 500
    assert td["episode"].unique().tolist() == [0, 1]
    check_episode_boundaries(td)
    # each episode ends exactly once, on its 500th step, with the scripted policy succeeding
    assert td["next", "done"].sum() == 2 and bool(td["next", "truncated"][td["next", "done"]].all())
    succ = td["next", "success"].reshape(2, 500).any(-1)
    assert succ.all()
    # within an episode each row's next observation is the following row's observation
    same_ep = td["episode"][1:] == td["episode"][:-1]
    torch.testing.assert_close(td["next", "observation"][:-1][same_ep], td["observation"][1:][same_ep])
    # cached: a second call maps the same memmap, and a different seed gives other goals
    again = load_demos("drawer-close", num_trajectories=2, seed=3, cache_dir=tmp_path).storage[:]
    assert torch.equal(again["observation"], td["observation"])
    other = load_demos("drawer-close", num_trajectories=1, seed=4, cache_dir=tmp_path, progress=False).storage[:]
    assert not torch.equal(other["observation"][0, -3:], td["observation"][0, -3:])


@pytest.mark.parametrize("task", list(NEURAL_EXPERTS))
def test_neural_experts_load_and_run(task):
    path = expert_weights_path(task)
    if not path.exists():
        with pytest.raises(FileNotFoundError, match="train_expert.py"):
            make_expert(task)
        pytest.skip(f"{task}: expert weights not trained yet ({path.name})")
    blob = torch.load(path, weights_only=True)  # plain tensors and dicts only
    assert set(blob) == {"policy", "meta"}
    expert = make_expert(task)
    env = make_env(task, seed=0)
    td = env.rollout(20, policy=expert)
    assert td["action"].abs().max() <= 1.0
    assert td["action"].shape[-1] == env.full_action_spec["action"].shape[-1]


@needs_reference
def test_reference_subset_needs_opt_in_and_loads(tmp_path):
    with pytest.raises(ValueError, match="allow_pickle=True"):
        load_demos("hopper", cache_dir=tmp_path)
    rb = load_demos("hopper", cache_dir=tmp_path, allow_pickle=True)
    td = rb.storage[:]
    assert td["episode"].unique().numel() == 25 and td.batch_size[0] == 24130  # 25 trajectories, T-1 transitions each
    assert td["observation"].shape[-1] == 11 and td["action"].shape[-1] == 3
    check_episode_boundaries(td)
    # once converted the cache is memmap: no opt-in needed any more
    assert len(load_demos("hopper", cache_dir=tmp_path)) == 24130
    few = load_demos("walker2d", num_trajectories=3, cache_dir=tmp_path, allow_pickle=True).storage[:]
    assert few["episode"].unique().tolist() == [0, 1, 2]


def _d4rl_layout(n_eps: int = 3, T: int = 6, obs_dim: int = 4) -> TensorDict:
    """What TorchRL's D4RLExperienceReplay stores: float64, next obs zeroed on done rows, no episode key."""
    obs, nxt, done, term, trunc = [], [], [], [], []
    for e in range(n_eps):
        traj = torch.randn(T + 1, obs_dim, dtype=torch.float64) + 10 * e
        obs.append(traj[:-1])
        n = traj[1:].clone()
        n[-1] = 0.0  # D4RL/TorchRL zero the next observation on done rows
        nxt.append(n)
        d = torch.zeros(T, 1, dtype=torch.bool)
        d[-1] = True
        done.append(d)
        term.append(d.clone() if e == 0 else torch.zeros_like(d))
        trunc.append(torch.zeros_like(d) if e == 0 else d.clone())
    N = n_eps * T
    return TensorDict(
        observation=torch.cat(obs), action=torch.rand(N, 2, dtype=torch.float64),
        reward=torch.zeros(N, 1), done=torch.zeros(N, 1, dtype=torch.bool),
        next=TensorDict(observation=torch.cat(nxt), reward=torch.randn(N, 1, dtype=torch.float64),
                        done=torch.cat(done), terminated=torch.cat(term), truncated=torch.cat(trunc), batch_size=[N]),
        batch_size=[N],
    )


def test_d4rl_conversion_offline(tmp_path):
    raw = _d4rl_layout()
    root = tmp_path / "torchrl"
    raw.memmap(root / "fake-expert-v2")  # the folder TorchRL's D4RL class reads offline
    rb = load_demos("d4rl:fake-expert-v2", cache_dir=tmp_path, download=False)
    td = rb.storage[:]
    assert td.batch_size[0] == 3 * 5  # every zeroed done row dropped
    assert td["observation"].dtype == torch.float32
    assert not (td["next", "observation"] == 0).all(-1).any()  # no invented next state
    assert td["episode"].unique().tolist() == [0, 1, 2]
    assert td["next", "done"].sum() == 3 and td["next", "terminated"].sum() == 0
    check_episode_boundaries(td)
    torch.testing.assert_close(td["observation"][:5], raw["observation"][:5].float())
    assert len(load_demos("d4rl:fake-expert-v2", num_trajectories=2, cache_dir=tmp_path, download=False)) == 10


def test_minari_conversion_offline(tmp_path):
    raw = _d4rl_layout()
    # Minari (through TorchRL) keeps real next observations and an int episode key
    raw["next", "observation"] = raw["observation"] + 1.0
    raw["episode"] = torch.arange(3).repeat_interleave(6)
    dataset_id = "mujoco/fake/expert-v0"
    root = tmp_path / "torchrl"
    raw.memmap(root / dataset_id)
    def box(d):
        return {"type": "Box", "low": [-float("inf")] * d, "high": [float("inf")] * d, "shape": [d], "dtype": "float64"}

    spaces = {"observation_space": box(4), "action_space": box(2)}
    (root / dataset_id / "env_metadata.json").write_text(json.dumps(spaces))
    td = load_demos(f"minari:{dataset_id}", cache_dir=tmp_path, download=False).storage[:]
    assert td.batch_size[0] == 18 and td["observation"].dtype == torch.float32
    assert td["next", "done"].sum() == 3 and td["next", "terminated"].sum() == 1  # episode 0 terminated
    check_episode_boundaries(td)


def test_conversion_rejects_bad_input():
    with pytest.raises(ValueError, match="source"):
        convert_offline_dataset(_d4rl_layout(), "rlds")
    with pytest.raises(TransitionError, match="observation"):
        convert_offline_dataset(_d4rl_layout().exclude("observation"), "d4rl")
    with pytest.raises(ValueError, match="d4rl:<dataset id>"):
        load_demos("d4rl:")
