"""label_novelty: where labels land among their demonstrations, and whether they answer differently there."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_ccil.data import TransitionError
from torchrl_ccil.labels import label_novelty


def _circle(episodes=4, steps=100):
    """Each episode goes once round the same circle with a = the angle: revisits one lap apart."""
    t = torch.linspace(0, 2 * torch.pi, steps + 1)[:-1].repeat(episodes)
    s = torch.stack([t.cos(), t.sin()], -1) + 1e-3 * torch.randn(episodes * steps, 2, generator=torch.Generator()
                                                                  .manual_seed(0))
    ep = torch.arange(episodes).repeat_interleave(steps)
    return TensorDict(observation=s, action=t[:, None].sin(), episode=ep, batch_size=[episodes * steps])


def test_labels_on_the_data_with_its_answer_add_nothing_and_far_or_contrary_ones_do():
    expert = _circle()
    copy = expert.select("observation", "action").clone()
    same = label_novelty(copy, expert)
    assert same.nn_distance == pytest.approx(0.0, abs=1e-6) and same.beyond_revisit_p90 == 0.0
    assert same.action_gap == pytest.approx(0.0, abs=1e-6)
    assert same.revisit_distance < 0.05  # the other laps pass within the noise
    far = TensorDict(observation=3 * expert["observation"], action=expert["action"], batch_size=expert.batch_size)
    assert label_novelty(far, expert).beyond_revisit_p90 == 1.0
    contrary = TensorDict(observation=expert["observation"], action=-expert["action"], batch_size=expert.batch_size)
    assert label_novelty(contrary, expert).action_gap > 10 * same.revisit_action_gap + 0.5


def test_without_episodes_consecutive_steps_count_as_revisits_and_bad_input_is_named():
    expert = _circle(episodes=1, steps=400)
    with_ep = label_novelty(expert, expert)
    without = label_novelty(expert, expert.exclude("episode"))
    assert with_ep.revisit_distance > without.revisit_distance  # two steps away against one
    two = label_novelty(expert[:2], expert[:2])  # nothing outside each row's own steps: no revisit to compare
    assert two.revisit_distance != two.revisit_distance and two.nn_distance == 0.0  # nan
    with pytest.raises(TransitionError, match="labels lacks"):
        label_novelty(TensorDict(observation=torch.zeros(3, 2), batch_size=[3]), expert)


def test_constant_dims_are_left_out_of_the_distances_and_labels_moving_them_are_counted():
    expert = _circle()
    flat = torch.cat([expert["observation"], torch.full((expert.shape[0], 1), 0.5)], -1)  # a dim that never moves
    expert = TensorDict(observation=flat, action=expert["action"], episode=expert["episode"],
                        batch_size=expert.batch_size)
    labels = expert.select("observation", "action").clone()
    labels["observation"][:100, -1] += 1e-6  # a quarter of the labels nudge it
    out = label_novelty(labels, expert)
    assert out.constant_dims == 1 and out.moves_constant_dims == pytest.approx(0.25)
    assert out.nn_distance == pytest.approx(0.0, abs=1e-6)  # not 1e-6 / (std 0): the dim has no scale
