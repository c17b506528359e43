"""The package's shape: a core that knows no task, and a suite that adds tasks by records."""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest


def test_importing_the_core_pulls_in_no_suite_collector_or_simulator():
    """``import torchrl_ccil`` loads neither the suite nor collectors, gymnasium, mujoco or metaworld.

    TorchRL's own ``torchrl.envs`` imports mujoco when it is installed, so the check is on
    what ``torchrl_ccil`` adds on top of the TorchRL modules it builds on.
    """
    code = (
        "import sys; import tensordict, torchrl.data, torchrl.envs, torchrl.modules, torchrl.objectives\n"
        "before = set(sys.modules)\n"
        "import torchrl_ccil\n"
        "new = sorted(set(sys.modules) - before)\n"
        "bad = [m for m in new if m.split('.')[0] in ('gymnasium', 'mujoco', 'metaworld', 'dm_control') or "
        "m.startswith(('torchrl.collectors', 'torchrl_ccil.suite'))]\n"
        "print(bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_the_suite_holds_its_simulators_and_experts_and_the_old_shims_are_gone():
    """0.2 moved ``torchrl_ccil.envs``/``experts`` under the suite, with no compatibility shims (CHANGELOG)."""
    import importlib

    from torchrl_ccil import suite
    from torchrl_ccil.suite.envs.pendulum import transition  # noqa: F401  (the simulators' home, a contract)
    from torchrl_ccil.suite.evaluation import evaluate
    from torchrl_ccil.suite.experts import make_expert

    assert make_expert is suite.make_expert and evaluate is suite.evaluate
    assert len(suite.TASKS) == 22  # the paper's 18 and four DeepMind Control tasks
    for gone in ("torchrl_ccil.envs", "torchrl_ccil.experts", "torchrl_ccil.evaluation"):
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(gone)
    import torchrl_ccil.data

    assert not hasattr(torchrl_ccil.data, "load_demos")


def test_every_record_is_complete():
    from torchrl_ccil.suite import TASKS

    for name, spec in TASKS.items():
        assert spec.name == name and spec.max_steps > 0 and spec.num_trajectories > 0
        assert callable(spec.make_base) and callable(spec.make_expert)
        assert spec.eval_noise[0] == 0.0 and len(spec.eval_noise) >= 2, name
        assert (spec.ground_truth is None) == bool(spec.no_ground_truth_reason), name  # a step, or why not
        assert spec.demo_collection in ("batched", "sequential")


def test_a_task_is_one_record(tmp_path):
    """A registered variant works through make_env, make_expert, load_demos and evaluate unchanged."""
    from torchrl_ccil.suite import TASKS, evaluate, load_demos, make_env, make_expert, register_task, task_spec

    spec = replace(task_spec("pendulum"), name="pendulum-short", max_steps=120, num_trajectories=3)
    register_task(spec)
    try:
        with pytest.raises(Exception, match="already registered"):
            register_task(spec)
        env = make_env("pendulum-short", batch_size=[2], seed=0)
        assert env.rollout(500, policy=make_expert("pendulum-short")).shape == (2, 120)  # the record's length
        rb = load_demos("pendulum-short", cache_dir=tmp_path)
        assert len(rb) == 3 * 120
        res = evaluate(make_expert("pendulum-short"), "pendulum-short", episodes=2, seed=0)
        assert res.returns.shape == (2,)
    finally:
        TASKS.pop("pendulum-short")
    with pytest.raises(Exception, match="unknown task 'pendulum-short'; known tasks"):
        task_spec("pendulum-short")


def test_torchrl_load_dataset_reaches_the_suite_and_external_sources(tmp_path, monkeypatch):
    """``load_dataset("ccil:<task>")`` gives the suite's demos; d4rl:/minari: go through TorchRL's registry."""
    import torch
    from tensordict import TensorDict
    from torchrl.data.datasets import load_dataset
    from torchrl.data.datasets import utils as dataset_utils

    import torchrl_ccil.suite  # noqa: F401  (registers the prefix)
    from torchrl_ccil.data import load_external_dataset

    rb = load_dataset("ccil:pendulum", num_trajectories=2, cache_dir=tmp_path)
    assert len(rb) == 1000 and rb.storage[:]["episode"].unique().numel() == 2

    calls = {}

    class FakeD4RL:  # what TorchRL's D4RLExperienceReplay stores: next obs zeroed on the done row
        def __init__(self, dataset_id, **kwargs):
            calls.update(dataset_id=dataset_id, **kwargs)
            T = 4
            obs = torch.arange(T * 2.0).reshape(T, 2).double()
            nxt = torch.cat([obs[1:], torch.zeros(1, 2, dtype=torch.float64)])
            done = torch.tensor([[False]] * 3 + [[True]])
            self.storage = TensorDict(observation=obs, action=torch.zeros(T, 1), next=TensorDict(
                observation=nxt, reward=torch.zeros(T, 1), done=done, terminated=done,
                truncated=torch.zeros(T, 1, dtype=torch.bool), batch_size=[T]), batch_size=[T])

    monkeypatch.setitem(dataset_utils._DATASET_REGISTRY, "d4rl", FakeD4RL)
    td = load_external_dataset("d4rl:hopper-expert-v2", root=tmp_path, download=False)
    assert calls["dataset_id"] == "hopper-expert-v2" and calls["download"] is False and calls["direct_download"]
    assert td.batch_size == (3,) and td["observation"].dtype == torch.float32  # the zeroed done row dropped


def test_every_warning_links_a_section_of_the_diagnostics_page():
    """Warnings are one sentence with a link to docs/diagnostics.md#<name>, where the explanation lives."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sections = set(re.findall(r"^## (\S+)$", (root / "docs" / "diagnostics.md").read_text(), flags=re.M))
    source = "\n".join(p.read_text() for p in (root / "torchrl_ccil").rglob("*.py"))
    links = set(re.findall(r"diagnostics\.md#([\w-]+)", source)) | set(re.findall(r"\{DOCS\}#([\w-]+)", source))
    assert links and links <= sections, links - sections
    assert len(re.findall(r"warnings\.warn\(", source)) <= len(re.findall(r"diagnostics\.md#|\{DOCS\}#", source))


def test_no_script_edits_the_import_path_and_results_hold_only_data():
    """Scripts import the installed package (recipes/table, recipes/analysis over torchrl_ccil.suite.experiment):
    no ``sys.path`` edit anywhere, no code under results/ (issue 37)."""
    root = Path(__file__).resolve().parents[1]
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if ".git" not in p.parts and "runs" not in p.parts and p != Path(__file__).resolve()
                 and ("sys.path.insert" in (text := p.read_text()) or "sys.path.append" in text
                      or "syspath_prepend" in text)]
    assert offenders == []
    code = [str(p.relative_to(root)) for p in (root / "results").rglob("*")
            if p.suffix in (".py", ".sh", ".ipynb")]
    assert code == []


def test_the_house_stays_readable():
    """Issue 37's budgets: the augmenter, the main recipe and the README stay small enough to read at once (the
    rest lives in modules of one responsibility each)."""
    root = Path(__file__).resolve().parents[1]
    lines = {name: len((root / name).read_text().splitlines())
             for name in ("torchrl_ccil/augment.py", "recipes/bc_ccil.py", "README.md")}
    assert lines["torchrl_ccil/augment.py"] <= 400 and lines["recipes/bc_ccil.py"] <= 300, lines
    assert lines["README.md"] <= 200, lines


def test_the_names_checks_outside_the_tests_use_stay_where_they_are():
    """Issue 37's list of names used by checks outside this repository's tests."""
    import importlib

    names = {
        "torchrl_ccil": ["CCILAugment", "CCIL_MASK_KEY", "DynamicsConfig", "fit_dynamics", "measure_dynamics",
                         "select_dynamics"],
        "torchrl_ccil.dynamics": ["DynamicsModel", "ResidualMLP", "DynamicsConfig", "fit_dynamics", "select_dynamics"],
        "torchrl_ccil.data": ["load_pickle_trajectories", "make_replay_buffer"],
        "torchrl_ccil.suite": ["make_env", "make_expert", "load_demos", "evaluate", "TASKS"],
        "torchrl_ccil.suite.envs.pendulum": ["transition"],
        "torchrl_ccil.distributed": ["write_labels_distributed"],
    }
    missing = [f"{m}.{n}" for m, ns in names.items() for n in ns if not hasattr(importlib.import_module(m), n)]
    assert missing == []
    from torchrl_ccil import CCILAugment

    aug = CCILAugment(progress=False)
    for name in ("fit", "generate", "write_labels", "forward", "set_keys", "row_ranges", "dynamics", "counts",
                 "report"):
        assert hasattr(aug, name), name


def test_the_design_page_names_every_module():
    """docs/design.md's map of where each responsibility lives names every module of the package (and every
    script folder of recipes/), so a newcomer's map does not silently fall behind the tree."""
    import re

    root = Path(__file__).resolve().parents[1]
    text = (root / "docs" / "design.md").read_text()
    block = text[text.index("```\ntorchrl_ccil/\n"):]
    block = block[:block.index("```", 4)]
    words = set(re.findall(r"[A-Za-z_]+", block))
    pkg = root / "torchrl_ccil"
    # the suite's simulators and experts are named by their folders (one file per task family)
    modules = [p for p in pkg.rglob("*.py") if p.name != "__init__.py"
               and not {"envs", "experts"} & set(p.relative_to(pkg).parts[:-1])]
    missing = sorted(str(p.relative_to(pkg)) for p in modules if p.stem not in words)
    missing += sorted(f"recipes/{d.name}/" for d in (root / "recipes").iterdir()
                      if d.is_dir() and d.name != "__pycache__" and d.name not in words)
    assert missing == [], f"docs/design.md does not name {missing}"
