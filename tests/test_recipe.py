"""Smoke test of recipes/bc_ccil.py with tiny settings."""

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

from torchrl_ccil import CCIL_MASK_KEY
from torchrl_ccil.suite import experiment

from conftest import load_recipe, run_recipe

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


METHODS = ["bc", "noisebc", "noisebc-matched", "ccil", "ccil-states", "ccil-unreg", "ccil-online", "ccil-filtered"]


def _tiny(tmp_path, task, *extra):
    return ["--task", task, "--preset", "tiny", "--methods", *METHODS, "--run-dir", str(tmp_path / "run"),
            "--cells-dir", str(tmp_path / "out" / "cells"), "--no-progress", *extra]


def test_bc_ccil_recipe_smoke_pendulum(tmp_path, monkeypatch):
    """Every method end to end on the pendulum (tiny preset), width selection, audit, resume."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    args = _tiny(tmp_path, "pendulum", "--bc.hidden-candidates", "16x16", "32x32", "--eval.noise", "0", "0.01")
    cells = run_recipe(args)
    assert [c["method"] for c in cells] == METHODS
    out = tmp_path / "out"
    for c in cells:
        assert set(c["eval"]) == {"0.0", "0.01"}
        assert len(c["eval"]["0.0"]["returns"]) == c["eval"]["0.0"]["episodes"] == 2
        assert c["bc"]["hidden"] in ([16, 16], [32, 32]) and c["bc"]["selection"]["seeds"] == [1]
        assert c["code"]["torch"] == torch.__version__ and "commit" in c["code"]  # which code measured it
    by = {c["method"]: c for c in cells}
    audit = by["ccil"]["audit"]
    assert audit["available"] and audit["labels"] > 0 and 0 <= audit["within_bound"] <= 1
    assert by["ccil"]["geometry"]["residual_mean"] >= 0  # where the labels lie, beside the audit (what the table reads)
    assert by["noisebc-matched"]["bc"]["matched_distance"] > 0
    # ccil-states trains on the same rows as ccil, only the actions differ
    assert by["ccil-states"]["bc"]["train_rows"] == by["ccil"]["bc"]["train_rows"]
    assert (out / "expert.json").exists() and (out / "config.json").exists()
    reference = json.loads((out / "expert.json").read_text())  # the reference score says what measured it
    assert reference["demos"] == cells[0]["demos"] and reference["code"]["machine"] == cells[0]["code"]["machine"]
    assert (out / "labels_reg.png").exists() and (out / "labels_unreg.png").exists()  # Fig. 3b-style scatter
    assert len(list((out / "select").glob("*.json"))) == 2 * len(METHODS)
    assert list((tmp_path / "run" / "logs" / "ccil_s40" / "scalars").rglob("*.csv"))
    # resume: finished cells are read back, not recomputed
    before = {p.name: p.stat().st_mtime for p in (out / "cells").iterdir()}
    run_recipe(args + ["--resume"])
    assert {p.name: p.stat().st_mtime for p in (out / "cells").iterdir()} == before


@pytest.mark.parametrize("task", ["halfcheetah", "drawer-close"])
def test_bc_ccil_recipe_smoke_mujoco_and_metaworld(tmp_path, monkeypatch, task):
    pytest.importorskip("mujoco")
    if task == "drawer-close":
        pytest.importorskip("metaworld")
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    methods = ["bc", "ccil", "ccil-states"] + (["ccil-isotropic"] if task == "drawer-close" else [])
    cells = run_recipe(_tiny(tmp_path, task, "--methods", *methods))
    by = {c["method"]: c for c in cells}
    assert set(by) == set(methods)
    if task == "drawer-close":  # backtrack: the states-only control is ccil itself, reused and said so
        assert by["ccil-states"]["identical_to"] == "ccil" and by["ccil-states"]["eval"] == by["ccil"]["eval"]
        assert by["ccil-states"]["seconds"] == 0.0 < by["ccil"]["seconds"]  # a copy: it cost nothing
        # ... so the direction control trains on its own rows: as many, as far, elsewhere, and has no audit
        iso = by["ccil-isotropic"]
        assert "identical_to" not in iso and "audit" not in iso
        assert iso["bc"]["train_rows"] == by["ccil"]["bc"]["train_rows"]
        assert iso["isotropic"]["rows"] == by["ccil"]["label_counts"]["accepted"] > 0
        assert iso["isotropic"]["mean_length_std"] == pytest.approx(iso["isotropic"]["label_mean_length_std"],
                                                                    rel=1e-4)
        assert abs(iso["isotropic"]["cosine_with_label_median"]) < 0.2
    else:  # disturbed action: a control of its own
        assert "identical_to" not in by["ccil-states"]
    audit = by["ccil"]["audit"]
    if task == "halfcheetah":  # the simulator's state is set from the observation: a real audit
        assert audit["available"] and audit["labels"] > 0 and audit["floor_p50"] < 1e-3
    else:
        assert not audit["available"] and "joint" in audit["reason"]
        assert by["bc"]["eval"]["0.0"]["success_rate"] is not None


def test_bc_ccil_recipe_rejects_bad_options(tmp_path, capsys, monkeypatch):
    """Parsed as the command line is (one process: each recipe start costs ~10 s of imports here)."""

    def run(*a):
        with pytest.raises(SystemExit) as e:
            experiment.parse_config(list(a))
        code = e.value.code  # a message (Python prints it to stderr and exits 1) or a status
        return (1, code) if isinstance(code, str) else (code, capsys.readouterr().err)

    code, err = run("--task", "nosuch")
    assert code != 0 and "hopper" in err and "f1tenth" in err
    assert run("--resume", "ture")[0] != 0  # a bad bool is an error, not False
    code, err = run("--methods", "bc", "nope")
    assert code != 0 and "noisebc-matched" in err
    code, err = run("--eval.max-steps", "-5")
    assert code != 0 and "--eval.max-steps" in err
    assert run("--help")[0] == 0


def _documented_commands():
    """Every ``python recipes/<name>.py ...`` line of the recipes' docstrings, the README and the docs pages."""
    import re
    import shlex

    root = RECIPES.parent
    sources = [*sorted(RECIPES.glob("*.py")), root / "README.md", *sorted((root / "docs").glob("*.md"))]
    found = []
    for src in sources:
        for line in src.read_text().splitlines():
            m = re.search(r"python (recipes/\w+\.py)([^`#&\"{<]*)", line)
            if m and line[m.end():m.end() + 1] not in ("{", "<"):  # templates such as --task {task} are not commands
                args = shlex.split(m.group(2))
                found.append(pytest.param(m.group(1), args, id=f"{src.name}:{m.group(1)} {' '.join(args)}"))
    return found


@pytest.mark.parametrize("recipe,args", _documented_commands())
def test_every_documented_recipe_command_parses(recipe, args, monkeypatch):
    """The commands in the recipes' docstrings and the README are valid as written (parsed, not run)."""
    import subprocess
    import sys

    path = RECIPES.parent / recipe
    if path.stem == "augment_example":  # a top-to-bottom script: its parser runs at import
        out = subprocess.run([sys.executable, str(path), *args, "--help"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return
    if "--dataset" in args:  # a user's file or dataset id, not in this checkout: its flags must exist
        fields = {f.name for f in dataclasses.fields(experiment.Config)}
        assert {a[2:].replace("-", "_") for a in args if a.startswith("--")} <= fields, args
        return
    mod = load_recipe(path.stem)
    parse = getattr(mod, "parse_cli", None) or getattr(mod, "parse_config", None) or getattr(mod, "parse_args")
    if args == ["--help"]:
        with pytest.raises(SystemExit) as e:
            parse(args)
        assert e.value.code == 0
    else:
        parse(args)


def test_cells_of_two_configurations_never_share_a_row(tmp_path, monkeypatch):
    """A run whose settings differ from those of the row's finished cells stops and says which, instead of
    mixing them; run-only options (threads, seeds, methods) do not count, and neither do cells it re-measures."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    base = ["--task", "pendulum", "--preset", "tiny", "--methods", "bc", "--run-dir", str(tmp_path / "run"),
            "--cells-dir", str(tmp_path / "out" / "cells"), "--no-progress", "--eval.noise", "0"]
    (cell,) = run_recipe(base)
    assert cell["config"]["bc.max_steps"] == 200 and "threads" not in cell["config"]
    run_recipe(base + ["--resume", "--threads", "1"])  # where and how it runs: the same row
    with pytest.raises(experiment.ConfigChanged, match=r"bc\.max_steps: 200 then, 300 now"):
        run_recipe(base + ["--resume", "--bc.max-steps", "300"])
    with pytest.raises(experiment.ConfigChanged, match="max_steps"):  # another seed would join the old row
        run_recipe(base + ["--seeds", "41", "--bc.max-steps", "300"])
    # a cell written before cells recorded their settings: the config.json beside it speaks for it
    path = tmp_path / "out" / "cells" / "pendulum_s40_bc.json"
    legacy = json.loads(path.read_text())
    legacy.pop("config")
    path.write_text(json.dumps(legacy))
    with pytest.raises(experiment.ConfigChanged, match="max_steps"):
        run_recipe(base + ["--resume", "--bc.max-steps", "300"])
    (again,) = run_recipe(base + ["--bc.max-steps", "300"])  # re-measuring the row's only cell is allowed
    assert again["config"]["bc.max_steps"] == 300
    # the same settings on other demonstrations (a re-collected cache, another dataset file): refused as well
    assert again["demos"] == experiment.demos_digest(experiment.expert_transitions(
        experiment.parse_config(base + ["--bc.max-steps", "300"]), progress=False))
    path.write_text(json.dumps(again | {"demos": "0" * 40}))
    with pytest.raises(experiment.ConfigChanged, match="other demonstrations \\(sha1 0000000000 then"):
        run_recipe(base + ["--resume", "--bc.max-steps", "300"])


@pytest.mark.filterwarnings("ignore::torchrl_ccil.SlackCollapseWarning")  # the point of the setup
def test_the_slack_label_filter_is_a_row_setting_of_the_slack_methods(tmp_path, monkeypatch):
    """--slack-threshold reaches CCILAugment (None: every row labels, as the authors' script), is recorded in the
    cells, and a slack row's cells of two thresholds never mix; BC and the own-model methods do not depend on it."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    base = ["--task", "pendulum", "--preset", "tiny", "--methods", "ccil", "--run-dir", str(tmp_path / "run"),
            "--cells-dir", str(tmp_path / "out" / "cells"), "--no-progress", "--eval.noise", "0",
            "--labels.technique", "backtrack", "--labels.epsilon", "10",
            "--dynamics.lipschitz", "slack", "--dynamics.slack-weight", "1e-6"]  # a slack that gives up every row
    (cell,) = run_recipe(base)
    assert cell["config"]["slack_threshold"] == 0.5 and cell["label_counts"]["discontinuous"] > 0
    with pytest.raises(experiment.ConfigChanged, match="slack_threshold: 0.5 then, None now"):
        run_recipe(base + ["--resume", "--slack-threshold", "None"])
    (cell,) = run_recipe(base + ["--slack-threshold", "None"])
    assert cell["config"]["slack_threshold"] is None and cell["label_counts"]["discontinuous"] == 0
    assert cell["label_counts"]["accepted"] > 0
    flat = experiment.measured_config(dataclasses.asdict(experiment.parse_config(["--task", "pendulum"])))
    assert "slack_threshold" in experiment.comparable_settings("ccil", flat)
    assert not {"slack_threshold"} & (experiment.comparable_settings("bc", flat).keys()
                                      | experiment.comparable_settings("ccil-selected", flat).keys())


def test_label_cache_of_other_demonstrations_is_rebuilt_not_served(tmp_path, monkeypatch, capsys):
    import torch

    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    args = ["--task", "pendulum", "--preset", "tiny", "--methods", "ccil", "--run-dir", str(tmp_path / "run"),
            "--cells-dir", str(tmp_path / "out" / "cells"), "--no-progress", "--eval.noise", "0"]
    run_recipe(args)
    (path,) = (tmp_path / "run" / "labels").glob("pendulum_s40_reg_*.pt")
    saved = torch.load(path, weights_only=True)
    assert len(saved["demos"]) == 40  # the demonstrations' sha1
    run_recipe(args)
    assert "rebuilding" not in capsys.readouterr().out  # the same demonstrations: served from the cache
    torch.save(saved | {"demos": "0" * 40}, path)  # as if built from another expert's demonstrations
    run_recipe(args)
    assert f"{path.name} was built from other demonstrations: rebuilding it" in capsys.readouterr().out
    assert torch.load(path, weights_only=True)["demos"] == saved["demos"]


def test_tanh_data_head_acts_inside_the_demonstrations_range(tmp_path, monkeypatch):
    """bc.head=tanh_data squashes into the data's action range (inside the env's box), whatever the input."""
    import torch
    from tensordict import TensorDict
    from torchrl.record.loggers import CSVLogger

    cfg = experiment.parse_config(["--task", "pendulum", "--preset", "tiny", "--bc.head", "tanh_data"])
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(256, 3, generator=g)
    act = 0.5 + 0.1 * torch.rand(256, 1, generator=g)  # the expert uses [0.5, 0.6] of the box [-3, 3]
    rows = TensorDict(observation=obs, action=act, batch_size=[256])
    rows.set(CCIL_MASK_KEY, torch.ones(256, dtype=torch.bool))
    stats = (obs.mean(0), obs.std(0), (torch.tensor([-3.0]), torch.tensor([3.0])),
             (act.min(0).values, act.max(0).values))
    policy, _ = experiment.train_bc(cfg, 0, (16,), {"train": rows, "val": rows}, stats, "bc",
                                 CSVLogger("t", log_dir=str(tmp_path)))
    far = TensorDict(observation=1e4 * torch.randn(64, 3, generator=g), batch_size=[64])
    out = policy(far)["action"]
    assert (out >= act.min() - 1e-6).all() and (out <= act.max() + 1e-6).all()


def test_constant_dims_ignore_makes_the_policy_deaf_to_dims_the_demos_never_move(tmp_path):
    """bc.constant_dims=ignore: a dim constant in the demonstrations (MetaWorld's unused object slots) reaches the
    policy as its demonstrated value, whatever the sensor says, and the trained policy round-trips through its
    state dict; read (the default, the table's protocol) lets noise on it through, ×1000 after the 1e-3 floor."""
    import torch
    from tensordict import TensorDict
    from torchrl.record.loggers import CSVLogger

    g = torch.Generator().manual_seed(0)
    obs = torch.randn(256, 3, generator=g)
    obs[:, 2] = 0.7  # never moves in the demos
    act = torch.tanh(obs[:, :1])
    rows = TensorDict(observation=obs, action=act, batch_size=[256])
    rows.set(CCIL_MASK_KEY, torch.ones(256, dtype=torch.bool))
    stats = (obs.mean(0), obs.std(0), (-torch.ones(1), torch.ones(1)), (act.min(0).values, act.max(0).values))
    noisy = obs[:64].clone()
    noisy[:, 2] += 0.01 * torch.randn(64, generator=g)  # the table's sensor noise at n = 0.01 on that dim alone
    out = {}
    for mode in ("read", "ignore"):
        cfg = experiment.parse_config(["--task", "pendulum", "--preset", "tiny", "--bc.constant-dims", mode])
        policy, _ = experiment.train_bc(cfg, 0, (16,), {"train": rows, "val": rows}, stats, "bc",
                                        CSVLogger(mode, log_dir=str(tmp_path)))
        clean, moved = (policy(TensorDict(observation=x, batch_size=[64]))["action"] for x in (obs[:64], noisy))
        out[mode] = (clean - moved).abs().max().item()
        if mode == "ignore":
            rebuilt = experiment.make_policy(torch.zeros(3), torch.ones(3), (-torch.ones(1), torch.ones(1)), (16,),
                                             "tanh")
            rebuilt.load_state_dict(policy.state_dict())
            assert torch.equal(rebuilt(TensorDict(observation=noisy, batch_size=[64]))["action"], moved)
    assert out["ignore"] == 0.0 and out["read"] > 0.0


def test_obs_clip_bounds_the_policy_input_and_is_recorded(tmp_path, monkeypatch):
    """bc.obs_clip clamps the standardized input: a row 60 std out acts like one at the clip; 0 (the default)
    clamps nothing; either way the cell records it (fingerprints are schema-versioned, no setting is left out)."""
    import torch

    std = experiment.Standardize(torch.zeros(2), torch.ones(2) - 1e-3, clip=5.0)
    x = torch.tensor([[-60.0, 1.0], [-5.0, 1.0], [80.0, -2.0]])
    assert torch.equal(std(x), torch.tensor([[-5.0, 1.0], [-5.0, 1.0], [5.0, -2.0]]))
    assert torch.equal(experiment.Standardize(torch.zeros(2), torch.ones(2) - 1e-3)(x), x)
    policy = experiment.make_policy(torch.zeros(2), torch.ones(2) - 1e-3, (-torch.ones(1), torch.ones(1)), (8,),
                                    "tanh", obs_clip=5.0)
    from tensordict import TensorDict

    out = policy(TensorDict(observation=x, batch_size=[3]))["action"]
    assert torch.equal(out[0], out[1])  # beyond the clip the policy sees the clip
    base = ["--task", "pendulum", "--preset", "tiny", "--run-dir", str(tmp_path / "run")]
    assert experiment.measured_config(dataclasses.asdict(experiment.parse_config(base)))["bc.obs_clip"] == 0.0
    clipped = experiment.measured_config(dataclasses.asdict(experiment.parse_config([*base, "--bc.obs-clip", "10"])))
    assert clipped["bc.obs_clip"] == 10.0


def test_exclude_key_and_bc_loss_options(tmp_path, monkeypatch):
    """The drones leave their reset rows out of the dynamics (is_init); another task's data without the key is
    refused by name; a set key, or BCLoss's l1, gives the policy's resume file another name, and l1 trains."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    for task in ("drone-hover", "drone-circle", "drone-gate"):
        assert experiment.parse_config(["--task", task, "--preset", "paper"]).exclude_key == "is_init"
    base = ["--task", "pendulum", "--preset", "tiny", "--run-dir", str(tmp_path / "run")]
    cfg = experiment.parse_config(base)
    assert cfg.exclude_key == ""
    expert = experiment.expert_transitions(cfg)
    seed = experiment.Seed(cfg, 40, expert, tmp_path / "run", tmp_path)
    flagged = experiment.Seed(experiment.parse_config([*base, "--exclude-key", "step_count"]), 40, expert,
                           tmp_path / "run", tmp_path)
    assert seed.bc_resume("ccil", (32, 32)) != flagged.bc_resume("ccil", (32, 32))
    l1 = experiment.parse_config([*base, "--bc.loss", "l1"])  # BCLoss's l1: another policy, another resume file
    assert experiment.Seed(l1, 40, expert, tmp_path / "run", tmp_path).bc_resume("bc", (32, 32)) != \
        seed.bc_resume("bc", (32, 32))
    assert experiment.measured_config(dataclasses.asdict(cfg))["bc.loss"] == "l2"  # recorded at its default too
    from torchrl.record.loggers import CSVLogger

    policy, rec = experiment.train_bc(l1, 40, (32, 32), seed.expert_rows(), seed.obs_stats, "bc",
                                   CSVLogger("l1", log_dir=str(tmp_path / "logs")))
    assert math.isfinite(rec["final_val_loss"])
    with pytest.raises(SystemExit, match="exclude_key 'no_such_flag' is not in pendulum's demonstrations"):
        experiment.expert_transitions(experiment.parse_config([*base, "--exclude-key", "no_such_flag"]))


def test_clip_label_actions_names_its_files_and_bounds_labels_by_the_env_box(tmp_path, monkeypatch):
    """Off (the default): recorded as off, no bounds; on: the env's action box reaches
    CCILAugment(action_bounds=...) and the policies' resume files get other names."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    base = ["--task", "pendulum", "--preset", "tiny", "--run-dir", str(tmp_path / "run")]
    cfg, on = experiment.parse_config(base), experiment.parse_config([*base, "--clip-label-actions"])
    assert experiment.measured_config(dataclasses.asdict(cfg))["clip_label_actions"] is False
    assert experiment.measured_config(dataclasses.asdict(on))["clip_label_actions"] is True
    expert = experiment.expert_transitions(cfg)
    plain, clipped = (experiment.Seed(c, 40, expert, tmp_path / "run", tmp_path) for c in (cfg, on))
    assert plain.label_action_bounds() is None
    low, high = clipped.label_action_bounds()
    assert low.tolist() == [-3.0] and high.tolist() == [3.0]  # the pendulum's torque box
    assert plain.bc_resume("ccil", (32, 32)) != clipped.bc_resume("ccil", (32, 32))
    aug = clipped.augmenter("reg")
    assert aug.action_bounds == ((-3.0,), (3.0,))


def test_bound_label_states_names_its_files_and_passes_the_envs_observation_box(tmp_path, monkeypatch):
    """Off (the default): recorded as off, no bounds; on: the env's observation box reaches
    CCILAugment(state_bounds=...) and the policies' resume files get other names."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    base = ["--task", "pendulum", "--preset", "tiny", "--run-dir", str(tmp_path / "run")]
    cfg, on = experiment.parse_config(base), experiment.parse_config([*base, "--bound-label-states"])
    assert experiment.measured_config(dataclasses.asdict(cfg))["bound_label_states"] is False
    assert experiment.measured_config(dataclasses.asdict(on))["bound_label_states"] is True
    expert = experiment.expert_transitions(cfg)
    plain, bounded = (experiment.Seed(c, 40, expert, tmp_path / "run", tmp_path) for c in (cfg, on))
    assert plain.label_state_bounds() is None
    assert plain.bc_resume("ccil", (32, 32)) != bounded.bc_resume("ccil", (32, 32))
    aug = bounded.augmenter("reg")
    low, high = aug.state_bounds  # the pendulum's spec is unbounded: a box that holds every float32
    assert len(low) == 3 and all(v <= -3e38 for v in low) and all(v >= 3e38 for v in high)


def test_block_sampling_hands_out_the_batches_of_per_step_sampling(monkeypatch):
    """BC draws 64 batches per replay-buffer call for speed; the batches, the global stream it checkpoints
    (after any number of batches) and the stream it leaves behind equal one ``sample()`` per step."""
    from tensordict import TensorDict

    n = 1000
    td = TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 2)}, [n])
    rb = experiment.rows_buffer(experiment.bc_rows(td), 32)
    torch.manual_seed(0)
    per_step, states = [], []
    for _ in range(150):
        per_step.append(experiment.bc_rows(rb.sample()))
        states.append(torch.get_rng_state())
    torch.manual_seed(0)
    blocks = experiment.BlockSampler(experiment.bc_rows(td), 32, block=64)
    for k in range(150):
        batch = blocks.next()
        assert (batch == per_step[k]).all()
        if k in (0, 5, 63, 64, 100):  # mid-block, a block's end and the next one's start
            assert torch.equal(blocks.rng(), states[k])
    blocks.rewind()
    assert torch.equal(torch.get_rng_state(), states[-1])



def test_labels_only_caches_each_seeds_labels_and_the_cells_run_reads_them_back(tmp_path, monkeypatch):
    """--labels-only (the campaign's --prefit, one process per seed): models fitted and labels cached for every
    method that needs them, no BC and no cell; the run that measures the cells then reads those labels back."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    base = ["--task", "pendulum", "--preset", "tiny", "--run-dir", str(tmp_path / "run"),
            "--cells-dir", str(tmp_path / "out" / "cells"), "--no-progress", "--bc.hidden-candidates", "16x16"]
    assert run_recipe(base + ["--methods", "bc", "ccil", "ccil-unreg", "--seeds", "40", "--labels-only"]) == []
    cached = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "run" / "labels").glob("*.pt")}
    assert sorted(n.split("_")[2] for n in cached) == ["reg", "unreg"]  # seed 40's two models; bc needs none
    assert not list((tmp_path / "out" / "cells").glob("*.json"))
    cells = run_recipe(base + ["--methods", "ccil", "ccil-unreg", "--seeds", "40", "--resume"])
    assert [c["method"] for c in cells] == ["ccil", "ccil-unreg"] and all(c["label_counts"]["accepted"] for c in cells)
    after = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "run" / "labels").glob("*.pt")}
    assert {n: after[n] for n in cached} == cached  # read back, not rebuilt


def test_a_variant_config_and_the_authors_epoch_budget(tmp_path, monkeypatch):
    """``--config`` merges a variant over the task's file; ``bc.epochs`` trains each method for that many passes
    over its own rows, so CCIL (expert rows + labels) takes more steps than BC: the authors' racing budget."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))

    variant = tmp_path / "variant.json"
    variant.write_text(json.dumps({"_comment": "x", "bc": {"epochs": 2, "batch_size": 64, "schedule": "constant"}}))
    args = ["--task", "pendulum", "--preset", "tiny", "--methods", "bc", "ccil", "--run-dir", str(tmp_path / "run"),
            "--cells-dir", str(tmp_path / "out" / "cells"), "--no-progress", "--config", str(variant)]
    by = {c["method"]: c for c in run_recipe(args)}
    for c in by.values():
        assert c["config"]["bc.epochs"] == 2 and "config" not in c["config"]
        assert c["bc"]["steps_run"] == math.ceil(2 * c["bc"]["train_rows"] / 64)
    assert by["ccil"]["bc"]["steps_run"] > by["bc"]["bc"]["steps_run"]
    with pytest.raises(SystemExit, match="no such file"):
        experiment.parse_config(["--task", "pendulum", "--config", str(tmp_path / "nope.json")])


@pytest.mark.parametrize("flags, message", [
    (["--seeds"], "--seeds needs at least one seed"),
    (["--seeds", "-1"], "--seeds: seeds are integers in 0..4,000,000, got -1"),
    (["--seeds", "40", "40"], r"--seeds lists a seed twice \(\[40\]\)"),
    (["--eval.episodes", "-5"], "--eval.episodes must be at least 1, got -5"),
    (["--eval.noise", "-0.5"], r"--eval.noise: .* lies in \[0, 1\]; got -0.5"),
    (["--selection-file", "/nope/sel.json"], "--selection-file /nope/sel.json: no such file"),
    (["--dynamics.checkpoint", "/tmp/x.pt"], "--dynamics.checkpoint is set by the recipe"),
    (["--methods", "ccil-selected", "--selection-file", "/nope/sel.json"], "ccil-selected needs /nope/sel.json"),
], ids=["seeds-empty", "seeds-negative", "seeds-twice", "episodes", "noise", "selection-file", "checkpoint",
        "selected"])
def test_bad_flags_fail_before_any_work_in_one_line_naming_the_flag(monkeypatch, flags, message):
    """Each of these used to run (some to the end: --seeds -1 wrote pendulum_s-1_bc.json) or fail late with a
    traceback naming no flag (issue 39)."""

    with pytest.raises(SystemExit, match=message) as e:
        experiment.parse_config(["--task", "pendulum", "--preset", "tiny", *flags])
    assert "\n" not in str(e.value)


def test_a_task_whose_simulator_is_missing_names_the_extra_in_one_line(monkeypatch):
    """After the quickstart's install (no `envs` extra) `--task hopper` ended in a 52-line traceback (issue 39)."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a))
    with pytest.raises(SystemExit, match=r"^the 'hopper' task needs mujoco: pip install 'torchrl_ccil\[envs\]'$"):
        experiment.parse_config(["--task", "hopper"])
    with pytest.raises(SystemExit, match=r"torchrl_ccil\[metaworld\]' \(it pins mujoco==3.3.0"):
        experiment.parse_config(["--task", "coffee-pull"])
    monkeypatch.setattr(importlib.util, "find_spec", real)
    assert experiment.parse_config(["--task", "hopper"]).task == "hopper"


def test_the_recipe_runs_with_subnormals_flushed(monkeypatch):
    """BC trains inside main: the flush must wrap main (in ad91a84 it slipped onto choose_threads, so BC ran with
    subnormals, several times slower where weights decay into them)."""
    from torchrl_ccil.dynamics.denormals import flush_denormals_enabled

    seen = []

    def parse(argv, **kwargs):
        seen.append(flush_denormals_enabled())
        raise SystemExit(0)

    monkeypatch.setattr(experiment, "parse_cli", parse)  # the recipe imports it from here when loaded
    supported = torch.set_flush_denormal(True)
    torch.set_flush_denormal(False)
    with pytest.raises(SystemExit):
        run_recipe([])
    assert seen == [supported] and not flush_denormals_enabled()  # flushed inside, the caller's mode after


def test_every_cache_and_resume_name_changes_with_the_fingerprint_schema(tmp_path, monkeypatch):
    """Fingerprints carry a schema version: bumping it renames every cache and resume file (none is kept valid by
    leaving options out at their defaults)."""
    from torchrl_ccil.suite.experiment import cells

    cfg = experiment.parse_config(["--task", "pendulum", "--preset", "tiny"])
    settings = experiment.measured_config(dataclasses.asdict(cfg))
    before = cells.fingerprint(settings, "bc", 40)
    monkeypatch.setattr(cells, "FINGERPRINT_SCHEMA", cells.FINGERPRINT_SCHEMA + 1)
    assert cells.fingerprint(settings, "bc", 40) != before


def test_help_is_short_grouped_and_shows_the_choices(capsys):
    """`--help` was 309 lines of tyro's full text with `STR` for the task, methods, technique and Lipschitz
    option (issue 39): now one line a flag, grouped, with choices; `--help-all` keeps the whole text."""
    from torchrl_ccil.suite import TASKS

    with pytest.raises(SystemExit) as e:
        run_recipe(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert len(lines) <= 100 and max(map(len, lines)) <= 120
    assert "{backtrack,disturbed_action}" in out and "{quick,paper,tiny}" in out and "sampled_slack" in out
    flat = " ".join(out.split())
    assert all(task in flat for task in TASKS) and "ccil-isotropic" in flat
    with pytest.raises(SystemExit) as e:
        run_recipe(["--help-all"])
    assert e.value.code == 0 and len(capsys.readouterr().out.splitlines()) > 200


def test_the_recipes_extrapolation_warning_names_its_own_flag(tmp_path, monkeypatch):
    """The recipe rewrites the library's advice (``action_bounds=...``) to its flag: guard the wording it rewrites."""
    import warnings

    from torchrl_ccil.labels.diagnostics import ExtrapolatedActionWarning

    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_recipe(["--task", "pendulum", "--preset", "tiny", "--methods", "ccil", "--run-dir", str(tmp_path / "run"),
                    "--no-progress"])  # δ = 1 on ±3 torques: some label actions leave the data's range
    texts = [str(w.message) for w in caught if issubclass(w.category, ExtrapolatedActionWarning)]
    assert texts and all("--clip-label-actions" in t and "action_bounds=" not in t for t in texts)


def test_cells_on_two_processes_are_the_sequential_runs(tmp_path, monkeypatch):
    """``--jobs 2``: each cell in its own single-thread process, the model fit first; every cell's evaluation is
    the one-process run's, bit for bit, and the summary still comes back."""
    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    base = ["--task", "pendulum", "--preset", "tiny", "--methods", "bc", "ccil", "ccil-states", "--no-progress",
            "--threads", "1"]
    one = run_recipe(base + ["--jobs", "1", "--run-dir", str(tmp_path / "one")])
    two = run_recipe(base + ["--jobs", "2", "--run-dir", str(tmp_path / "two")])
    assert [c["method"] for c in two] == ["bc", "ccil", "ccil-states"]
    for a, b in zip(one, two):
        assert a["eval"] == b["eval"], a["method"]
        assert a.get("label_counts") == b.get("label_counts")
    assert experiment.without_flags(["--jobs", "2", "--seeds", "40", "--task", "x"]) == ["--task", "x"]
