"""Regenerate one task's expert demonstrations and report them (results/experts/<task>.json).

    python recipes/collect_demos.py --task coffee-pull
    python recipes/collect_demos.py --task hopper                  # the paper's D4RL subset (pickle, opted in here)
    python recipes/collect_demos.py --task halfcheetah --refresh
    python recipes/collect_demos.py --all                          # every task whose expert is available

For each task: ``load_demos`` (Collector + cache, or the reference subset), the dataset's
size and per-episode returns/success, and the expert's own evaluation over 10 noise-free
episodes (env seeds 0..9, ``torchrl_ccil.suite.evaluation.evaluate``). ``results/experts.md``
is rebuilt from every JSON present.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
import tyro  # noqa: E402

from torchrl_ccil.suite import (  # noqa: E402
    TASKS,
    load_demos,  # noqa: E402
    reference_tasks,  # noqa: E402
    task_spec,
)
from torchrl_ccil.suite.envs import METAWORLD  # noqa: E402
from torchrl_ccil.suite.envs.drone import DRONE_TASKS  # noqa: E402
from torchrl_ccil.suite.evaluation import evaluate  # noqa: E402
from torchrl_ccil.suite.experts import NEURAL_EXPERTS, expert_weights_path, make_expert  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "experts"
# the paper's expert returns (Table 1; reference-facts §5)
PAPER_EXPERT = {"hopper": 3234.30, "walker2d": 4592.30, "ant": 3879.70, "halfcheetah": 12135.00, "coffee-pull": 4409.95,
                "button-press-topdown": 3895.82, "coffee-push": 4488.29, "drawer-close": 4329.34}
ORDER = ["pendulum", "pendulum-wall", *NEURAL_EXPERTS, *METAWORLD, "f1tenth", *DRONE_TASKS,
         "dmc-cartpole-swingup", "dmc-reacher-easy", "dmc-finger-spin", "dmc-walker-walk"]


@dataclass
class Config:
    task: str = "coffee-pull"
    """one of the suite's tasks"""
    all: bool = False
    """every task whose expert is available (ignores --task)"""
    num_trajectories: int = 0
    """0: the paper's Table 4 count"""
    seed: int = 0
    eval_episodes: int = 10
    refresh: bool = False
    """recollect even if the cache holds these demonstrations"""


def parse_args(argv=None) -> Config:
    cfg = tyro.cli(Config, args=argv, description=__doc__)
    if cfg.task not in TASKS:
        raise SystemExit(f"unknown task {cfg.task!r}; tasks: {', '.join(TASKS)}")
    return cfg


def report(task: str, args: Config) -> dict:
    t0 = time.perf_counter()
    rb = load_demos(task, args.num_trajectories or None, seed=args.seed, allow_pickle=True, refresh=args.refresh)
    td = rb.storage[:]
    collect_s = time.perf_counter() - t0
    episode = td["episode"].reshape(-1)
    ids, inverse = episode.unique(return_inverse=True)
    n_ep = ids.numel()
    row = {
        "task": task,
        "description": task_spec(task).description,
        "source": ("the paper's D4RL expert-v2 subset" if task in reference_tasks(by_default=True)
                   else "Collector + make_expert"),
        "trajectories": n_ep,
        "transitions": td.batch_size[0],
        "collect_or_load_s": round(collect_s, 1),
        "command": f"python recipes/collect_demos.py --task {task}",
    }
    reward = td["next", "reward"].reshape(td.batch_size[0], -1).sum(-1)
    if reward.abs().sum() > 0:  # the reference pickles carry no rewards
        ep_ret = torch.zeros(n_ep).index_add_(0, inverse, reward)
        row.update(data_return_mean=ep_ret.mean().item(), data_return_std=ep_ret.std(unbiased=False).item())
    if ("next", "success") in td.keys(True):
        succ = torch.zeros(n_ep).index_add_(0, inverse, td["next", "success"].reshape(-1).float()) > 0
        row["data_success_rate"] = succ.float().mean().item()
    expert = make_expert(task)
    res = evaluate(expert, task, episodes=args.eval_episodes, seed=0)
    row["expert_eval"] = res.to_dict()
    if expert_weights_path(task).exists():  # a trained or distilled network (SAC, BC), shipped with the package
        row["expert_weights"] = str(expert_weights_path(task).relative_to(ROOT))
        row["expert_source"] = torch.load(expert_weights_path(task), weights_only=True)["meta"].get("source")
    row["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    return row


NOTES = """
## Notes and choices

- **Hopper, Walker2d**: the demonstrations are the paper's exact D4RL subsets (no rewards stored, so the
  demo return column is empty; the paper's expert returns are in the last column). `make_expert` for them
  is BC distilled from the subsets (`recipes/distill_expert.py`, 256×256, 30k steps, seed 0), evaluated in
  Gymnasium `-v4`: Hopper 3440 ± 429, Walker2d 3764 ± 1738 (7 of 10 episodes at ~4900, 3 falls). It is
  only used to regenerate extra demonstrations, never as the paper's data.
- **HalfCheetah, Ant**: SAC experts trained by `recipes/train_expert.py` (TorchRL `SACLoss`, `Collector`,
  replay buffer, UTD 1, batch 256, 256×256; checkpoints in `runs/experts/<task>/` (not committed), resumable across
  sessions; learning curves `results/experts/<task>/curve.csv` / `curve.png`). HalfCheetah: 150k frames
  (about 1.3 h of one core at 30–40 frames/s), `python recipes/train_expert.py --task halfcheetah
  --eval-only` gives 6652 ± 85 over 10 noise-free episodes (seeds 0..9; target ≥ 6000; the paper's
  D4RL expert: 12135). The weights kept are the best selection evaluation (seeds 10,000+, never 0..9).
  Ant: 725k frames over two sessions (225k at 50 frames/s on one core, 1.25 h; then 500k at 68 frames/s
  on two cores with fused Adam, 2 h; the resume refills the replay buffer with 10k policy frames). The
  deterministic policy stood still (~900) until ~350k frames, then learned to walk (2049 at 400k, 4193 at
  500k; `results/experts/ant/curve.png`). Its five-episode selection scores swing with occasional falls, so the
  kept weights were re-selected with `python recipes/train_expert.py --task ant --reselect
  --candidates <checkpoints at 500k, 600k, 675k, 700k from git history>` on 20 further selection
  episodes (seeds 20,000+): the 675k policy, 5176 ± 73 (725k: 5107 ± 1090). `--eval-only` gives
  5029 ± 318 over 10 noise-free episodes (seeds 0..9; target ≥ 3000; the paper's D4RL expert: 3880). The
  table's expert column runs the 10 episodes in one `SerialEnv` (`evaluation.evaluate`, sub-envs seeded
  0..9), whose first episodes start from other states of the same seeds: 5047 ± 577 (HalfCheetah 6640 ± 64).
- **MetaWorld**: MT1 with the goal observable, 500 steps, no stop on success; scripted v3 policies. The
  demos use env seed 0 (one env, 50 consecutive episodes); the expert evaluation uses 10 envs seeded 0..9.
  Success = `info["success"]` at any step.
- **F1TENTH** (re-implemented, `torchrl_ccil/suite/envs/f1tenth.py`): faithful to f1tenth_gym as the authors ran
  it: RK4 single-track model with default parameters, 2-step steering delay, low-level PID, action repeat 5,
  1080-beam ray-marched LiDAR with the per-reset noise sequence, iTTC collision with the half-wheelbase
  box, the 62-dim observation, 800 steps, the start sampler (seeded here). Fixed or chosen: the reward's
  dead skid/collision terms are kept dead by default (`fixed_reward=True` enables them); the observed speed
  is the raw v everywhere (the authors' training data had v·cos β); no lap counting (two laps take 82 s >
  40 s). Pure pursuit with the original defaults (lookahead 1.0, kp 1.1) at 4 m/s: 100 % success and
  return 3153.1 ± 0.9 over 100 random starts (the authors' `f1.pkl`: 3153.4), checked by
  `tests/test_f1tenth.py` (R1–R4). `load_demos("f1tenth", source="reference", allow_pickle=True)` gives
  the authors' single demonstration.
- **Drone** (re-implemented in MuJoCo, `torchrl_ccil/suite/envs/drone.py`, model `envs/assets/cf2x.xml`):
  cf2x constants, 240 Hz physics and control, thrust kf·rpm² per rotor, the original's yaw mixing and
  Bullet's default base damping through `xfrc_applied`; no drone–ground contact; the gate as static geoms
  (the original's cubes are dynamic); the 20-dim state observation; raw unclipped RPM actions. Choices:
  hover goal z = 0.7 (the commit CCIL's setup.py pins; its CCIL branch uses 1.0); the PID state resets each
  episode (the original never resets it); demos record the clean PID action and execute it + 0.1·N(0, 1)
  RPM, 50 trajectories per task (the authors' configs; Table 4 says 5000, any count on request). Success
  (none in the original): hover within 5 cm of the goal for the last second; circle mean tracking error
  < 5 cm after the first second; gate crossing y = −1 inside the opening without touching it. Checked by
  `tests/test_drone.py` (D1–D3). The circle expert's tracking error peaks at ≈ 5 cm (a PID with zero
  target velocity lags the moving via point), above the facts' suggested 2 cm tolerance.
- **DeepMind Control** (`torchrl_ccil/suite/envs/dmc.py`: TorchRL `DMControlEnv`, observations concatenated into one
  float32 `observation` by `CatTensors`, 1000 steps): SAC experts from `recipes/train_expert.py`, as for
  HalfCheetah; 10 demonstrations per task (few enough that BC suffers). Cartpole swingup: 200k frames at
  35–56 frames/s over two sessions (`results/experts/dmc-cartpole-swingup/curve.png`); the kept weights are the
  best selection evaluation (150k frames, 861.0), `--eval-only` gives 860.9 ± 0.4 over 10 noise-free episodes
  (target ≥ 800). Reacher easy (target ≥ 900): a first run's best selection at 175k frames (980 on 5 episodes)
  gave only 873.6 ± 291 over 10 noise-free episodes and `--reselect` 919.5 ± 213.5 over 20 fresh ones (its 300k
  checkpoint: 824.0 ± 344.9): in 10–20 % of episodes the deterministic policy came to rest 6.5–13 cm from the
  target's centre, beyond the 6 cm (target + fingertip radii) inside which the reward is 1, or spun the unbounded
  shoulder angle out of the range it trained on (measured on 40 episodes: 7 failures); its checkpoints were lost
  with a session's `runs/`. A second run (seed 1, selection on 20 episodes per evaluation instead of 5, so a
  lucky 5-episode best cannot block a better checkpoint: `python recipes/train_expert.py --task dmc-reacher-easy
  --seed 1 --total-frames 400000 --eval-episodes 20 --weights-out runs/experts/dmc-reacher-easy/expert.pt`, 6–27
  frames/s beside the campaign over several sessions, `results/experts/dmc-reacher-easy/curve.csv`): selection 94 /
  363 / 501 / 396 / 782 / 778 / 886 / 955 at 25k … 200k frames (bimodal: an episode reaches the target or not;
  ± 296 at 175k, ± 76 at 200k). At 175k `--eval-only` gave 872.3 ± 291.7 (nine episodes 904–987, one 0), so
  training went on; the kept weights are the 200k selection best (954.9 ± 76.1 on 20 episodes), `--eval-only`
  gives 960.9 ± 24.3 over the 10 reported episodes (911–987; the demonstrations' own 10 episodes, one batched
  env: 980.0 ± 12.0, all on the target at the end), so training stopped there and the weights ship.
  Finger spin: 311k frames at 4–9 frames/s beside the results campaign
  (`results/experts/dmc-finger-spin/curve.png`); the kept weights are the best selection evaluation (300k frames,
  810.6 ± 19.4 on 5 episodes), `--eval-only` gives 819.3 ± 12.5 over 10 noise-free episodes (target ≥ 800; the
  demonstrations' own 10 episodes: 813.9 ± 19.6), so training stopped there and the weights ship. Finger spin
  reports return only: its reward event (spinner above 15 rad/s) is held on 75–88 % of the expert's last 100
  steps and on all of them in none of its 10 episodes, so "held to the end" is no threshold for this task.
  Walker walk (500k frames planned) is not trained yet: no run of it is in progress; until its weights ship
  `make_expert` says it is missing.
- Env speed (`benchmarks/RESULTS.md`): batched over 100 episodes, a 100-episode evaluation takes ≈ 17 s
  (racing) and ≈ 9 s (drone) on this machine.
"""


def write_table() -> None:
    rows = [json.loads(p.read_text()) for p in OUT.glob("*.json")]
    rows.sort(key=lambda r: ORDER.index(r["task"]) if r["task"] in ORDER else len(ORDER))
    lines = [
        "# Expert policies and demonstrations",
        "",
        "Produced by `python recipes/collect_demos.py --task <task>` (one JSON per task in `results/experts/`);",
        "the expert is evaluated noise-free over 10 episodes (env seeds 0..9), mean ± std of returns.",
        "Demonstrations are regenerated from the committed experts, never committed.",
        "",
        "| task | source of the demos | trajectories | transitions | demo return | demo success "
        "| expert return (10 ep.) | expert success | paper's expert |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ev = r["expert_eval"]
        demo_ret = (f"{r['data_return_mean']:.1f} ± {r['data_return_std']:.1f}" if "data_return_mean" in r
                    else "(no rewards stored)")
        demo_succ = f"{100 * r['data_success_rate']:.0f} %" if "data_success_rate" in r else "–"
        succ = f"{100 * ev['success_rate']:.0f} %" if ev.get("success_rate") is not None else "–"
        src = r["source"] + (f"; expert: {r['expert_source']}" if r.get("expert_source") else "")
        lines.append(f"| {r['task']} | {src} | {r['trajectories']} | {r['transitions']} | {demo_ret} | {demo_succ} | "
                     f"{ev['return_mean']:.1f} ± {ev['return_std']:.1f} | {succ} | "
                     f"{PAPER_EXPERT.get(r['task'], '–')} |")
    (ROOT / "results" / "experts.md").write_text("\n".join(lines) + "\n" + NOTES)


def main(args: Config) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    tasks = ORDER if args.all else [args.task]
    for task in tasks:
        if task in NEURAL_EXPERTS and not expert_weights_path(task).exists():
            print(f"skip {task}: no expert weights yet (recipes/train_expert.py --task {task})")
            continue
        row = report(task, args)
        (OUT / f"{task}.json").write_text(json.dumps(row, indent=2))
        print(json.dumps(row))
    write_table()


if __name__ == "__main__":
    main(parse_args(sys.argv[1:]))
