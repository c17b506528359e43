"""A user's own data (issue 38): D4RL-format HDF5, a dumped TorchRL buffer, a local Minari dataset, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil.data import TransitionError
from torchrl_ccil.data.datasets import load_dumped_buffer, open_dataset


def _episodes(lengths, obs_dim=3, seed=0):
    """Random-walk episodes: observations [T + 1] per episode, actions [T]."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for t in lengths:
        obs = torch.randn(1, obs_dim, generator=g) + torch.cumsum(0.1 * torch.randn(t + 1, obs_dim, generator=g), 0)
        out.append((obs, torch.randn(t, 1, generator=g)))
    return out


def _write_hdf5(path, episodes, *, next_obs: bool, last_timeout: bool = True, drop=()):
    h5py = pytest.importorskip("h5py")
    obs = torch.cat([o[:-1] for o, _ in episodes])
    cols = {
        "observations": obs.numpy(),
        "actions": torch.cat([a for _, a in episodes]).numpy(),
        "rewards": np.arange(len(obs), dtype=np.float32),
        "terminals": np.concatenate([np.r_[np.zeros(len(a) - 1), 1.0] if k % 2 == 0 else np.zeros(len(a))
                                     for k, (_, a) in enumerate(episodes)]).astype(bool),
        "timeouts": np.concatenate([np.zeros(len(a) - 1).tolist() + [float(k % 2 == 1 and last_timeout)]
                                    for k, (_, a) in enumerate(episodes)]).astype(bool),
    }
    if next_obs:
        cols["next_observations"] = torch.cat([o[1:] for o, _ in episodes]).numpy()
    with h5py.File(path, "w") as f:
        for k, v in cols.items():
            if k not in drop:
                f.create_dataset(k, data=v)
    return cols


def test_hdf5_without_next_observations_drops_each_episodes_last_row(tmp_path):
    eps = _episodes([5, 4, 6])
    cols = _write_hdf5(tmp_path / "d.hdf5", eps, next_obs=False)
    td, info = open_dataset(tmp_path / "d.hdf5")
    assert info.source == "hdf5" and info.dropped == 3 and td.batch_size[0] == 15 - 3
    assert td["episode"].tolist() == [0] * 4 + [1] * 3 + [2] * 5
    # every next observation is the following row of the same episode, never invented
    obs = torch.as_tensor(cols["observations"])
    starts = [0, 5, 9]
    kept = [i for s, n in zip(starts, (5, 4, 6)) for i in range(s, s + n - 1)]
    assert torch.equal(td["observation"], obs[kept])
    assert torch.equal(td["next", "observation"], obs[[i + 1 for i in kept]])
    assert td["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist() == [3, 6, 11]
    assert not td["next", "terminated"].any()  # the terminal rows had no next state: dropped
    assert td["observation"].dtype == torch.float32


def test_hdf5_with_next_observations_keeps_every_row(tmp_path):
    eps = _episodes([5, 4])
    _write_hdf5(tmp_path / "d.h5", eps, next_obs=True)
    td, info = open_dataset(str(tmp_path / "d.h5"))
    assert td.batch_size[0] == 9 and info.dropped == 0
    assert torch.equal(td["next", "observation"][:5], eps[0][0][1:])
    assert td["next", "terminated"].squeeze(-1).tolist() == [False] * 4 + [True] + [False] * 4
    assert td["next", "truncated"].squeeze(-1).tolist()[-1]  # the timeout


def test_hdf5_bad_input_is_named(tmp_path):
    _write_hdf5(tmp_path / "noact.hdf5", _episodes([3]), next_obs=False, drop=("actions",))
    with pytest.raises(TransitionError, match="no 'actions' dataset.*holds"):
        open_dataset(tmp_path / "noact.hdf5")
    with pytest.raises(FileNotFoundError, match="no HDF5 file at"):
        open_dataset(tmp_path / "missing.hdf5")
    eps = _episodes([4])
    eps[0][0][2, 1] = float("nan")
    _write_hdf5(tmp_path / "nan.hdf5", eps, next_obs=False)
    with pytest.raises(TransitionError, match="NaN/inf"):
        open_dataset(tmp_path / "nan.hdf5")


def _buffer(storage, episodes, *, flag_ends=True):
    rows = []
    for k, (obs, act) in enumerate(episodes):
        t = act.shape[0]
        done = torch.zeros(t, 1, dtype=torch.bool)
        done[-1] = flag_ends
        rows.append(TensorDict(observation=obs[:-1], action=act, next=TensorDict(
            observation=obs[1:], done=done, reward=torch.ones(t, 1), batch_size=[t]), batch_size=[t]))
    rb = TensorDictReplayBuffer(storage=storage, batch_size=4)
    rb.extend(torch.cat(rows))
    return rb, torch.cat(rows)


@pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage])
def test_a_dumped_buffer_reads_back_bit_for_bit(tmp_path, storage):
    rb, rows = _buffer(storage(100), _episodes([5, 3, 4]))
    rb.dumps(tmp_path / "rb")
    td, info = open_dataset(tmp_path / "rb")
    assert info.source == "buffer" and td.batch_size[0] == 12
    assert torch.equal(td["observation"], rows["observation"])
    assert torch.equal(td["next", "observation"], rows["next", "observation"])
    assert td["episode"].tolist() == [0] * 5 + [1] * 3 + [2] * 4


def test_a_wrapped_ring_buffer_is_read_oldest_first(tmp_path):
    _, rows = _buffer(LazyTensorStorage(100), _episodes([4, 4, 4]))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=4)
    rb.extend(rows)  # 12 rows into 8: the first 4 are overwritten, the cursor sits at 4
    rb.dumps(tmp_path / "rb")
    td = load_dumped_buffer(tmp_path / "rb")
    assert torch.equal(td["observation"], rows["observation"][4:])


def test_a_transition_crossing_an_episode_end_is_refused(tmp_path):
    eps = _episodes([4, 4])
    eps[1] = (torch.cat([eps[0][0][-1:], eps[1][0][1:]]), eps[1][1])  # episode 2 starts where episode 1 ended
    _, rows = _buffer(LazyTensorStorage(100), eps, flag_ends=False)
    rows.set("episode", torch.tensor([0] * 4 + [1] * 4))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(rows)
    rb.dumps(tmp_path / "rb")
    with pytest.raises(TransitionError, match="cross an episode end.*row 3"):
        open_dataset(tmp_path / "rb")


def test_not_a_dataset(tmp_path):
    (tmp_path / "x.csv").write_text("1,2\n")
    with pytest.raises(Exception, match="not a dataset this reads"):
        open_dataset(tmp_path / "x.csv")
    with pytest.raises(FileNotFoundError, match="not a dumped TorchRL replay buffer"):
        open_dataset(tmp_path)


def write_minari_dataset(root, dataset_id="local/pendulum/random-v0", episodes=3, steps=50):
    """A Minari dataset written by Minari itself (``create_dataset_from_buffers``; its ``DataCollector`` needs
    the ``create`` extra's jax, ~90 MB of wheels, which CI does not install) from a Gymnasium env."""
    minari = pytest.importorskip("minari")
    gym = pytest.importorskip("gymnasium")
    from minari.data_collector import EpisodeBuffer

    env = gym.make("Pendulum-v1", max_episode_steps=steps)
    buffers = []
    for ep in range(episodes):
        o, _ = env.reset(seed=ep)
        obs, acts, rews, terms, truncs = [o], [], [], [], []
        rng = np.random.default_rng(ep)
        while True:
            a = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            obs.append(o), acts.append(a), rews.append(r), terms.append(te), truncs.append(tr)
            if te or tr:
                break
        buffers.append(EpisodeBuffer(id=ep, observations=np.stack(obs), actions=np.stack(acts),
                                     rewards=np.array(rews), terminations=np.array(terms),
                                     truncations=np.array(truncs), infos={}))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari asks for an author, a description, a code link
        minari.create_dataset_from_buffers(dataset_id, buffers, env=env, algorithm_name="random")
    return episodes * steps


def test_a_local_minari_dataset_reads_without_the_hub(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rows = write_minari_dataset(tmp_path / "minari")
    td, info = open_dataset("minari:local/pendulum/random-v0", root=tmp_path / "torchrl", download=False)
    assert info.source == "minari" and info.env_id == "Pendulum-v1"
    assert td.batch_size[0] == rows and td["episode"].unique().numel() == 3
    assert td["next", "done"].sum() == 3


# ------------------------------------------------------------------------------ through the recipe
@pytest.fixture
def own_tasks(tmp_path, monkeypatch):
    """Dataset tasks register for the process: drop them after the test (the suite's doctests count TASKS); their
    demonstration caches go to the test's folder, not the user's."""
    from torchrl_ccil.suite import TASKS

    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    before = set(TASKS)
    yield
    for name in set(TASKS) - before:
        TASKS.pop(name)


def _pendulum_rows(episodes=4, steps=50):
    """Real Gymnasium Pendulum-v1 episodes under a PD controller, as TorchRL rows."""
    gym = pytest.importorskip("gymnasium")
    env = gym.make("Pendulum-v1", max_episode_steps=steps)
    parts = []
    for ep in range(episodes):
        o, _ = env.reset(seed=ep)
        obs, acts, rews = [o], [], []
        while True:
            a = np.clip([-10 * np.arctan2(o[1], o[0]) - o[2]], -2, 2).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            obs.append(o), acts.append(a), rews.append(r)
            if te or tr:
                break
        t = len(acts)
        obs = torch.as_tensor(np.stack(obs), dtype=torch.float32)
        done = torch.zeros(t, 1, dtype=torch.bool)
        done[-1] = True
        parts.append(TensorDict(observation=obs[:-1], action=torch.as_tensor(np.stack(acts)), next=TensorDict(
            observation=obs[1:], reward=torch.tensor(rews, dtype=torch.float32)[:, None], done=done,
            truncated=done.clone(), terminated=torch.zeros_like(done), batch_size=[t]), batch_size=[t]))
    return torch.cat(parts)


def _to_hdf5(rows, path, drop=()):
    h5py = pytest.importorskip("h5py")
    cols = {"observations": rows["observation"], "actions": rows["action"], "rewards": rows["next", "reward"][:, 0],
            "terminals": rows["next", "terminated"][:, 0], "timeouts": rows["next", "truncated"][:, 0],
            "next_observations": rows["next", "observation"]}
    with h5py.File(path, "w") as f:
        for k, v in cols.items():
            if k not in drop:
                f.create_dataset(k, data=v.numpy())
    return str(path)


def _to_buffer(rows, path):
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(rows.batch_size[0]))
    rb.extend(rows)
    rb.dumps(path)
    return str(path)


@pytest.mark.parametrize("kind", ["hdf5", "buffer", "minari"])
def test_your_own_data_through_the_recipe(kind, tmp_path, monkeypatch, own_tasks):
    """``--dataset`` end to end with the tiny preset: the same methods and cells as a task, the data's own
    returns as the reference (Minari: the env recovered from the dataset's metadata)."""
    from conftest import run_recipe

    argv = ["--env", "Pendulum-v1"]
    if kind == "hdf5":
        dataset = _to_hdf5(_pendulum_rows(), tmp_path / "demos.hdf5")
    elif kind == "buffer":
        dataset = _to_buffer(_pendulum_rows(), tmp_path / "rb")
    else:
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
        write_minari_dataset(tmp_path / "minari", "local/pendulum/pd-v0", episodes=4, steps=50)
        dataset, argv = "minari:local/pendulum/pd-v0", []
    cells = run_recipe(["--dataset", dataset, *argv, "--preset", "tiny", "--run-dir", str(tmp_path / "run"),
                        "--no-progress"])
    assert [c["method"] for c in cells] == ["bc", "noisebc", "ccil", "ccil-isotropic"]
    assert all(np.isfinite(c["eval"]["0.0"]["return_mean"]) for c in cells)
    assert cells[2]["label_counts"]["accepted"] > 0
    import json

    reference = json.loads((tmp_path / "run" / "expert.json").read_text())
    assert reference["label"] == "data" and reference["eval"]["0.0"]["episodes"] == 2  # the tiny preset's 2


def _crossing_buffer(path):
    rows = _pendulum_rows(episodes=2, steps=20)
    rows["next", "done"][19] = False  # episode 1 ends unflagged ...
    rows["next", "truncated"][19] = False
    rows["next", "observation"][19] = rows["observation"][20]  # ... into episode 2's first state
    rows.set("episode", torch.tensor([0] * 20 + [1] * 20))
    return _to_buffer(rows, path)


@pytest.mark.parametrize("case, message", [
    ("missing", "no HDF5 file at"),
    ("no-actions", "no 'actions' dataset"),
    ("unknown-env", "not a registered Gymnasium env"),
    ("crossing", "cross an episode end"),
])
def test_bad_data_is_refused_before_any_work(case, message, tmp_path, own_tasks):
    from conftest import run_recipe

    env = "NoSuchEnv-v0" if case == "unknown-env" else "Pendulum-v1"
    dataset = {"missing": lambda: str(tmp_path / "missing.hdf5"),
               "no-actions": lambda: _to_hdf5(_pendulum_rows(2, 10), tmp_path / "d.hdf5", drop=("actions",)),
               "unknown-env": lambda: _to_hdf5(_pendulum_rows(2, 10), tmp_path / "d.hdf5"),
               "crossing": lambda: _crossing_buffer(tmp_path / "rb")}[case]()
    with pytest.raises(SystemExit, match=f"^--dataset .*{message}"):
        run_recipe(["--dataset", dataset, "--env", env, "--preset", "tiny", "--run-dir", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()  # nothing ran


def test_success_where_the_env_reports_it(own_tasks, tmp_path):
    """An env that reports ``info["is_success"]``: the dataset task's evaluation reads it (any step of the
    episode), batched, with the disturbance."""
    gym = pytest.importorskip("gymnasium")
    from tensordict.nn import TensorDictModule

    from torchrl_ccil.suite import dataset_task, evaluate

    class Reach(gym.Env):
        observation_space = gym.spaces.Box(-5, 5, (2,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = float(self.np_random.uniform(-1, 0))
            return np.array([self.x, 1.0], np.float32), {}

        def step(self, action):
            self.x += 0.1 * float(np.clip(action[0], -1, 1))
            done = abs(self.x - 1.0) < 0.05
            return np.array([self.x, 1.0], np.float32), -abs(self.x - 1.0), done, False, {"is_success": done}

    if "TorchrlCcilReach-v0" not in gym.registry:
        gym.register("TorchrlCcilReach-v0", entry_point=lambda: Reach(), max_episode_steps=40)
    x = torch.linspace(-1, 0.9, 20)
    rows = TensorDict(observation=torch.stack([x, torch.ones(20)], -1), action=torch.ones(20, 1), next=TensorDict(
        observation=torch.stack([x + 0.1, torch.ones(20)], -1), reward=torch.zeros(20, 1),
        done=(torch.arange(20) == 19)[:, None], batch_size=[20]), batch_size=[20])
    spec = dataset_task(_to_buffer(rows, tmp_path / "rb"), "TorchrlCcilReach-v0")
    assert spec.success is not None and spec.max_steps == 40
    forward = TensorDictModule(lambda o: torch.ones(*o.shape[:-1], 1), in_keys=["observation"], out_keys=["action"])
    res = evaluate(forward, spec.name, episodes=4, seed=0, obs_noise=0.01, act_noise=0.01)
    assert res.success_rate == 1.0  # full throttle towards the goal reaches it from every start
    backward = TensorDictModule(lambda o: -torch.ones(*o.shape[:-1], 1), in_keys=["observation"], out_keys=["action"])
    assert evaluate(backward, spec.name, episodes=4, seed=0).success_rate == 0.0
