"""BC training and evaluation for the recipe: ``BCLoss`` on the methods' rows, resumable bit for bit.

``train_bc`` runs TorchRL's ``BCLoss`` with the ``("ccil", "valid")`` mask key for a fixed budget
(``bc.max_steps`` steps, or ``bc.epochs`` passes over the method's rows), logging its validation loss to a TorchRL
logger, and saves its whole state every ``bc.checkpoint_seconds`` so that a killed run continues where it stopped;
``run_eval`` evaluates a policy at each of the config's disturbance levels.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.objectives import BCLoss

from ...labels.layout import CCIL_MASK_KEY
from ...progress import progress
from ..evaluation import evaluate
from ..report import atomic_write_json
from .config import Config
from .policy import make_policy

__all__ = ["SAMPLE_BLOCK", "BlockSampler", "bc_rows", "gaussian_mean_norm", "rows_buffer", "run_eval", "train_bc"]


def rows_buffer(td: TensorDict, batch_size: int) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(max(td.shape[0], 1)), sampler=RandomSampler(),
                                batch_size=batch_size)
    rb.extend(td)
    return rb


def bc_rows(td: TensorDict) -> TensorDict:
    """The keys BC reads, with the ("ccil", "valid") mask (expert rows: all valid)."""
    valid = td.get(CCIL_MASK_KEY) if CCIL_MASK_KEY in td.keys(True) else torch.ones(td.shape, dtype=torch.bool)
    out = td.select("observation", "action")
    out.set(CCIL_MASK_KEY, valid)
    return out


def gaussian_mean_norm(dim: int) -> float:
    """E‖z‖ for z ~ N(0, I_dim): √2·Γ((d+1)/2)/Γ(d/2)."""
    return math.sqrt(2.0) * math.exp(math.lgamma((dim + 1) / 2) - math.lgamma(dim / 2))


SAMPLE_BLOCK = 64
"""BC batches drawn per replay-buffer call (:class:`BlockSampler`; 1: one ``sample()`` per step)."""


class BlockSampler:
    """One replay buffer's batches, drawn ``block`` at a time: the same batches as one ``rb.sample()`` per step.

    Why by hand: a ``sample()`` call costs about as much as a 64×64 policy's whole step (~1 ms of
    TensorDict and sampler overhead); one call for 64 batches makes BC steps ~10 % faster here
    (64×64 and 256×256). Bit-identical: ``RandomSampler`` draws ``torch.randint`` from the global
    stream, and one draw of ``block × B`` indices equals ``block`` draws of ``B`` (tested), so the
    policies, cells and resume files are those of per-step sampling. :meth:`rng` is the stream as
    per-step sampling would leave it (for checkpoints), :meth:`rewind` restores it at the end.
    """

    def __init__(self, td: TensorDict, batch_size: int, block: int = 64):
        self.rb = rows_buffer(td, batch_size * block)  # its own sample() is one block
        self.block, self.batch = block, batch_size
        self.rows, self.pos, self.before = None, block, None

    def next(self) -> TensorDict:
        if self.pos == self.block:
            self.before = torch.get_rng_state()
            self.rows, self.pos = bc_rows(self.rb.sample()), 0
        self.pos += 1
        return self.rows[(self.pos - 1) * self.batch: self.pos * self.batch]

    def rng(self) -> torch.Tensor:
        """The global RNG state after the batches handed out so far, had each been one ``sample()``."""
        if self.before is None or self.pos == self.block:
            return torch.get_rng_state()
        now = torch.get_rng_state()
        torch.set_rng_state(self.before)
        # the draw of the batches handed out (a checkpoint's rare cost)
        torch.randint(0, len(self.rb), (self.pos * self.batch,))
        state = torch.get_rng_state()
        torch.set_rng_state(now)
        return state

    def rewind(self) -> None:
        torch.set_rng_state(self.rng())
        self.rows, self.pos, self.before = None, self.block, None


def train_bc(cfg: Config, seed, hidden, data, obs_stats, method, logger, noise=None, online=None, resume=None):
    """BCLoss for ``bc.max_steps`` steps (validation loss on ``data["val"]``); returns the policy and its record.

    ``data``: {"train": TensorDict, "val": TensorDict} of bc_rows (``train`` may hold
    ``is_corrective`` for the balanced mix); ``noise(batch, g)`` perturbs sampled
    observations; ``online``: a replay buffer with ``CCILAugment`` appended (ccil-online).
    ``resume``: a file (named by everything the policy depends on) where the training state is saved every
    ``bc.checkpoint_seconds`` and the trained policy at the end: a killed run continues from it bit for bit
    (model, Adam, schedule, every random stream), a finished one is read back without training.
    """
    torch.manual_seed(seed)
    mean, std, box, data_range = obs_stats
    if cfg.bc.constant_dims == "ignore":  # constant to float precision; an infinite std: read as their mean
        std = torch.where(std < 1e-6, torch.full_like(std, math.inf), std)
    if cfg.bc.head == "tanh_data":  # the demonstrations' range, inside the env's box
        box = tuple(d.clamp(box[0], box[1]) for d in data_range)
    policy = make_policy(mean, std, box, hidden, cfg.bc.head, cfg.bc.obs_clip)
    loss_fn = BCLoss(policy, loss_function=None if cfg.bc.loss == "l2" else cfg.bc.loss)  # None: BCLoss's own l2
    loss_fn.loss_mask_key = CCIL_MASK_KEY
    optim = torch.optim.Adam(loss_fn.parameters(), lr=cfg.bc.lr)
    bs = cfg.bc.batch_size
    train = data["train"]
    # the budget: a fixed number of steps, or (bc.epochs) passes over this method's own rows
    total = cfg.bc.max_steps if cfg.bc.epochs == 0 else math.ceil(cfg.bc.epochs * train.shape[0] / bs)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, total) if cfg.bc.schedule == "cosine" else None
    g = torch.Generator().manual_seed(seed)
    blocks = None
    if cfg.bc.balanced and "is_corrective" in train.keys():
        corrective = train["is_corrective"]
        pools = [rows_buffer(bc_rows(train[~corrective]), bs // 2),
                 rows_buffer(bc_rows(train[corrective]), bs - bs // 2)]
    elif online is None:
        blocks = BlockSampler(bc_rows(train), bs, SAMPLE_BLOCK)
    val = data["val"]

    def val_loss() -> float:
        with torch.no_grad():
            err = ((policy(val.select("observation"))["action"] - val["action"]) ** 2).mean(-1)
            mask = val.get(CCIL_MASK_KEY).float()
            return float((err * mask).sum() / mask.sum().clamp_min(1))

    best, best_state, best_step, bad, start = math.inf, None, 0, 0, 0
    transform = online.transform if online is not None else None  # the online labels' own random stream

    def training_state(next_step: int, done: bool = False) -> dict:
        state = {"policy": policy.state_dict(), "step": next_step, "done": done, "best": best, "best_step": best_step,
                 "bad": bad, "best_state": None}
        if not done:  # what the rest of the run draws from (a trained policy is already its best state)
            state |= {"best_state": best_state, "optim": optim.state_dict(),
                      "sched": sched.state_dict() if sched else None,
                      "rng": blocks.rng() if blocks else torch.get_rng_state(), "g": g.get_state(),
                      "online": transform.state_dict() if transform is not None else None}
        return state

    def save(state: dict) -> None:
        resume.parent.mkdir(parents=True, exist_ok=True)
        tmp = resume.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, resume)

    saved = torch.load(resume, weights_only=True) if resume is not None and resume.exists() else None  # our file
    if saved is not None:
        policy.load_state_dict(saved["policy"])
        best, best_step, bad, best_state, start = (saved[k] for k in ("best", "best_step", "bad", "best_state",
                                                                      "step"))
        if saved["done"]:
            return policy, json.loads(saved["record"])
        optim.load_state_dict(saved["optim"])
        if sched is not None:
            sched.load_state_dict(saved["sched"])
        torch.set_rng_state(saved["rng"])  # the stream as per-batch sampling leaves it after ``start`` batches
        g.set_state(saved["g"])
        if transform is not None:
            transform.load_state_dict(saved["online"])
    last_save = time.monotonic()
    step = start - 1
    bar = progress(range(start, total), desc=f"bc {method} s{seed}", enabled=cfg.progress, unit="step",
                   initial=start, total=total)
    for step in bar:
        if online is not None:
            batch = bc_rows(online.sample().reshape(-1))  # [B, 1 + k] → rows; rejected labels masked
        else:
            batch = blocks.next() if blocks else torch.cat([bc_rows(p.sample()) for p in pools], 0)
        if noise is not None:
            batch.set("observation", noise(batch["observation"], g))
        loss = loss_fn(batch)["loss_bc"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        if sched is not None:
            sched.step()
        if (step + 1) % cfg.bc.eval_every == 0 or step + 1 == total:
            v = val_loss()
            logger.log_scalar("bc/val_loss", v, step=step)
            logger.log_scalar("bc/loss", loss.item(), step=step)
            if v < best:
                best, best_step, bad = v, step + 1, 0
                if cfg.bc.early_stopping:
                    best_state = {k: t.clone() for k, t in policy.state_dict().items()}
            elif cfg.bc.early_stopping:
                bad += 1
                if bad >= cfg.bc.patience:
                    break
        if resume is not None and time.monotonic() - last_save >= cfg.bc.checkpoint_seconds:
            save(training_state(step + 1))
            last_save = time.monotonic()
    if blocks:
        blocks.rewind()  # leave the global stream where per-batch sampling leaves it: later draws are unchanged
    if best_state is not None:
        policy.load_state_dict(best_state)
    final = val_loss()
    record = {"hidden": list(hidden), "steps_run": step + 1, "best_step": best_step if best_state else step + 1,
              "best_val_loss": best, "final_val_loss": final}
    if resume is not None:  # the trained policy: a run killed while evaluating it does not train it again
        save(training_state(step + 1, done=True) | {"record": json.dumps(record)})
    return policy, record


def run_eval(cfg: Config, policy, seed: int, episodes: int, partial: Path | None = None) -> dict:
    """Each noise level's evaluation; with ``partial`` (a file beside the policy's resume file) every finished
    level is kept there, so a run killed mid-evaluation evaluates only the levels it had not finished."""
    out = json.loads(partial.read_text()) if partial is not None and partial.exists() else {}
    for n in cfg.eval.noise:
        if str(n) in out:
            continue
        # evaluation seeds never overlap: seed s runs reset seeds 10_000 + 1000·s + [0, episodes)
        t0 = time.perf_counter()
        res = evaluate(policy, cfg.task, episodes=episodes, seed=10_000 + 1000 * seed, obs_noise=n, act_noise=n,
                       noise_mode=cfg.eval.noise_mode, max_steps=cfg.eval.max_steps or None)
        if cfg.progress and time.perf_counter() - t0 > 10:  # long evaluations say where they are
            print(f"[bc_ccil] evaluated {episodes} episodes at n = {n} ({time.perf_counter() - t0:.0f} s)", flush=True)
        out[str(n)] = res.to_dict() | {"returns": [round(r, 3) for r in res.returns.tolist()]}
        if partial is not None:
            atomic_write_json(partial, out)
    return {str(n): out[str(n)] for n in cfg.eval.noise}


def reference_eval(cfg: Config) -> tuple[dict, str]:
    """The score every method is read against, and its name: the task's expert at each noise level, or, for a
    dataset (``--dataset``, no expert to run), the data's own mean episode return, at n = 0 only."""
    from ..dataset_tasks import episode_returns
    from ..demos import load_demos
    from ..experts import make_expert
    from ..registry import task_spec

    if task_spec(cfg.task).demos is None:
        return run_eval(cfg, make_expert(cfg.task), 0, cfg.eval.episodes), "expert"
    rb = load_demos(cfg.task, cfg.num_trajectories or None, seed=cfg.demo_seed)  # the cached rows, rewards too
    returns = episode_returns(rb.storage[: len(rb.storage)])
    return {"0.0": {"return_mean": float(returns.mean()), "return_std": float(returns.std()) if returns.numel() > 1
                    else 0.0, "success_rate": None, "episodes": int(returns.numel())}}, "data"
