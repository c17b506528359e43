"""Train a MuJoCo locomotion or DeepMind Control expert with TorchRL's SAC, resumable across sessions.

    python recipes/train_expert.py --task halfcheetah                  # trains, checkpoints, resumes by default
    python recipes/train_expert.py --task ant --total-frames 1000000
    python recipes/train_expert.py --task halfcheetah --eval-only      # 10 noise-free episodes of the saved expert
    python recipes/train_expert.py --task ant --reselect               # saved expert vs latest checkpoint, 20 episodes

TorchRL pieces: ``GymEnv`` + ``Collector`` (exploration with the stochastic actor),
``TensorDictReplayBuffer`` over ``LazyTensorStorage``, ``SACLoss`` + ``SoftUpdate``,
``CSVLogger``. The expert is the deterministic policy ``tanh(loc)``; its trunk
``state_dict`` is written to ``torchrl_ccil/suite/experts/weights/<task>.pt`` whenever the
selection evaluation improves (selection episodes use seeds 10_000+, never the seeds of
the reported evaluation, which ``--eval-only`` runs on seeds 0..9). Five selection episodes
are noisy on tasks that can fall (Ant); ``--reselect`` compares the saved expert with the
latest checkpoint (or any ``--candidates``, e.g. earlier checkpoints from git history) on
``reselect_episodes`` further selection episodes (seeds 20,000+) and keeps the best.

Checkpoints (networks, optimizers, alpha, frame count, RNG states) go to
``runs/experts/<task>/checkpoint.pt`` every ``checkpoint_every`` frames and at least every
``checkpoint_seconds`` (on this machine a DMC run makes 5-10 frames/s beside the results campaign, so 25k frames
are over an hour of work), with the CSV logs (resume state, ignored by git); the learning curve and the config go
to ``results/experts/<task>/``. The replay buffer is kept beside each checkpoint (``runs/experts/<task>/buffer``,
TorchRL's ``rb.dumps``, which writes the storage's whole capacity: 134 MB for finger-spin at ``buffer_size``
1M), so a resume updates at once from the same transitions; without it (``--no-save-buffer``, or a checkpoint of
older code) the buffer is refilled with ``refill_frames`` frames of the current policy before updates restart.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer  # noqa: E402
from torchrl.envs import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.objectives import SACLoss, SoftUpdate  # noqa: E402
from torchrl.record.loggers import CSVLogger  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from torchrl_ccil.dynamics import flush_denormals  # noqa: E402
from torchrl_ccil.suite import make_env, task_spec  # noqa: E402
from torchrl_ccil.suite.experts.sac import (  # noqa: E402
    DeterministicTanhPolicy,
    actor_backbone,
    load_expert_file,
    make_qvalue,
    make_sac_actor,
)

ROOT = Path(__file__).resolve().parents[1]


# ============================================================================ config
@dataclass
class Config:
    task: Literal["hopper", "walker2d", "halfcheetah", "ant", "dmc-cartpole-swingup", "dmc-reacher-easy",
                  "dmc-finger-spin", "dmc-walker-walk"] = "halfcheetah"
    """a MuJoCo locomotion or DeepMind Control task of the suite"""
    seed: int = 0
    total_frames: int = 1_000_000
    init_random_frames: int = 10_000
    """uniformly random frames before the first update (a fresh run only)"""
    refill_frames: int = 10_000
    """after a resume: frames of the current policy collected before updates restart"""
    frames_per_batch: int = 1000
    utd_ratio: float = 1.0
    """gradient updates per collected frame"""
    batch_size: int = 256
    buffer_size: int = 1_000_000
    hidden_sizes: tuple[int, ...] = (256, 256)
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    eval_every: int = 25_000
    """frames between selection evaluations (seeds 10,000+, never the reported 0..9)"""
    eval_episodes: int = 5
    checkpoint_every: int = 25_000
    checkpoint_seconds: float = 600.0
    """also checkpoint when this long has passed since the last one: a kill loses at most this much training"""
    save_buffer: bool = True
    """keep the replay buffer beside each checkpoint (``<run_dir>/buffer``), so a resumed run updates at once from
    the same transitions instead of refilling ``refill_frames`` with the current policy"""
    run_dir: str = ""
    """resume state and logs (ignored by git); default: runs/experts/<task>"""
    results_dir: str = ""
    """the committed learning curve (curve.csv/png) and config; default: results/experts/<task>"""
    weights_out: str = ""
    """the shipped expert; default: torchrl_ccil/suite/experts/weights/<task>.pt"""
    resume: bool = True
    eval_only: bool = False
    """only evaluate the saved expert over 10 noise-free episodes (seeds 0..9)"""
    reselect: bool = False
    """compare the saved expert with checkpoints on further selection episodes and keep the best"""
    reselect_episodes: int = 20
    rebaseline: bool = False
    """on resume, re-measure the saved expert on ``eval_episodes`` fresh selection episodes (seeds 20,000+) and use
    that as the bar to beat: after raising ``eval_episodes``, a lucky best from fewer episodes never blocks a
    better checkpoint"""
    candidates: tuple[str, ...] = ()
    """checkpoint files for --reselect; default: the run's checkpoint.pt"""
    threads: int = 1
    progress: bool = sys.stderr.isatty()
    """progress bar (default: on a terminal)"""


def parse_config(argv=None) -> Config:
    cfg = tyro.cli(Config, args=argv, description=__doc__)
    cfg.run_dir = cfg.run_dir or str(ROOT / "runs" / "experts" / cfg.task)
    cfg.results_dir = cfg.results_dir or str(ROOT / "results" / "experts" / cfg.task)
    cfg.weights_out = cfg.weights_out or str(ROOT / "torchrl_ccil" / "experts" / "weights" / f"{cfg.task}.pt")
    return cfg


def evaluate_policy(policy, task: str, episodes: int, first_seed: int) -> np.ndarray:
    """Returns of ``episodes`` noise-free episodes, env seeds first_seed, first_seed+1, ..."""
    returns = []
    for k in range(episodes):
        env = make_env(task, seed=first_seed + k)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            ro = env.rollout(task_spec(task).max_steps, policy=policy)
        returns.append(ro["next", "reward"].sum().item())
        env.close()
    return np.asarray(returns)


def plot_curve(curve_path: Path, task: str) -> None:
    """``curve.png`` beside ``curve.csv``: selection return (± std over its episodes) vs frames."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plots are optional (the recipes extra)
        return
    rows = np.atleast_2d(np.genfromtxt(curve_path, delimiter=",", skip_header=1))
    if rows.size == 0:
        return
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.errorbar(rows[:, 0], rows[:, 2], yerr=rows[:, 3], marker="o", ms=3, capsize=2, label="deterministic policy")
    ax.plot(rows[:, 0], rows[:, 4], "--", alpha=0.7, label="training episodes (stochastic)")
    ax.set_xlabel("environment frames")
    ax.set_ylabel("return")
    ax.set_title(f"SAC {task}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(curve_path.with_suffix(".png"), dpi=120)
    plt.close(fig)


@flush_denormals()  # subnormal weights slow CPU training several-fold (torchrl_ccil/dynamics/denormals.py)
def main(cfg: Config) -> None:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    run_dir, results_dir, weights_out = Path(cfg.run_dir), Path(cfg.results_dir), Path(cfg.weights_out)
    run_dir.mkdir(parents=True, exist_ok=True)
    results_dir.mkdir(parents=True, exist_ok=True)
    weights_out.parent.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ env, networks, loss
    probe = make_env(cfg.task, seed=cfg.seed)
    obs_dim = probe.observation_spec["observation"].shape[-1]
    act_spec = probe.full_action_spec["action"]
    act_dim = act_spec.shape[-1]
    low, high = act_spec.space.low, act_spec.space.high
    probe.close()
    actor = make_sac_actor(obs_dim, act_dim, cfg.hidden_sizes, low, high)
    qvalue = make_qvalue(obs_dim, act_dim, cfg.hidden_sizes)
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, loss_function="l2", delay_qvalue=True, alpha_init=1.0,
                   action_spec=act_spec)
    loss.make_value_estimator(gamma=cfg.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.tau)
    # fused Adam: one kernel per parameter group instead of ~10 ops per tensor; 1.07x / 1.11x faster updates
    # on this CPU at 1 / 2 threads (`python benchmarks/sac_update_speed.py`, benchmarks/RESULTS.md).
    # Same state_dict layout, so old checkpoints resume.
    opt_actor = torch.optim.Adam(list(loss.actor_network_params.flatten_keys().values()), lr=cfg.lr, fused=True)
    opt_critic = torch.optim.Adam(list(loss.qvalue_network_params.flatten_keys().values()), lr=cfg.lr, fused=True)
    opt_alpha = torch.optim.Adam([loss.log_alpha], lr=cfg.lr)

    policy = DeterministicTanhPolicy(actor_backbone(actor), act_dim, low, high)  # shares the actor's weights

    def save_expert(meta: dict) -> None:
        tmp = weights_out.with_suffix(".tmp")
        torch.save({"policy": policy.state_dict(),
                    "meta": {"obs_dim": obs_dim, "act_dim": act_dim, "out_features": 2 * act_dim,
                             "hidden_sizes": list(cfg.hidden_sizes), "source": "SAC (recipes/train_expert.py)",
                             **meta}},
                   tmp)
        tmp.replace(weights_out)

    if cfg.eval_only:
        expert = load_expert_file(weights_out)
        meta = torch.load(weights_out, weights_only=True)["meta"]
        rets = evaluate_policy(expert, cfg.task, 10, first_seed=0)
        print(json.dumps({"task": cfg.task, "frames": meta.get("frames"), "return_mean": float(rets.mean()),
                          "return_std": float(rets.std()), "returns": rets.round(1).tolist()}))
        return

    if cfg.reselect:
        # every candidate on the same fresh selection seeds (20,000+), disjoint from the reported 0..9
        seeds0, n = 20_000, cfg.reselect_episodes
        best_name = f"saved ({torch.load(weights_out, weights_only=True)['meta'].get('frames')} frames)"
        scores = {best_name: evaluate_policy(load_expert_file(weights_out), cfg.task, n, seeds0)}
        for path in cfg.candidates or (str(run_dir / "checkpoint.pt"),):
            ck = torch.load(path, weights_only=True)
            loss.load_state_dict(ck["loss"])  # the actor (and `policy`, which shares its weights) now holds it
            name = f"{path} ({ck['frames']} frames)"
            scores[name] = evaluate_policy(actor, cfg.task, n, seeds0)
            print(f"{name}: {scores[name].mean():.1f} ± {scores[name].std():.1f}", flush=True)
            if scores[name].mean() > scores[best_name].mean():
                best_name = name
                save_expert({"frames": ck["frames"], "selection_return": float(scores[name].mean()), "task": cfg.task,
                             "selection": f"--reselect: {n} episodes, seeds {seeds0}+"})
        print(json.dumps({"kept": best_name, **{k: [round(float(v.mean()), 1), round(float(v.std()), 1)]
                                               for k, v in scores.items()}}))
        return

    # ------------------------------------------------------------------ resume
    (results_dir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))  # training runs only
    ckpt_path = run_dir / "checkpoint.pt"
    frames, best, updates = 0, -float("inf"), 0
    if cfg.resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=True)
        loss.load_state_dict(ck["loss"])
        for opt, k in ((opt_actor, "opt_actor"), (opt_critic, "opt_critic"), (opt_alpha, "opt_alpha")):
            opt.load_state_dict(ck[k])
        frames, best, updates = ck["frames"], ck["best"], ck["updates"]
        torch.set_rng_state(ck["torch_rng"])
        print(f"resumed from {ckpt_path} at {frames} frames (best selection return {best:.1f})", flush=True)
        if cfg.rebaseline and weights_out.exists():
            saved = evaluate_policy(load_expert_file(weights_out), cfg.task, cfg.eval_episodes, 20_000)
            best = float(saved.mean())
            print(f"rebaselined: the saved expert scores {best:.1f} ± {float(saved.std()):.1f} on "
                  f"{cfg.eval_episodes} fresh selection episodes; checkpoints must beat that", flush=True)
    if frames >= cfg.total_frames:
        print(f"already trained for {frames} frames; nothing to do")
        return

    buffer_dir = run_dir / "buffer"

    def save_checkpoint() -> None:
        if cfg.save_buffer:  # the buffer first, named by its frame count: a kill between the two leaves a pair that
            # does not match, and the resume then refills instead of reading a buffer of another moment
            tmp_buf = run_dir / "buffer.tmp"
            shutil.rmtree(tmp_buf, ignore_errors=True)
            rb.dumps(tmp_buf)
            (tmp_buf / "frames.json").write_text(json.dumps({"frames": frames}))
            shutil.rmtree(buffer_dir, ignore_errors=True)
            tmp_buf.rename(buffer_dir)
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"loss": loss.state_dict(), "opt_actor": opt_actor.state_dict(),
                    "opt_critic": opt_critic.state_dict(),
                    "opt_alpha": opt_alpha.state_dict(), "frames": frames, "best": best, "updates": updates,
                    "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(ckpt_path)

    # ------------------------------------------------------------------ collection
    resumed = frames > 0
    warmup = cfg.refill_frames if resumed else cfg.init_random_frames
    collector = Collector(
        lambda: make_env(cfg.task, seed=cfg.seed * 1000 + frames),  # a fresh env stream per (re)start
        policy=actor,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.total_frames - frames,
        init_random_frames=0 if resumed else cfg.init_random_frames,
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)
    if resumed and (buffer_dir / "frames.json").exists():
        if json.loads((buffer_dir / "frames.json").read_text())["frames"] == frames:
            rb.loads(buffer_dir)
            warmup = 0
            print(f"replay buffer restored ({len(rb)} transitions): no refill", flush=True)
        else:
            print("the kept replay buffer is not the checkpoint's: refilling", flush=True)
    logger = CSVLogger(exp_name="sac", log_dir=str(run_dir / "logs"))
    curve_path = results_dir / "curve.csv"
    if not curve_path.exists():
        curve_path.write_text("frames,updates,selection_return_mean,selection_return_std,train_episode_return,alpha,fps\n")
    bar = tqdm(total=cfg.total_frames, initial=frames, disable=not cfg.progress, desc=f"SAC {cfg.task}")
    collected_here, t0, next_eval = 0, time.perf_counter(), (frames // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (frames // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    last_ckpt = time.monotonic()
    ep_returns: list[float] = []
    for batch in collector:
        n = batch.numel()
        frames += n
        collected_here += n
        bar.update(n)
        rb.extend(batch.reshape(-1).exclude("collector"))
        done = batch["next", "done"].reshape(-1)
        if done.any():
            ep_returns += batch["next", "episode_reward"].reshape(-1)[done].tolist()
        if collected_here >= warmup:
            for _ in range(int(n * cfg.utd_ratio)):
                out = loss(rb.sample())
                total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
                opt_actor.zero_grad(), opt_critic.zero_grad(), opt_alpha.zero_grad()
                total.backward()
                opt_actor.step(), opt_critic.step(), opt_alpha.step()
                target_updater.step()
                updates += 1
        collector.update_policy_weights_()
        fps = collected_here / (time.perf_counter() - t0)
        if frames >= next_eval or frames >= cfg.total_frames:
            next_eval += cfg.eval_every
            rets = evaluate_policy(actor, cfg.task, cfg.eval_episodes, first_seed=10_000 + frames)
            train_ret = float(np.mean(ep_returns[-10:])) if ep_returns else float("nan")
            alpha = loss.log_alpha.exp().item()
            with curve_path.open("a") as f:
                f.write(f"{frames},{updates},{rets.mean():.2f},{rets.std():.2f},{train_ret:.2f},{alpha:.4f},{fps:.1f}\n")
            scalars = (("selection_return", rets.mean()), ("train_return", train_ret), ("alpha", alpha), ("fps", fps))
            for k, v in scalars:
                logger.log_scalar(k, float(v), step=frames)
            if rets.mean() > best:
                best = float(rets.mean())
                save_expert({"frames": frames, "selection_return": best, "task": cfg.task})
            plot_curve(curve_path, cfg.task)
            bar.write(f"{frames:>8} frames  selection return {rets.mean():8.1f} ± {rets.std():6.1f}  "
                      f"train {train_ret:8.1f}  alpha {alpha:.3f}  {fps:.0f} fps")
        if frames >= next_ckpt or frames >= cfg.total_frames or time.monotonic() - last_ckpt >= cfg.checkpoint_seconds:
            next_ckpt = (frames // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            save_checkpoint()
            last_ckpt = time.monotonic()
    collector.shutdown()
    bar.close()
    save_checkpoint()
    print(f"done: {frames} frames, best selection return {best:.1f}, weights in {weights_out}")


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
