"""Data builders, loaders and validation."""

import pickle

import numpy as np
import pytest
import torch

from torchrl_ccil.data import (
    TransitionError,
    load_pickle_trajectories,
    make_replay_buffer,
    trajectories_to_tensordict,
    transitions_from_flat,
    usable_rows,
    validate_transitions,
)

from conftest import REFERENCE_DATA, linear_transitions


def trajs(lengths=(6, 4), obs_extra=1, d=3):
    rng = np.random.default_rng(0)
    return [
        {"observations": rng.normal(size=(T + obs_extra, d)).astype(np.float32), "actions": rng.normal(size=(T, 1))}
        for T in lengths
    ]


def test_trajectories_never_cross_episodes():
    eps = trajs()
    td = trajectories_to_tensordict(eps)
    assert td.batch_size == (10,)
    for i, ep in enumerate(eps):
        rows = td[td["episode"] == i]
        torch.testing.assert_close(rows["observation"], torch.as_tensor(ep["observations"][:-1]))
        torch.testing.assert_close(rows["next", "observation"], torch.as_tensor(ep["observations"][1:]))
        assert rows["next", "done"].squeeze(-1).tolist() == [False] * (rows.shape[0] - 1) + [True]
        assert rows["next", "truncated"][-1].item() and not rows["next", "terminated"][-1].item()
    assert td["action"].dtype == torch.float32  # float64 input cast


def test_paper_layout_drops_last_action_and_marks_terminals():
    eps = trajs(obs_extra=0)
    eps[0]["terminals"] = True
    td = trajectories_to_tensordict(eps)
    assert td.batch_size == (5 + 3,)
    first = td[td["episode"] == 0]
    assert first["next", "terminated"][-1].item()
    with pytest.raises(TransitionError, match="observations for"):
        trajectories_to_tensordict([{"observations": np.zeros((9, 2)), "actions": np.zeros((5, 1))}])
    with pytest.raises(TransitionError, match="missing 'actions'"):
        trajectories_to_tensordict([{"observations": np.zeros((3, 2))}])
    with pytest.raises(TransitionError, match="no trajectories"):
        trajectories_to_tensordict([])


def test_flat_arrays_pair_only_within_an_episode():
    obs = np.arange(14.0).reshape(7, 2)
    ep = np.array([0, 0, 0, 1, 1, 2, 2])
    td = transitions_from_flat(obs, np.zeros((7, 1)), ep)
    assert td.batch_size == (4,)
    assert (td["next", "observation"][:, 0] == td["observation"][:, 0] + 2).all()
    assert td["next", "done"].squeeze(-1).tolist() == [False, True, True, True]
    assert td["step_count"].squeeze(-1).tolist() == [0, 1, 0, 0]
    validate_transitions(td)


def test_pickle_loader_needs_explicit_opt_in(tmp_path):
    path = tmp_path / "demo.pkl"
    with path.open("wb") as fh:
        pickle.dump(trajs(obs_extra=0), fh)
    with pytest.raises(PermissionError, match="allow_pickle=True"):
        load_pickle_trajectories(path)
    td = load_pickle_trajectories(path, allow_pickle=True)
    assert td.batch_size == (8,)


@pytest.mark.skipif(not (REFERENCE_DATA / "hopper-expert-v2_25.pkl").exists(),
                    reason="../shared/data/ccil-reference not present")
def test_paper_hopper_subset_loads():
    td = load_pickle_trajectories(REFERENCE_DATA / "hopper-expert-v2_25.pkl", allow_pickle=True)
    assert td["observation"].shape[-1] == 11 and td["action"].shape[-1] == 3
    assert td["episode"].unique().numel() == 25
    validate_transitions(td)


def test_validation_names_the_problem():
    td, _, _ = linear_transitions(n=8, d=3)
    with pytest.raises(TransitionError, match=r"missing key\(s\) action"):
        validate_transitions(td.exclude("action"))
    bad = td.clone()
    bad["next", "observation"] = torch.zeros(8, 2)
    with pytest.raises(TransitionError, match="has shape"):
        validate_transitions(bad)
    bad = td.clone()
    bad["action"][5] = float("inf")
    with pytest.raises(TransitionError, match="NaN/inf in 1 row.*row 5"):
        validate_transitions(bad)
    bad = td.clone()
    bad["action"] = torch.zeros(8, 1, dtype=torch.int64)
    with pytest.raises(TransitionError, match="floating-point"):
        validate_transitions(bad)
    with pytest.raises(TransitionError, match="one batch dimension"):
        validate_transitions(td.reshape(2, 4))
    with pytest.raises(TransitionError, match="dynamics model expects 4"):
        validate_transitions(td.clone(), obs_dim=4)
    double = td.clone().apply(lambda x: x.double())
    with pytest.warns(UserWarning, match="casting"):
        out = validate_transitions(double)
    assert out["observation"].dtype == torch.float32


def test_episode_crossing_is_detected():
    td = trajectories_to_tensordict(trajs())
    validate_transitions(td)
    crossing = td.clone()
    crossing["next", "step_count"][5] = 0  # next state is a reset state
    with pytest.raises(TransitionError, match="cross an episode end"):
        validate_transitions(crossing)


def test_usable_rows_excludes_d4rl_zeroed_done_rows():
    td, _, _ = linear_transitions(n=6, d=2)
    td["next", "done"] = torch.tensor([[0], [1], [0], [1], [0], [0]], dtype=torch.bool)
    td["next", "observation"][1] = 0.0  # zeroed at done: no next state
    assert usable_rows(td).tolist() == [True, False, True, True, True, True]


@pytest.mark.parametrize("storage", ["tensor", "memmap"])
def test_make_replay_buffer(storage, tmp_path):
    td, _, _ = linear_transitions(n=20, d=2)
    rb = make_replay_buffer(td, storage=storage, scratch_dir=tmp_path / "s", batch_size=5)
    assert len(rb) == 20 and rb.sample().batch_size == (5,)
    with pytest.raises(ValueError, match="storage must be"):
        make_replay_buffer(td, storage="disk")
    with pytest.raises(ValueError, match="max_size=10 is smaller than the 20 transitions"):  # would keep the last 10
        make_replay_buffer(td, storage=storage, scratch_dir=tmp_path / "t", max_size=10)
    assert len(make_replay_buffer(td, storage=storage, scratch_dir=tmp_path / "u", max_size=30)) == 20


from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(min_value=1, max_value=6), min_size=1, max_size=6))
def test_flat_and_list_builders_agree_and_never_cross(lengths):
    rng = np.random.default_rng(len(lengths))
    eps = [{"observations": rng.normal(size=(T + 1, 2)), "actions": rng.normal(size=(T, 1))} for T in lengths]
    td = trajectories_to_tensordict(eps)
    assert td.batch_size[0] == sum(lengths)
    # every next observation is the following row of the same episode, never another episode's
    for i, ep in enumerate(eps):
        rows = td[td["episode"] == i]
        assert torch.equal(rows["next", "observation"], torch.as_tensor(ep["observations"][1:], dtype=torch.float32))
    obs = np.concatenate([e["observations"] for e in eps])
    act = np.concatenate([np.vstack([e["actions"], np.zeros((1, 1))]) for e in eps])
    ids = np.concatenate([np.full(T + 1, i) for i, T in enumerate(lengths)])
    flat = transitions_from_flat(obs, act, ids)
    assert torch.equal(flat["observation"], td["observation"])
    assert torch.equal(flat["next", "observation"], td["next", "observation"])
    assert torch.equal(flat["next", "done"], td["next", "done"])
    validate_transitions(flat)
