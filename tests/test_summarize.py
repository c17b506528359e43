"""recipes/table/summarize.py: the table is derived from the cells, and a row of mixed settings is refused."""

import argparse
import datetime
import json
import os
import time

import pytest
import torch

from conftest import load_recipe


@pytest.fixture
def summarize(tmp_path, monkeypatch):
    mod = load_recipe("table/summarize")
    here = tmp_path / "results" / "table"
    here.mkdir(parents=True)
    monkeypatch.setattr(mod, "HERE", here)
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    return mod


def write_cell(here, task, seed, method, returns, config=None, code=None, demos=None):
    cells = here / task / "cells"
    cells.mkdir(parents=True, exist_ok=True)
    ev = {n: {"return_mean": r, "return_std": 0.0, "success_rate": None, "episodes": 1, "returns": [r]}
          for n, r in returns.items()}
    cell = {"task": task, "seed": seed, "method": method, "preset": "paper", "eval": ev, "seconds": 10.0,
            "config": config or {"labels.delta": 0.1}}
    if code:
        cell["code"] = code
    if demos:
        cell["demos"] = demos
    (cells / f"{task}_s{seed}_{method}.json").write_text(json.dumps(cell))


def test_glance_row_pairs_seeds_and_gives_the_verdict(summarize):
    here = summarize.HERE
    code = {"commit": "abcdef1234567890", "dirty": False}
    for seed, (bc, nbc, ccil) in {40: (100.0, 90.0, 130.0), 41: (110.0, 95.0, 150.0), 42: (90.0, 80.0, 100.0)}.items():
        for method, r in (("bc", bc), ("noisebc", nbc), ("ccil", ccil)):
            write_cell(here, "hopper", seed, method, {"0.0": r + 50, "0.01": r, "0.03": r - 50}, code=code)
    summarize.main()
    table = (summarize.ROOT / "results" / "table.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| hopper | 0.01 | 3 |")).split("|")
    assert [c.strip() for c in row[4:7]] == ["100.0", "88.3", "126.7"]
    # paired over seeds: mean of (130-100, 150-110, 100-90) = 26.7; the t interval (sd 15.3, t(2) 4.30)
    assert row[7].strip() == "+26.7 [-11.3, +64.6] (3)"
    assert row[8].strip() == "*unresolved*"  # no expert to say "level" by, and zero inside the interval
    assert "t [-11.3, +64.6] over 3 seeds (no difference resolved)" in table
    assert "Code of the cells: abcdef1234: 9." in table


def test_a_row_where_ccil_helps_shows_its_controls_paired_beside_it(summarize):
    """A win counts once its controls stand beside it: CCIL − NoiseBC and CCIL − the row's control, paired."""
    here = summarize.HERE
    rows = {40: (100.0, 140.0, 150.0, 110.0), 41: (110.0, 120.0, 160.0, 112.0), 42: (90.0, 150.0, 135.0, 100.0)}
    for seed, (bc, nbc, ccil, iso) in rows.items():
        for method, r in (("bc", bc), ("noisebc", nbc), ("ccil", ccil), ("ccil-isotropic", iso)):
            write_cell(here, "hopper", seed, method, {"0.01": r})
    summarize.main()
    row = next(line for line in (summarize.ROOT / "results" / "table.md").read_text().splitlines()
               if line.startswith("| hopper | 0.01 |")).split("|")
    assert row[8].strip() == "*helps*"  # CCIL − BC 50, 50, 45: +48.3 [+41.2, +55.5]
    # hopper's labels are backtrack: its control is ccil-isotropic (40, 48, 35: resolved above zero); NoiseBC
    # (10, 40, -15) is not resolved from CCIL
    assert row[9].strip() == (
        "its controls at n = 0.01: CCIL − noisebc +11.7 [-56.7, +80.1] (3); CCIL − ccil-isotropic +41.0 "
        "[+24.7, +57.3] (3): not resolved from NoiseBC's input noise; where the labels point does work (random "
        "directions at the same distances do less)")
    # a reading written for the row follows its controls
    (here / "reasons.json").write_text(json.dumps({"hopper": {"text": "why", "seeds": 3}}))
    summarize.main()
    assert "do less); why |" in (summarize.ROOT / "results" / "table.md").read_text()


def test_the_readme_verdict_list_is_rewritten_between_its_markers_only(summarize):
    for seed, (bc, ccil) in {40: (100.0, 130.0), 41: (110.0, 150.0), 42: (90.0, 100.0)}.items():
        for method, r in (("bc", bc), ("noisebc", bc), ("ccil", ccil)):
            write_cell(summarize.HERE, "hopper", seed, method, {"0.0": r, "0.01": r, "0.03": r})
    readme = summarize.ROOT / "README.md"
    readme.write_text(f"# x\nbefore\n{summarize.README_START}\n- stale\n{summarize.README_END}\nafter\n")
    summarize.main()
    text = readme.read_text()
    assert text.startswith("# x\nbefore\n") and text.endswith(f"{summarize.README_END}\nafter\n")
    assert "- stale" not in text and "- *unresolved* (seeds so far): hopper (3)." in text
    assert "- *helps*: no row yet." in text
    # every other row of the protocol is named too, not left out of the list
    waiting = next(line for line in text.splitlines() if line.startswith("- *no paired seed yet*: "))
    assert "hopper" not in waiting and "walker2d" in waiting and "f1tenth-paper-budget" in waiting


def test_a_reason_read_at_fewer_seeds_than_the_row_has_says_so(summarize):
    for seed, (bc, ccil) in {40: (100.0, 130.0), 41: (110.0, 150.0), 42: (90.0, 100.0)}.items():
        for method, r in (("bc", bc), ("noisebc", bc), ("ccil", ccil)):
            write_cell(summarize.HERE, "hopper", seed, method, {"0.0": r, "0.01": r, "0.03": r})
    (summarize.HERE / "reasons.json").write_text(json.dumps({"hopper": {"text": "why", "seeds": 2}}))
    summarize.main()
    row = next(line for line in (summarize.ROOT / "results" / "table.md").read_text().splitlines()
               if line.startswith("| hopper | 0.01 |"))
    assert row.endswith("| why *(read at 2 seeds; the row has 3 now)* |")
    (summarize.HERE / "reasons.json").write_text(json.dumps({"hopper": {"text": "why", "seeds": 3}}))
    summarize.main()
    assert "| why |" in (summarize.ROOT / "results" / "table.md").read_text()
    # read on cells the table no longer holds: it says where, whatever the seed counts
    (summarize.HERE / "reasons.json").write_text(json.dumps({"hopper": {"text": "why", "seeds": 3,
                                                                        "read_on": "the moved cells"}}))
    summarize.main()
    assert "| why *(read on the moved cells)* |" in (summarize.ROOT / "results" / "table.md").read_text()


def test_glance_means_are_over_the_seeds_all_compared_methods_share(summarize):
    """Walker2d's BC once included a seed CCIL lacked; every mean compared at a glance is over shared seeds."""
    here = summarize.HERE
    for seed, (bc, nbc, ccil) in {40: (100.0, 90.0, 130.0), 41: (110.0, 95.0, 150.0)}.items():
        for method, r in (("bc", bc), ("noisebc", nbc), ("ccil", ccil)):
            write_cell(here, "hopper", seed, method, {"0.01": r})
    write_cell(here, "hopper", 43, "bc", {"0.01": 10_000.0})  # BC only: in no shared mean
    write_cell(here, "hopper", 42, "bc", {"0.01": 120.0})
    write_cell(here, "hopper", 42, "ccil", {"0.01": 120.0})  # BC and CCIL, no NoiseBC
    (here / "hopper" / "expert.json").write_text(json.dumps({"eval": {"0.01": {"return_mean": 1000.0}}}))
    summarize.main()
    table = (summarize.ROOT / "results" / "table.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| hopper | 0.01 |")).split("|")
    assert row[3].strip() == "2"  # the seeds BC, NoiseBC and CCIL share
    assert [c.strip() for c in row[4:7]] == ["105.0", "92.5", "140.0"]
    # CCIL − BC over the three seeds both have (30, 40, 0: mean 23.3), t interval [-28.6, +75.3] within ±5 % of
    # the expert's 1000? no: 75.3 > 50, so unresolved
    assert row[7].strip().startswith("+23.3 [") and row[7].strip().endswith("(3)")
    assert row[8].strip() == "*unresolved*"
    # the per-task table's unpaired means say so, and BC's there includes seed 43
    assert "unpaired" in table and "| bc | 4 |" in table


def test_level_needs_the_whole_interval_inside_five_percent_of_the_expert(summarize):
    here = summarize.HERE
    for seed, (bc, ccil) in {40: (1000.0, 1004.0), 41: (1000.0, 998.0), 42: (1000.0, 1003.0)}.items():
        write_cell(here, "hopper", seed, "bc", {"0.01": bc})
        write_cell(here, "hopper", seed, "ccil", {"0.01": ccil})
    (here / "hopper" / "expert.json").write_text(json.dumps({"eval": {"0.01": {"return_mean": 3000.0}}}))
    summarize.main()
    table = (summarize.ROOT / "results" / "table.md").read_text()
    assert "| *level* |" in next(line for line in table.splitlines() if line.startswith("| hopper | 0.01 |"))


def test_two_seeds_bootstrap_is_their_range_and_the_t_interval_is_wide(summarize):
    mean, lo, hi, n, t_lo, t_hi = summarize.paired_bootstrap({40: 130.0, 41: 150.0}, {40: 100.0, 41: 110.0})
    assert (mean, lo, hi, n) == (35.0, 30.0, 40.0, 2)
    assert t_lo == pytest.approx(35.0 - 12.7062 * 5.0, abs=1e-3) and t_hi == pytest.approx(35.0 + 12.7062 * 5.0,
                                                                                            abs=1e-3)
    assert summarize.paired_bootstrap({40: 1.0}, {40: 0.0}) is None  # one seed pairs nothing


def test_a_row_of_two_configurations_is_refused(summarize):
    here = summarize.HERE
    write_cell(here, "hopper", 40, "ccil", {"0.0": 1.0}, config={"labels.delta": 0.1})
    write_cell(here, "hopper", 41, "ccil", {"0.0": 1.0}, config={"labels.delta": 0.3})
    with pytest.raises(SystemExit, match="labels.delta"):
        summarize.main()


def test_a_row_measured_on_two_sets_of_demonstrations_is_refused(summarize):
    """Same settings, other inputs (a re-collected demo cache): the cells say so by their digest, and the row is
    refused; cells from before the digest was recorded say nothing and pass."""
    here = summarize.HERE
    write_cell(here, "hopper", 40, "bc", {"0.0": 1.0}, demos="a" * 40)
    write_cell(here, "hopper", 41, "bc", {"0.0": 1.0})
    summarize.main()
    assert "Inputs of the cells: demonstrations aaaaaaaaaa: 1; not recorded: 1;" in (
        summarize.ROOT / "results" / "table.md").read_text()
    write_cell(here, "hopper", 42, "ccil", {"0.0": 1.0}, demos="b" * 40)
    with pytest.raises(SystemExit, match=r"2 sets of demonstrations \(sha1 aaaaaaaaaa: s40 bc; sha1 bbbbbbbbbb: s42"):
        summarize.main()


def test_bc_cells_depend_on_no_model_or_label_setting(summarize):
    """A change of the slack loss (or any model or label setting) leaves a row's BC cells valid, not its CCIL ones."""
    here = summarize.HERE
    write_cell(here, "hopper", 40, "bc", {"0.0": 1.0}, config={"labels.delta": 0.1, "bc.lr": 1e-3})
    write_cell(here, "hopper", 41, "bc", {"0.0": 1.0}, config={"labels.delta": 0.3, "bc.lr": 1e-3})
    write_cell(here, "hopper", 41, "ccil", {"0.0": 1.0}, config={"labels.delta": 0.3, "bc.lr": 1e-3})
    summarize.main()
    write_cell(here, "hopper", 42, "bc", {"0.0": 1.0}, config={"labels.delta": 0.3, "bc.lr": 1e-2})
    with pytest.raises(SystemExit, match="bc.lr"):
        summarize.main()


def test_the_model_against_no_change_and_the_labels_gap_against_their_offset_are_shown(summarize):
    here = summarize.HERE
    write_cell(here, "hopper", 40, "bc", {"0.0": 1.0})
    write_cell(here, "hopper", 40, "ccil", {"0.0": 1.0})
    path = here / "hopper" / "cells" / "hopper_s40_ccil.json"
    cell = json.loads(path.read_text())
    cell["dynamics"] = {"val_error": {"mean": 0.5}, "no_change_error": {"mean": 2.0}, "beats_no_change": 0.9,
                        "skill_by_dim": [0.9, None, 0.5, -1.0]}
    cell["label_counts"] = {"generated": 10, "accepted": 10}
    cell["audit"] = {"labels": 10, "gap_mean": 0.3, "gap_p90": 0.5, "within_bound": 1.0, "bound_mean": 3.0,
                     "tightness": 10.0, "floor_p50": 0.01, "gap_over_floor_p50": 30.0, "distance_mean": 1.2}
    cell["novelty"] = {"labels": 10, "nn_distance": 0.4, "revisit_distance": 0.3, "revisit_distance_p90": 0.5,
                       "beyond_revisit_p90": 0.25, "action_gap": 0.8, "revisit_action_gap": 0.9}
    path.write_text(json.dumps(cell))
    summarize.main()
    table = (summarize.ROOT / "results" / "table.md").read_text()
    assert "validation error mean 0.5 against 2 for predicting that nothing changes (skill 1 − ε/‖s' − s‖ = 0.75; " \
           "better than no change on 90 % of the validation rows; per observation dim, median skill 0.50, lowest " \
           "-1.00)" in table
    assert "gap / ‖s_G − s_t‖ 0.25 (near 1" in table
    assert "Label novelty (ccil, 1 seeds; medians in the demonstrations' standardized units): the labels lie 0.4 " \
           "from the nearest demonstration row against the rows' own 0.3 from their nearest revisit (25 % of the " \
           "labels beyond its p90), and their action differs from that row's by 0.8 action std against 0.9" in table


def test_a_row_whose_cells_fit_no_model_yet_is_costed_by_the_estimate(summarize):
    here = summarize.HERE
    configs = here.parents[1] / "recipes" / "configs"
    configs.mkdir(parents=True)
    (configs / "hopper.json").write_text(json.dumps({"methods": ["bc", "noisebc", "ccil"],
                                                     "labels": {"technique": "disturbed_action"}}))
    (here / "estimate.json").write_text(json.dumps({"rows": {"hopper": {"campaign_s": 30 * 3600.0}}}))
    write_cell(here, "hopper", 40, "bc", {"0.0": 1.0})  # 10 s: a mean that leaves out every model fit
    lines = summarize.cost_lines({"hopper": summarize.summarize_task("hopper")})
    row = next(line for line in lines if line.startswith("| hopper"))
    # the table's protocol: seeds 40-44 of bc, noisebc, ccil and the control ccil-states, 19 of 20 left: bc's 4 at
    # its own 10 s, the other 15 at the estimate's 30 h over its 10 seeds × 5 methods
    assert row.endswith("| 9.0 | estimate (the cells so far fit no model) |")
    assert "| 1 | 20 |" in row
    write_cell(here, "hopper", 40, "ccil", {"0.0": 1.0})
    lines = summarize.cost_lines({"hopper": summarize.summarize_task("hopper")})
    assert next(line for line in lines if line.startswith("| hopper")).endswith("first seed's mean (upper bound) |")


def timed_hopper_cells(here):
    """A hopper row whose seed 40 has BC (10 s) and the model-fitting CCIL cell (1000 s), seed 41 only BC (20 s)."""
    configs = here.parents[1] / "recipes" / "configs"
    configs.mkdir(parents=True)
    (configs / "hopper.json").write_text(json.dumps({"methods": ["bc", "ccil"],
                                                     "labels": {"technique": "disturbed_action"}}))
    for seed, method, seconds in ((40, "bc", 10.0), (40, "ccil", 1000.0), (41, "bc", 20.0)):
        write_cell(here, "hopper", seed, method, {"0.0": 1.0})
        path = here / "hopper" / "cells" / f"hopper_s{seed}_{method}.json"
        path.write_text(json.dumps(json.loads(path.read_text()) | {"cpu_seconds": seconds}))


def test_a_missing_cell_is_priced_by_its_own_methods_time(summarize):
    """drone-gate, seed 41: its cheap BC cells landed before the CCIL cell that fits the model (75 min at seed 40),
    so the row's later-seed mean (BC's) priced every missing cell as a BC cell: 0.7 h left where 4 fits remain."""
    timed_hopper_cells(summarize.HERE)
    lines = summarize.cost_lines({"hopper": summarize.summarize_task("hopper")})
    row = next(line for line in lines if line.startswith("| hopper")).split("|")
    # left: bc at 42-44 (its later seed's 20 s), ccil at 41-44 (seed 40's 1000 s), noisebc and ccil-states at 40-44
    # (no cell of their own: the row's later-seed mean, 20 s)
    assert float(row[5]) == pytest.approx((3 * 20 + 4 * 1000 + 10 * 20) / 3600, abs=0.05)
    assert row[6].strip() == "later seeds' mean"


def test_label_scatter_draws_labels_whose_distances_agree_to_float32_precision(tmp_path):
    """A tiny model's labels can all sit at one distance (seen: halfcheetah's smoke run, 8.22101 ± 1e-5): the
    histogram must still draw, not raise numpy's "Too many bins for data range" from float32 bin edges."""
    pytest.importorskip("matplotlib")
    from tensordict import TensorDict

    from torchrl_ccil.suite.report import label_scatter

    g = torch.Generator().manual_seed(0)
    expert = TensorDict({"observation": torch.randn(50, 3, generator=g)}, [50])
    distance = 8.221003 + 2e-5 * torch.rand(40, generator=g)
    labels = TensorDict({"observation": torch.randn(40, 3, generator=g),
                         "ccil": TensorDict({"distance": distance.float()}, [40])}, [40])
    path = tmp_path / "scatter.png"
    assert label_scatter("pendulum", expert, labels, path)
    assert path.stat().st_size > 0


def test_campaign_status_reads_a_fits_pace_from_its_resume_file(tmp_path, monkeypatch, capsys):
    """`campaign.py --status`: a fit in progress shows its last epochs' pace and the minutes left, from all its
    epochs down to early stopping's patience running out; a stage no worker is on shows none."""
    campaign = load_recipe("table/campaign")
    monkeypatch.setattr(campaign, "ROOT", tmp_path)
    run = tmp_path / "runs" / "table" / "hopper"
    (run / "dynamics").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"dynamics": {"epochs": 100, "patience": 20}, "bc": {}}))
    history = [{"epoch": e, "seconds": 60.0 if e < 5 else 30.0} for e in range(10)]
    state = {"epoch": 10, "best_val": 0.5, "best_epoch": 8, "bad_epochs": 2, "history": history, "finished": False}
    torch.save(state, run / "dynamics" / "hopper_s40_reg_x.pt")
    campaign.status(["hopper"])
    out = capsys.readouterr().out
    assert "epoch 10 of 100" in out and "30 s/epoch, 9–45 min left" in out  # 18 epochs × 30 s … 90 × 30 s
    old = time.time() - 30 * 60  # saved half an hour ago: no worker is on it
    os.utime(run / "dynamics" / "hopper_s40_reg_x.pt", (old, old))
    campaign.status(["hopper"])
    out = capsys.readouterr().out
    assert "[not advancing]" in out and "min left" not in out


def test_a_prefit_fits_time_is_recorded_and_costed_for_every_seed_still_without_one(summarize, monkeypatch):
    """A `--prefit` fit runs in its own process, so no cell's seconds hold it: `campaign.py` records its time
    beside the cells (a resumed fit adds up its runs) and the cost table charges one fit per seed left."""
    campaign = load_recipe("table/campaign")
    monkeypatch.setattr(campaign, "ROOT", summarize.ROOT)
    here = summarize.HERE
    configs = here.parents[1] / "recipes" / "configs"
    configs.mkdir(parents=True)
    (configs / "hopper.json").write_text(json.dumps({"methods": ["bc", "ccil"],
                                                     "labels": {"technique": "disturbed_action"}}))
    campaign.record_prefit("hopper", 40, 1800.0, "cmd")
    path = campaign.record_prefit("hopper", 40, 1800.0, "cmd")  # killed once and resumed: both runs count
    assert json.loads(path.read_text())["seconds"] == 3600.0 and json.loads(path.read_text())["runs"] == 2
    campaign.record_prefit("hopper", 1, 99999.0, "cmd")  # the development seed's: paid once, not per seed
    for method in ("bc", "ccil"):
        write_cell(here, "hopper", 40, method, {"0.0": 1.0})  # 10 s each, the fit in neither
    lines = summarize.cost_lines({"hopper": summarize.summarize_task("hopper")})
    row = next(line for line in lines if line.startswith("| hopper")).split("|")
    # the table's protocol (bc, noisebc, ccil, ccil-states at seeds 40-44): 18 cells × 10 s left, and seeds
    # 41-44's four fits at seed 40's hour
    assert float(row[5]) == pytest.approx((18 * 10 + 4 * 3600) / 3600, abs=0.05)
    assert "+ 4 prefit fits at 60 min" in row[6] and "estimated" not in row[6]


def test_the_cross_row_interval_estimate_is_the_same_every_run(summarize):
    """rliable's bootstrap draws from NumPy's global stream: unseeded, the same cells gave another table each run."""
    pytest.importorskip("rliable")
    here = summarize.HERE
    for task, base, n in (("hopper", 1000.0, "0.01"), ("walker2d", 2000.0, "0.03"), ("halfcheetah", 3000.0, "0.005")):
        (here / task).mkdir(parents=True, exist_ok=True)  # each at the paper's noise level, the row's headline
        (here / task / "expert.json").write_text(json.dumps({"eval": {n: {"return_mean": base * 2}}}))
        for seed, (bc, ccil) in {40: (0.5, 0.7), 41: (0.6, 0.5), 42: (0.4, 0.9)}.items():
            write_cell(here, task, seed, "bc", {n: base * bc})
            write_cell(here, task, seed, "ccil", {n: base * ccil})
    lines = [summarize.iqm_lines({t: summarize.summarize_task(t) for t in ("hopper", "walker2d", "halfcheetah")})[0]
             for _ in range(2)]
    assert lines[0].startswith("Across rows (3 rows, 3 seeds each") and lines[0] == lines[1]


def test_the_probability_of_improvement_is_rliables_number(summarize):
    """The table's one-comparison probability of improvement equals rliable's scipy loop, ties and identical rows
    included (the bootstrap hands it resampled rows, which repeat seeds)."""
    pytest.importorskip("rliable")
    import numpy as np
    from rliable import metrics

    rng = np.random.default_rng(0)
    for runs_x, runs_y in ((5, 5), (3, 7), (1, 4)):
        x = rng.integers(0, 4, size=(runs_x, 6)).astype(float)  # few values: many ties
        y = rng.integers(0, 4, size=(runs_y, 6)).astype(float)
        if runs_x == runs_y:
            y[:, 0] = x[:, 0]  # one row where the two are the same runs
        assert summarize.probability_of_improvement(x, y) == pytest.approx(
            metrics.probability_of_improvement(x, y), abs=1e-12)


def test_reproduce_tells_a_cell_made_by_this_code_from_an_altered_one(tmp_path, monkeypatch):
    """recipes/table/reproduce.py measures a committed cell again as the campaign ran it (the cell's own preset,
    one thread, a child process) and compares every episode's return: the same code gives it bit for bit."""
    from conftest import run_recipe

    monkeypatch.setenv("TORCHRL_CCIL_CACHE", str(tmp_path / "cache"))
    cells = tmp_path / "results" / "table" / "pendulum" / "cells"
    run_recipe(["--task", "pendulum", "--preset", "tiny", "--methods", "bc", "--run-dir", str(tmp_path / "run"),
                "--cells-dir", str(cells), "--no-progress", "--eval.noise", "0", "--threads", "1"])
    mod = load_recipe("table/reproduce")
    code = mod.ROOT
    monkeypatch.setattr(mod, "ROOT", tmp_path)  # where the committed cells are; the code stays this checkout's
    path = cells / "pendulum_s40_bc.json"
    rec = mod.reproduce(path, tmp_path / "scratch", root=code)
    assert rec["identical"] and rec["difference"] is None, rec
    cell = json.loads(path.read_text())
    cell["eval"]["0.0"]["returns"][0] += 1.0
    path.write_text(json.dumps(cell))
    rec = mod.reproduce(path, tmp_path / "scratch2", root=code)
    assert not rec["identical"] and rec["difference"].startswith("n = 0.0, returns:")


def test_diagnose_page_clips_a_row_whose_policies_fly_off(tmp_path, monkeypatch):
    """recipes/table/diagnose_rows.py: a row's relative CCIL − BC counts at most ±1 in a group's mean, so one
    diverging row (a drone's −1e8 against the expert's −10) cannot outweigh every other row."""
    mod = load_recipe("table/diagnose_rows")
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    monkeypatch.setattr(mod, "REPORTS", tmp_path / "results" / "report")
    mod.REPORTS.mkdir(parents=True)
    (tmp_path / "results" / "table").mkdir(parents=True)
    rel = {"a": -0.1, "b": -0.2, "c": 0.2, "d": 0.4, "e": -3.8e6}  # a, b flagged; c, d, e passed
    verdicts = {}
    for t, r in rel.items():
        verdict = "bad" if t in "ab" else "ok"
        (mod.REPORTS / f"{t}.json").write_text(json.dumps(
            {"signals": [{"name": "model skill", "verdict": verdict, "value": 1.0 if verdict == "bad" else 0.1}]}))
        verdicts[t] = {"n": "0.01", "seeds": 2, "word": "unresolved", "relative": r}
    (tmp_path / "results" / "table" / "verdicts.json").write_text(json.dumps(verdicts))
    mod.write_page(list(rel))
    page = (tmp_path / "results" / "diagnose.md").read_text()
    line = next(x for x in page.splitlines() if x.startswith("| model skill |"))
    assert "2: -0.15 (a, b)" in line and "| 3: -0.133 |" in line  # (0.2 + 0.4 − 1) / 3, not −1.27e6
    assert "without e: flagged rows do worse by 0.45" in line  # the diverging row is still the one set aside
    assert "| e | no reason against |" in page and "| -3.8e+06 |" in page  # the row's own value stays as measured


def test_policy_on_demos_rebuilds_the_trained_policy_from_its_resume_file(tmp_path, monkeypatch):
    """recipes/analysis/policy_on_demos.py: the policy read back from a finished resume file gives the trained
    policy's actions exactly (standardization and the tanh box included), and the newest finished file wins."""
    from tensordict import TensorDict

    from torchrl_ccil.suite.experiment.policy import make_policy

    mod = load_recipe("analysis/policy_on_demos")
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    bc = tmp_path / "runs" / "table" / "t" / "bc"
    bc.mkdir(parents=True)
    torch.manual_seed(0)
    box = (torch.tensor([-2.0, -1.0]), torch.tensor([2.0, 3.0]))
    trained = make_policy(torch.randn(3), torch.rand(3) + 0.5, box, [16, 16], "tanh")
    stale = make_policy(torch.zeros(3), torch.ones(3), box, [16, 16], "tanh")
    torch.save({"policy": stale.state_dict(), "done": True}, bc / "t_s40_ccil_16x16_old.pt")
    torch.save({"policy": trained.state_dict(), "done": False}, bc / "t_s40_ccil_16x16_running.pt")
    time.sleep(0.01)
    torch.save({"policy": trained.state_dict(), "done": True}, bc / "t_s40_ccil_16x16_new.pt")
    os.utime(bc / "t_s40_ccil_16x16_old.pt", (1, 1))  # older than the others
    got = mod.policy_of("t", 40, "ccil", [16, 16])
    x = TensorDict(observation=torch.randn(64, 3) * 3, batch_size=[64])
    assert torch.equal(got(x.clone())["action"], trained(x.clone())["action"])
    assert mod.policy_of("t", 41, "ccil", [16, 16]) is None
    clipped = make_policy(torch.randn(3), torch.rand(3) + 0.5, box, [16, 16], "tanh", obs_clip=0.5)  # not a buffer
    torch.save({"policy": clipped.state_dict(), "done": True}, bc / "t_s42_ccil_16x16_c.pt")
    got = mod.policy_of("t", 42, "ccil", [16, 16], obs_clip=0.5)
    assert torch.equal(got(x.clone())["action"], clipped(x.clone())["action"])


def test_policy_on_demos_keeps_a_row_measured_elsewhere_only_while_it_is_that_cells():
    """A cell whose policy is on another machine keeps its earlier row; a re-run cell (other width or another
    headline return) does not, so a new seed's measurement never erases the old seeds' nor keeps a stale one."""
    mod = load_recipe("analysis/policy_on_demos")
    old = {"seed": 40, "method": "ccil", "width": [256, 256], "return": -2069.4, "rms_on_demos": 0.015}
    earlier = {(40, "ccil"): old}
    cell = {"seed": 40, "method": "ccil", "bc": {"hidden": [256, 256]}, "eval": {"0.01": {"return_mean": -2069.41}}}
    assert mod.kept_row(earlier, cell, "0.01") is old
    assert mod.kept_row(earlier, cell, None) is old
    assert mod.kept_row(earlier, {**cell, "seed": 41}, "0.01") is None
    assert mod.kept_row(earlier, {**cell, "bc": {"hidden": [64, 64]}}, "0.01") is None
    assert mod.kept_row(earlier, {**cell, "eval": {"0.01": {"return_mean": -2100.0}}}, "0.01") is None


def test_campaign_until_starts_only_what_its_price_says_will_finish(summarize, monkeypatch):
    """`campaign.py --until`: a machine given back at a known time loses a fit still running, so a run priced past
    the time waits, and its cells that need no model go alone where they fit (priced as the cost table prices)."""
    campaign = load_recipe("table/campaign")
    monkeypatch.setattr(campaign, "ROOT", summarize.ROOT)
    timed_hopper_cells(summarize.HERE)
    run = ["bc", "noisebc", "ccil", "ccil-states"]
    # bc 20 s (its later seed), ccil 1000 s (its one seed), noisebc and ccil-states the row's later mean (20 s)
    assert campaign.fitting("hopper", 42, run, 1100.0, "table", summarize) == (run, "", 1060.0)
    methods, why, seconds = campaign.fitting("hopper", 42, run, 500.0, "table", summarize)
    assert methods == ["bc", "noisebc"] and seconds == 40.0
    assert why == "ccil ccil-states wait: priced 18 min, 8 min left"
    assert campaign.fitting("hopper", 42, run, 30.0, "table", summarize)[:2] == ([], "waits: priced 18 min, 0 min left")
    # a row whose fits run apart (--prefit): a seed without a fit pays one more, a seed with one does not
    campaign.record_prefit("hopper", 40, 3600.0, "cmd")
    assert campaign.fitting("hopper", 42, ["ccil"], 1e9, "table", summarize)[2] == 1000.0 + 3600.0
    assert campaign.fitting("hopper", 42, ["bc"], 1e9, "table", summarize)[2] == 20.0
    campaign.record_prefit("hopper", 42, 3000.0, "cmd")
    assert campaign.fitting("hopper", 42, ["ccil"], 1e9, "table", summarize)[2] == 1000.0
    assert campaign.parse_until("2026-12-25T05:00") == datetime.datetime(2026, 12, 25, 5, 0).timestamp()
    assert 0 < campaign.parse_until("05:00") - time.time() <= 86400  # the next 05:00
    with pytest.raises(argparse.ArgumentTypeError, match="give HH:MM"):
        campaign.parse_until("25:99")


def test_a_return_panel_goes_symlog_only_where_returns_span_orders_of_magnitude(summarize):
    """drone-gate: BC's returns reach −1e7 after the gate where the expert's is −4,522, and on a linear axis every
    other policy was one flat line at zero; a row whose returns stay within 100× of the expert's keeps its axis."""
    assert summarize.symlog_scale([-4600.0, -5100.0, -1.0e7], -4522.0) == 4522.0
    assert summarize.symlog_scale([-2000.0, -150.0, -2300.0], -150.0) is None
    assert summarize.symlog_scale([-1.0, -2.0, -3.0, -1.0e6], None) == 2.5  # no expert: the median |return|
    assert summarize.symlog_scale([float("nan")], None) is None


def test_a_seed_fitted_inside_its_cells_prices_the_later_fits_without_the_prefit_record(summarize, monkeypatch):
    """button-press-topdown: seed 40's model was fitted apart (`--prefit`, 82 min), seed 41's inside its CCIL cell
    (7 min, early stopping): priced by seed 41's cell, a later seed's fit is already in the price."""
    campaign = load_recipe("table/campaign")
    monkeypatch.setattr(campaign, "ROOT", summarize.ROOT)
    timed_hopper_cells(summarize.HERE)  # seed 40: bc 10 s, ccil 1000 s; seed 41: bc 20 s
    campaign.record_prefit("hopper", 40, 3600.0, "cmd")
    assert campaign.fitting("hopper", 42, ["ccil"], 1e9, "table", summarize)[2] == 1000.0 + 3600.0
    write_cell(summarize.HERE, "hopper", 41, "ccil", {"0.0": 1.0})
    path = summarize.HERE / "hopper" / "cells" / "hopper_s41_ccil.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"cpu_seconds": 500.0}))  # its fit inside
    assert campaign.fitting("hopper", 42, ["ccil"], 1e9, "table", summarize)[2] == 500.0
    row = summarize.row_price("hopper", summarize.summarize_task("hopper"), {}, "table")
    assert row.fit == 0.0 and "prefit" not in row.source
