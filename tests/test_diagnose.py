"""``aug.diagnose(rb)`` and ``ccil-report`` (issue 38): the signals, their verdicts, the figure."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ccil import CCILAugment
from torchrl_ccil.labels import Diagnosis

NAMES = ["model skill", "labels accepted", "solver's share of the offset", "label geometry", "novelty",
         "constant observation dims", "actions beyond the data", "audit gap"]


def _buffer(next_state, n=4096, seed=0):
    g = torch.Generator().manual_seed(seed)
    s, a = torch.rand(n, 3, generator=g) * 2 - 1, torch.rand(n, 1, generator=g) * 2 - 1
    s[:, 2] = 0.5  # a sensor the data never moves
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=256)
    rb.extend(TensorDict(observation=s, action=a, next=TensorDict(observation=next_state(s, a, g), batch_size=[n]),
                         batch_size=[n]))
    return rb


def _linear(s, a, g):
    nxt = s + 0.1 * torch.cat([a, -a, torch.zeros_like(a)], -1)
    return nxt


def test_a_model_that_knows_the_dynamics_passes_and_says_so(tmp_path):
    rb = _buffer(_linear)
    aug = CCILAugment("backtrack", epsilon=1.0, hidden_sizes=(64, 64), epochs=30, progress=False).fit(rb)
    truth = lambda o, a: _linear(o, a, None)  # noqa: E731  (the true simulator)
    d = aug.diagnose(rb, ground_truth=truth)
    assert isinstance(d, Diagnosis) and [s.name for s in d.signals] == NAMES
    by = {s.name: s for s in d.signals}
    assert by["model skill"].verdict == "ok" and by["model skill"].value < 0.5
    assert by["constant observation dims"].verdict == "warn" and by["constant observation dims"].value == 1
    assert by["audit gap"].value is not None and by["audit gap"].verdict in ("ok", "warn")
    assert d.labels > 0 and d.source_rows == 4096
    assert "| signal | value | judged by | verdict | reading |" in str(d)
    json.dumps(d.to_dict())  # plain data
    d.plot(tmp_path / "report.png")
    assert (tmp_path / "report.png").stat().st_size > 10_000


def test_a_model_without_skill_is_judged_bad_and_no_simulator_means_no_audit():
    rb = _buffer(lambda s, a, g: s + 0.1 * torch.randn(s.shape, generator=g))  # next states unrelated to (s, a)
    with pytest.warns(Warning, match="nothing changes"):  # the fit says so too (ModelSkillWarning)
        aug = CCILAugment("backtrack", epsilon=1.0, hidden_sizes=(32, 32), epochs=5, progress=False).fit(rb)
    d = aug.diagnose(rb)
    by = {s.name: s for s in d.signals}
    assert by["model skill"].verdict == "bad" and "model skill" in d.summary
    assert by["audit gap"].verdict == "n/a" and by["audit gap"].value is None


def test_ccil_report_on_a_dataset_and_on_a_task(tmp_path, monkeypatch):
    """The console script end to end (tiny preset): a dumped buffer on a Gymnasium env, and the pendulum, whose
    labels it also executes in the true simulator."""
    from torchrl_ccil.suite import TASKS
    from torchrl_ccil.suite.ccil_report import main, report

    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    d = report(["--task", "pendulum", "--preset", "tiny", "--run-dir", str(tmp_path / "p"), "--no-progress",
                "--threads", "1"])
    assert {s.name: s for s in d.signals}["audit gap"].value is not None
    saved = json.loads((tmp_path / "p" / "report.json").read_text())
    assert saved["task"] == "pendulum" and [s["name"] for s in saved["signals"]] == NAMES
    assert (tmp_path / "p" / "report.png").exists()

    rb = _buffer(_linear, n=400)
    rb.dumps(tmp_path / "rb")  # (the demonstration cache is the test's: TORCHRL_CCIL_CACHE above)
    before = set(TASKS)
    try:
        assert main(["--dataset", str(tmp_path / "rb"), "--env", "Pendulum-v1", "--preset", "tiny", "--run-dir",
                     str(tmp_path / "d"), "--no-progress", "--threads", "1"]) == 0
    finally:
        for name in set(TASKS) - before:
            TASKS.pop(name)
    assert json.loads((tmp_path / "d" / "report.json").read_text())["dataset"] == str(tmp_path / "rb")


def test_a_large_storage_is_reported_on_its_first_rows_for_either_technique():
    """``max_source_rows`` bounds the work: disturbed-action labels of a row range with the default noise stream
    (which refuses ``rows=``) are solved on those rows as a buffer of their own."""
    rb = _buffer(_linear)
    aug = CCILAugment("disturbed_action", epsilon=1.0, delta=0.05, num_labels=2, chunk_size=256, hidden_sizes=(16,),
                      epochs=2, progress=False).fit(rb)
    d = aug.diagnose(rb, max_source_rows=1000)
    assert d.source_rows == 1024 and 0 < d.labels <= 2048
