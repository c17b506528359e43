"""Configurable keys (TorchRL style) and a fitted augmenter's state that round-trips."""

import io
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import BCLoss

from torchrl_ccil import CCIL_MASK_KEY, CCILAugment, LargeStepWarning, TransitionKeys
from torchrl_ccil.data import TransitionError

from conftest import jump_transitions, linear_transitions

LAYOUTS = {
    "state": ("state", "action", ("next", "state")),
    "nested": (("robot", "state"), ("robot", "command"), ("next", "robot", "state")),
}
OPTS = dict(hidden_sizes=(16,), epochs=2, progress=False, seed=3)


def _rekey(td, obs, act, nxt):
    out = TensorDict(batch_size=td.batch_size)
    out.set(obs, td["observation"])
    out.set(act, td["action"])
    out.set(nxt, td["next", "observation"])
    out.set(("next", "done"), torch.zeros(td.shape[0], 1, dtype=torch.bool))
    return out


def _buffer(td, storage=LazyTensorStorage):
    rb = TensorDictReplayBuffer(storage=storage(td.shape[0]), batch_size=64)
    rb.extend(td)
    return rb


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("technique", ["backtrack", "disturbed_action"])
def test_custom_keys_give_the_labels_of_the_default_layout(layout, technique):
    obs_k, act_k, nxt_k = LAYOUTS[layout]
    td, _, _ = linear_transitions(512)
    labelled = {}
    layouts = {"default": ("observation", "action", ("next", "observation")), layout: LAYOUTS[layout]}
    for name, (o, a, n) in layouts.items():
        rb = _buffer(_rekey(td, o, a, n))
        kw = dict(epsilon=1.0, num_labels=3, delta=0.1) if technique == "disturbed_action" else {}
        aug = CCILAugment(technique, observation_key=o, action_key=a, next_observation_key=n, **kw, **OPTS).fit(rb)
        assert aug.dynamics.in_keys == [o, a] and aug.dynamics.out_keys == [n]  # the fitted module: the data's keys
        lab = aug.generate(rb)
        out = aug.write_labels(rb, include_expert=True)
        labelled[name] = (lab.get(o), lab.get(a), lab.get(n), lab["ccil", "bound"], out.storage[:].get(o))
        rb.append_transform(aug)
        batch = rb.sample()
        assert batch.shape == (64, 2) and batch.get(o).shape == (64, 2, 3) and batch.get(CCIL_MASK_KEY).shape == (64, 2)
        # labels train as they are, with BCLoss keyed the same way
        actor = torch.nn.Linear(3, 1)
        from tensordict.nn import TensorDictModule

        loss = BCLoss(TensorDictModule(actor, in_keys=[o], out_keys=[a]))
        loss.loss_mask_key = CCIL_MASK_KEY
        loss.set_keys(action=a)
        assert torch.isfinite(loss(batch.reshape(-1))["loss_bc"])
    for x, y in zip(labelled["default"], labelled[layout]):
        assert torch.equal(x, y)  # bit-identical: the keys change where data lives, nothing else


def test_set_keys_and_key_errors_name_the_keys():
    td = _rekey(linear_transitions(256)[0], *LAYOUTS["state"])
    rb = _buffer(td)
    with pytest.raises(TransitionError, match="missing key.*observation"):
        CCILAugment(**OPTS).fit(rb)  # the default keys are not in this data
    aug = CCILAugment(**OPTS).set_keys(observation="state", next_observation=("next", "state"))
    assert aug.keys == TransitionKeys("state", "action", ("next", "state"))
    aug.fit(rb)
    assert aug.generate(rb).get("state").shape[1] == 3
    with pytest.raises(TypeError, match="unknown key name"):
        aug.set_keys(obs="state")
    with pytest.raises(Exception, match="must differ"):
        CCILAugment(observation_key="x", action_key="x")
    with pytest.raises(TypeError, match="a string or a tuple of strings"):
        CCILAugment(observation_key=3)


CASES = {
    "disturbed": (dict(technique="disturbed_action", epsilon=1.0, num_labels=3, delta=0.1),
                  lambda: linear_transitions(512)[0]),
    "backtrack-slack-cache": (dict(technique="backtrack", lipschitz="slack", cache_labels=True),
                              lambda: jump_transitions(600)),
    "spectral-newton": (dict(technique="backtrack", solver="newton", lipschitz="spectral", L=2.0),
                        lambda: linear_transitions(300)[0]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_state_dict_round_trips_into_an_unfitted_augmenter(case):
    kw, data = CASES[case]
    rb = _buffer(data())
    aug = CCILAugment(**kw, **OPTS).fit(rb)
    buf = io.BytesIO()
    torch.save(aug.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)  # plain tensors and numbers: no pickle opt-in
    fresh = CCILAugment(**kw, **OPTS)
    fresh.load_state_dict(state)  # no refit
    a, b = aug.generate(rb), fresh.generate(rb)
    assert (a == b).all() and a.shape == b.shape
    assert fresh.report.to_dict() == aug.report.to_dict()
    assert (fresh._cache is None) == (aug._cache is None)
    if kw.get("lipschitz") == "slack":
        assert type(fresh.report.regularizer).__name__ == "SlackWeights"
    # the sample-time stream continues where the original's was
    rb.append_transform(aug)
    rb2 = _buffer(data())
    rb2.append_transform(fresh)
    torch.manual_seed(0)
    x = rb.sample()
    torch.manual_seed(0)
    y = rb2.sample()
    assert (x == y).all()


@pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage])
def test_replay_buffer_dumps_and_loads_with_the_transform_attached(tmp_path, storage):
    rb = _buffer(linear_transitions(400)[0], storage)
    kw = dict(technique="disturbed_action", epsilon=1.0, num_labels=2, delta=0.1, label_ratio=2)
    rb.append_transform(CCILAugment(**kw, **OPTS).fit(rb))
    rb.dumps(tmp_path / "rb")
    rb2 = TensorDictReplayBuffer(storage=storage(400), batch_size=64)
    rb2.append_transform(CCILAugment(**kw, **OPTS))
    rb2.loads(tmp_path / "rb")
    torch.manual_seed(1)
    x = rb.sample()
    torch.manual_seed(1)
    y = rb2.sample()
    assert x.shape == (64, 3) and (x == y).all()


def test_loading_a_state_that_is_not_ccil_is_a_clear_error():
    aug = CCILAugment(**OPTS)
    with pytest.raises(Exception, match="not a CCILAugment state"):
        aug.load_state_dict({"_extra_state": {"version": 99}})


def _with_resets(n=1024, resets=8):
    """Linear transitions whose every 16th row is a 'reset': a flagged row with a jump no smooth model fits."""
    td = linear_transitions(n)[0]
    init = torch.zeros(n, 1, dtype=torch.bool)
    init[:: n // resets] = True
    td.set("is_init", init)
    td["next", "observation"][init.squeeze(-1)] += 1000.0
    td.set(("next", "done"), torch.zeros(n, 1, dtype=torch.bool))
    return td, init.squeeze(-1)


@pytest.mark.parametrize("technique", ["backtrack", "backtrack-cached", "disturbed_action"])
def test_exclude_key_leaves_flagged_rows_out_of_the_model_and_the_labels_only(technique):
    td, init = _with_resets()
    rb = _buffer(td)
    kw = {"backtrack": {}, "backtrack-cached": dict(cache_labels=True),
          "disturbed_action": dict(technique="disturbed_action", epsilon=1.0, num_labels=2, delta=0.1)}[technique]
    with pytest.warns(LargeStepWarning, match=r"8 of 1024 transitions step more than 100× .* storage rows "
                                              r"\[0, 128, 256, 384, 512\]"):
        plain = CCILAugment(**kw, **OPTS).fit(rb)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LargeStepWarning)  # flagged: nothing left to warn about
        aug = CCILAugment(**kw, **OPTS, exclude_key="is_init").fit(rb)
    assert plain.report.n_train + plain.report.n_val == 1024
    assert aug.report.n_train + aug.report.n_val == 1024 - int(init.sum())  # the dynamics never saw them
    assert aug.report.val_error["p100"] < 10 < plain.report.train_error["p100"]
    out = aug.write_labels(rb, include_expert=True, progress=False).storage
    written = out[: len(out)]
    expert = written[~written["is_corrective"]]
    for key in ("observation", "action", ("next", "observation")):
        assert torch.equal(expert[key], td[key])  # every expert row stays, flagged or not, bit-identical
    labels = written[written["is_corrective"]]
    assert not init[labels["ccil", "source_index"]].any()  # no label from a flagged row
    assert aug.counts.unusable == int(init.sum()) * aug.labels_per_row
    twin = CCILAugment(**aug.options())
    assert twin.keys.exclude == "is_init"
    rb.append_transform(aug)  # the transform path leaves them out too
    aug.reset_sample_counts()
    batch = rb.sample()  # [64, 1 + labels]: column 0 the sampled rows
    flagged = int(batch["is_init"][:, 0].sum())
    assert aug.sample_counts.unusable == flagged * aug.label_ratio
    assert not batch["ccil", "valid"][batch["is_init"][:, 0].squeeze(-1), 1:].any()  # their slots masked out
    assert plain.counts.unusable == 0


def test_exclude_key_errors_name_the_problem():
    td, _ = _with_resets()
    with pytest.raises(TransitionError, match="exclude key is_init is not in the data"):
        CCILAugment(**OPTS, exclude_key="is_init").fit(_buffer(td.exclude("is_init")))
    bad = td.clone()
    bad.set("is_init", bad["is_init"].float())
    with pytest.raises(TransitionError, match="must be bool"):
        CCILAugment(**OPTS, exclude_key="is_init").fit(_buffer(bad))
    assert CCILAugment(**OPTS).set_keys(exclude="is_init").keys.exclude == "is_init"
    assert "exclude_key" not in CCILAugment(**OPTS).options()  # unset: the options stay as they were


def test_options_are_held_once_in_the_configs_and_the_flat_form_builds_them():
    """The flat keywords fill LabelConfig / AugmentConfig / DynamicsConfig; passing the configs gives the same
    labels; the options read as attributes are views of the configs, so they cannot drift apart (issue 37)."""
    from torchrl_ccil import AugmentConfig, DynamicsConfig, LabelConfig

    td, _, _ = linear_transitions(n=512)
    flat = CCILAugment("disturbed_action", epsilon=1.0, num_labels=3, delta=0.05, label_ratio=2, seeding="chunk",
                       hidden_sizes=(16,), epochs=2, seed=3, progress=False)
    assert flat.label_config.num_labels == 3 and flat.augment_config.label_ratio == 2
    assert flat.dynamics_config.hidden_sizes == (16,) and flat.seed == flat.dynamics_config.seed == 3
    configs = CCILAugment(label_config=LabelConfig("disturbed_action", epsilon=1.0, num_labels=3, delta=0.05),
                          augment_config=AugmentConfig(label_ratio=2, seeding="chunk"),
                          dynamics_config=DynamicsConfig(hidden_sizes=(16,), epochs=2, seed=3, progress=False))
    labels = []
    for aug in (flat, configs):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(512), batch_size=32)
        rb.extend(td)
        labels.append(aug.fit(rb).generate(rb))
    assert torch.equal(labels[0]["observation"], labels[1]["observation"])
    with pytest.raises(AttributeError):
        flat.label_ratio = 5  # a view: set it in the config
    with pytest.raises(TypeError, match="unknown option"):
        CCILAugment(label_ratioo=2)


def test_the_next_observation_key_follows_the_observation_key():
    """TorchRL's convention: the next step's value of ``key`` is ``("next", key)``, nested keys included."""
    assert CCILAugment(observation_key="state", progress=False).keys.next_observation == ("next", "state")
    nested = CCILAugment(observation_key=("robot", "state"), progress=False).keys
    assert nested.next_observation == ("next", "robot", "state")
    assert CCILAugment(progress=False).keys.next_observation == ("next", "observation")
