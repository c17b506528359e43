"""Training a residual dynamics model from a TorchRL replay buffer (:func:`fit_dynamics`, :class:`DynamicsConfig`).

The rows it reads are in :mod:`.transition_tensors`, the report it returns in :mod:`.report`.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
import warnings
from dataclasses import dataclass, fields

import torch
import torch.distributed as dist
from torch.func import functional_call, vmap
from torch.nn.utils import parametrize

from ..data.transitions import DEFAULT_KEYS, TransitionKeys
from ..progress import progress
from ..validation import (
    OptionError,
    OptionTypeError,
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_seed,
    check_sizes,
)
from .denormals import flush_denormals, zero_subnormals
from .ensemble import EnsembleResidualMLP
from .functional import ResidualFunction
from .lipschitz import (
    LipschitzConfig,
    LipschitzParams,
    SpectralClamp,
    make_regularizer,
    resolve_lipschitz_name,
)
from .model import ACTIVATIONS, DynamicsModel, ResidualMLP
from .report import (
    DynamicsReport,
    _disagreement,
    _local_lipschitz,
    _percentiles,
    _prediction_errors,
    _slack_weights,
    _versus_no_change,
    _weight_summary,
    data_ranges,
)
from .transition_tensors import TransitionTensors, load_transitions

__all__ = ["DynamicsConfig", "EarlyStoppingWarning", "LargeStepWarning", "bake_parametrizations", "fit_dynamics"]

VAL_METRICS = ("mse", "mean")


class EarlyStoppingWarning(UserWarning):
    """The validation error was never lower than after the first epoch: the first epoch's model is returned."""


class LargeStepWarning(UserWarning):
    """A few transitions step far more than all the others (resets, teleports): they can carry a squared-error fit."""


LARGE_STEP_FACTOR = 100.0  # × the p99 of ‖s' − s‖: the drone's reset rows sit at ~22,000×; the suite's other
# tasks at most 43× (the wall pendulum's bounces: results/table/large_steps.json)
_PERCENTILE_ROWS = 1 << 20  # rows the p99 is read from (a stride over the data: memory stays bounded)
_TOP_ROWS = 4096  # the largest steps kept while reading, with their rows (more over the line: "at least")


def _warn_if_large_steps(data: "TransitionTensors", chunk: int, keys: TransitionKeys = DEFAULT_KEYS) -> None:
    """Warn when some transitions step more than ``LARGE_STEP_FACTOR`` × the p99 of ‖s' − s‖.

    One chunked pass (a storage larger than RAM is read once, in order): a strided sample of the steps gives the
    p99, and the largest steps are kept with their positions.
    """
    n = len(data)
    if n < 100:
        return
    stride = max(1, math.ceil(n / _PERCENTILE_ROWS))
    sample, top_v, top_i = [], None, None
    for lo, (obs, _, nxt) in zip(range(0, n, chunk), data.chunks(chunk)):
        step = (nxt - obs).norm(dim=-1)
        sample.append(step[(-lo) % stride :: stride])
        pos = torch.arange(lo, lo + step.numel(), device=step.device)
        v, i = (step, pos) if top_v is None else (torch.cat([top_v, step]), torch.cat([top_i, pos]))
        top_v, keep = v.topk(min(_TOP_ROWS, v.numel()))
        top_i = i[keep]
    ref = float(torch.quantile(torch.cat(sample).float(), 0.99))
    if not ref > 0:
        return
    limit = LARGE_STEP_FACTOR * ref
    big = top_v > limit
    count = int(big.sum())
    at_least = "at least " if count == top_v.numel() < n else ""
    largest = float(top_v[0])
    first = data.index[top_i[big].cpu()].sort().values[:5].tolist()
    if count:
        flag = (f"exclude_key={keys.exclude!r} is set and flags none of them" if keys.exclude is not None
                else "if they are not dynamics, flag them with a bool key and pass exclude_key=...")
        warnings.warn(
            f"{at_least}{count} of {n} transitions step more than {LARGE_STEP_FACTOR:g}× the 99th percentile of "
            f"‖s' − s‖ ({ref:.3g}; the largest {largest:.3g}), first at storage rows {first}, and a squared-error fit "
            f"spends itself on such rows: {flag} (docs/diagnostics.md#large-steps).",
            LargeStepWarning, stacklevel=3,
        )


def _warn_if_first_epoch_best(best_epoch: int, epochs_run: int, metric: str, what: str = "the model") -> None:
    if best_epoch == 0 and epochs_run > 1:
        hint = ("; val_metric='mean' is robust to a few rows with huge steps" if metric == "mse" else "")
        warnings.warn(
            f"{what}'s validation {metric} was lowest after the first of {epochs_run} epochs, so the first epoch's "
            f"weights are returned{hint} (docs/diagnostics.md#early-stopping).",
            EarlyStoppingWarning, stacklevel=3,
        )


@dataclass
class DynamicsConfig(LipschitzParams):
    """Model, Lipschitz option and training settings (defaults: the authors' optimizer).

    ``lipschitz`` names the option; its numbers (``L``, ``lam``, ``sigma``, ...) are the
    fields of :class:`~torchrl_ccil.dynamics.LipschitzParams`.

    Examples:
        >>> cfg = DynamicsConfig(hidden_sizes=(64, 64), lipschitz="sampled", L=2.0, epochs=5)
        >>> cfg.lipschitz_config().kind
        'sampled'
    """

    hidden_sizes: tuple[int, ...] = (512, 512)
    activation: str = "relu"
    lipschitz: str = "none"
    epochs: int = 100
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 1e-5
    val_fraction: float = 0.1
    patience: int = 20
    val_metric: str = "mse"
    """What early stopping and the returned model's choice minimize on the held-out rows: ``"mse"`` (the mean
    squared error in data units) or ``"mean"`` (the mean error ``‖ŝ' − s'‖``, the report's ε). A handful of
    rows with huge steps (a reset that zeroes part of the observation) can carry the MSE alone: on drone-hover
    8 of 24,010 validation rows kept the MSE's best at epoch 0 while the mean error fell by a third."""
    seed: int = 0
    device: str = "cpu"
    progress: bool = True
    lipschitz_rows: int = 4096
    ensemble: int = 1
    """K > 1: K models (independent initializations, each on its own bootstrap resample of the
    training rows) trained in one batched pass; labels use their mean, and their spread
    (``disagreement``) can filter labels (``CCILAugment(max_disagreement=...)``). With ``slack``
    the members share one slack network; with ``spectral`` each member's layers are clamped."""
    chunk_size: int = 65536
    max_in_memory_bytes: int = 4 << 30
    checkpoint: str | None = None
    """Path of a resume file. The fit saves its whole state there (model, regularizer, optimizer, random
    state, early stopping) at most every ``checkpoint_seconds`` and when it ends; a fit given the same path,
    options and data continues where the last one stopped (the same model as an uninterrupted fit, bit for
    bit), and a finished one is returned without training. A file written for other options or other data
    is an error, never silently used (telling them apart costs one extra read of the data, chunk by chunk)."""
    checkpoint_seconds: float = 60.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.checkpoint is not None:
            if not isinstance(self.checkpoint, (str, os.PathLike)):
                raise OptionTypeError(f"checkpoint must be a file path or None, got {self.checkpoint!r}.")
            self.checkpoint = os.fspath(self.checkpoint)
        self.checkpoint_seconds = check_float("checkpoint_seconds", self.checkpoint_seconds, minimum=0.0)
        if not isinstance(self.lipschitz, str):
            raise OptionTypeError(f"lipschitz must be an option name such as 'sampled', got {self.lipschitz!r}.")
        self.lipschitz = resolve_lipschitz_name(self.lipschitz)
        self.hidden_sizes = check_sizes("hidden_sizes", self.hidden_sizes)
        check_choice("activation", self.activation, ACTIVATIONS)
        check_choice("val_metric", self.val_metric, VAL_METRICS)
        self.val_fraction = check_float("val_fraction", self.val_fraction, minimum=0.0)
        if not self.val_fraction < 1.0:
            raise OptionError(f"val_fraction must be in [0, 1), got {self.val_fraction}.")
        for name in ("lr", "weight_decay"):
            setattr(self, name, check_float(name, getattr(self, name), minimum=0.0, strict_minimum=name == "lr"))
        for name in ("epochs", "batch_size", "patience", "lipschitz_rows", "chunk_size", "max_in_memory_bytes",
                     "ensemble"):
            setattr(self, name, check_int(name, getattr(self, name), minimum=1))
        self.seed = check_seed("seed", self.seed)
        check_bool("progress", self.progress)

    def lipschitz_config(self) -> LipschitzConfig:
        return LipschitzConfig(kind=self.lipschitz, **self.lipschitz_params())

    @classmethod
    def option_names(cls) -> set[str]:
        return {f.name for f in fields(cls)}


def bake_parametrizations(net: torch.nn.Module) -> torch.nn.Module:
    """Replace parametrized weights (e.g. the spectral clamp) by their current values.

    The trained model becomes a plain MLP with the constrained weights: its ``state_dict``
    loads into a fresh :class:`ResidualMLP` and inference skips the power iteration.
    """
    for module in net.modules():
        if parametrize.is_parametrized(module):
            for name in list(module.parametrizations.keys()):
                clamps = [p for p in module.parametrizations[name] if isinstance(p, SpectralClamp)]
                parametrize.remove_parametrizations(module, name, leave_parametrized=True)
                if clamps:
                    # power iteration estimates σ from below: finish with the exact norm so
                    # the baked layer satisfies ‖W‖₂ ≤ L exactly
                    with torch.no_grad():
                        w = getattr(module, name)
                        sigma = torch.linalg.matrix_norm(w, ord=2)
                        w.div_(torch.clamp(sigma / clamps[0].L, min=1.0))
    return net


def _normalization(data: TransitionTensors, chunk: int) -> tuple[torch.Tensor, ...]:
    """Mean and mean absolute deviation of inputs ``(s, a)`` and residuals ``s' − s``.

    Two streaming passes over chunks (the MAD needs the mean), in float64 for accuracy.
    """
    n = len(data)
    sums = None
    for obs, act, nxt in data.chunks(chunk):
        x, r = torch.cat([obs, act], -1).double(), (nxt - obs).double()
        part = (x.sum(0), r.sum(0))
        sums = part if sums is None else (sums[0] + part[0], sums[1] + part[1])
    in_shift, out_shift = sums[0] / n, sums[1] / n
    dev = None
    for obs, act, nxt in data.chunks(chunk):
        x, r = torch.cat([obs, act], -1).double(), (nxt - obs).double()
        part = ((x - in_shift).abs().sum(0), (r - out_shift).abs().sum(0))
        dev = part if dev is None else (dev[0] + part[0], dev[1] + part[1])
    return tuple(t.float() for t in (in_shift, dev[0] / n, out_shift, dev[1] / n))


class _RegularizedLoss(torch.nn.Module):
    """The training loss as a module (what DDP wraps): the regularizer's loss of the net's normalized output."""

    def __init__(self, net: torch.nn.Module, reg: torch.nn.Module) -> None:
        super().__init__()
        self.net, self.reg = net, reg

    def forward(self, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.reg(self.net.normalized_net, z, y)[0]


def split_train_val(data: TransitionTensors, cfg: DynamicsConfig):
    """``(validation rows, training rows, generator)``: the held-out split every fit of ``cfg`` makes.

    A random ``cfg.val_fraction`` of the rows under ``cfg.seed``; the generator continues
    (ensembles draw their bootstrap resamples from it).
    """
    n = len(data)
    g = torch.Generator().manual_seed(cfg.seed)
    perm = torch.randperm(n, generator=g).to(data.device)
    n_val = int(round(cfg.val_fraction * n)) if n >= 10 else 0
    if n_val >= n:
        raise OptionError(
            f"val_fraction={cfg.val_fraction} holds out {n_val} of the {n} usable transitions, leaving none to train "
            f"on; use a smaller val_fraction (the default is 0.1)."
        )
    return data.subset(perm[:n_val]), data.subset(perm[n_val:]), g


# bump when what the fingerprint covers changes (or an option's meaning does): resume files of another schema are
# refused, as a file of another fit is, instead of keeping old files valid by leaving new options out at defaults
FIT_FINGERPRINT_SCHEMA = 2
# what a resume file must agree on: everything that changes the fit's result (not where or how fast it runs)
_NOT_FINGERPRINTED = frozenset({"progress", "device", "chunk_size", "max_in_memory_bytes", "checkpoint",
                                "checkpoint_seconds"})


def _fit_fingerprint(cfg: DynamicsConfig, data: TransitionTensors) -> str:
    """A hash of the fit's options and of every usable transition (bytes, dtype, storage row)."""
    h = hashlib.sha1()
    opts = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in _NOT_FINGERPRINTED}
    opts["schema"] = FIT_FINGERPRINT_SCHEMA  # schema 2: "slack" is the authors' formulation (0.2)
    h.update(json.dumps(opts, sort_keys=True, default=str).encode())
    first = data.get(torch.zeros(1, dtype=torch.long, device=data.device))
    h.update(f"{len(data)} {[(t.dtype, tuple(t.shape[1:])) for t in first]}".encode())
    streams = [hashlib.sha1() for _ in first]  # one per tensor: the same digest whatever the chunk size
    for part in data.chunks(cfg.chunk_size):
        for stream, t in zip(streams, part):
            stream.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    for stream in streams:
        h.update(stream.digest())
    h.update(data.index.cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _load_checkpoint(path: str, fingerprint: str) -> dict | None:
    if not os.path.exists(path):
        return None
    state = torch.load(path, map_location="cpu", weights_only=True)  # our own file: plain tensors and numbers
    if state.get("fingerprint") != fingerprint:
        raise OptionError(
            f"checkpoint {path!r} was written by a fit of other options or other data; delete it, or pass "
            f"another checkpoint path to train this one (a resume file is never used for a different fit)."
        )
    return state


def _save_checkpoint(path: str, state: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a kill mid-write leaves the previous checkpoint intact


@flush_denormals()  # subnormal weights slow CPU training several-fold (see dynamics/denormals.py)
def fit_dynamics(
    source, config: DynamicsConfig | None = None, *, logger=None, keys: TransitionKeys = DEFAULT_KEYS
) -> tuple[DynamicsModel, DynamicsReport]:
    """Train a residual dynamics model on the expert transitions of ``source``.

    ``source`` is a TorchRL replay buffer (``LazyTensorStorage`` or ``LazyMemmapStorage``),
    a storage, or a TensorDict of transitions. Only usable rows (see
    :func:`~torchrl_ccil.data.usable_rows`) are used; a random ``val_fraction`` of them is
    held out, training stops when the validation error has not improved for ``patience``
    epochs, and the best model is returned with its :class:`DynamicsReport`. With
    ``config.checkpoint`` set, a killed fit resumes where it stopped (see
    :class:`DynamicsConfig`).

    ``logger``: any TorchRL logger (``torchrl.record.loggers``); scalars are logged under
    ``dynamics/``. ``keys``: where observation, action and next observation live in the
    data (:class:`~torchrl_ccil.data.TransitionKeys`); the returned module reads and writes
    the same keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = torch.randn(256, 3); a = torch.randn(256, 1)
        >>> td = TensorDict(observation=s, action=a, batch_size=[256],
        ...                 next=TensorDict(observation=s + 0.1 * a, batch_size=[256]))
        >>> model, report = fit_dynamics(td, DynamicsConfig(hidden_sizes=(32,), epochs=3, progress=False))
        >>> report.n_train + report.n_val
        256
        >>> import os, tempfile  # resumable: a second fit with the same file reads the finished one back
        >>> cfg = DynamicsConfig(hidden_sizes=(32,), epochs=3, progress=False,
        ...                      checkpoint=os.path.join(tempfile.mkdtemp(), "fit.pt"))
        >>> first, _ = fit_dynamics(td, cfg)
        >>> again, _ = fit_dynamics(td, cfg)
        >>> all(torch.equal(a, b) for a, b in zip(first.state_dict().values(), again.state_dict().values()))
        True
    """
    cfg = config or DynamicsConfig()
    device = torch.device(cfg.device)
    data = load_transitions(
        source, chunk_size=cfg.chunk_size, device=device, max_in_memory_bytes=cfg.max_in_memory_bytes, keys=keys
    )
    val, train, g = split_train_val(data, cfg)
    # under torch.distributed (fit_dynamics_ddp): every rank holds the same split and normalization, trains
    # on its own contiguous shard of the training rows with its share of the batch, and DDP averages the
    # gradients, so every rank takes the same steps and reaches the same early-stopping decisions
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)
    if rank == 0:
        _warn_if_large_steps(data, cfg.chunk_size, keys)
    if world > 1 and cfg.ensemble > 1:
        raise OptionError("ensembles train in one process (their members are already batched); use ensemble=1 "
                          "with fit_dynamics_ddp.")
    if world > 1 and cfg.checkpoint is not None:
        raise OptionError("checkpoint= resumes single-process fits; fit_dynamics_ddp takes checkpoint=None.")
    fingerprint = _fit_fingerprint(cfg, data) if cfg.checkpoint is not None else ""
    per_rank = len(train) // world
    local = train if world == 1 else train.subset(torch.arange(rank * per_rank, (rank + 1) * per_rank,
                                                               device=train.device))
    batch_size = max(1, cfg.batch_size // world)

    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(cfg.seed)
        lip_cfg = cfg.lipschitz_config()
        obs0, act0, _ = data.get(torch.zeros(1, dtype=torch.long, device=data.device))  # the dims
        obs_dim, act_dim = obs0.shape[-1], act0.shape[-1]
        reg = make_regularizer(lip_cfg, obs_dim + act_dim)
        K = cfg.ensemble
        if K > 1:
            net = EnsembleResidualMLP(obs_dim, act_dim, size=K, hidden_sizes=cfg.hidden_sizes,
                                      activation=cfg.activation,
                                      spectral_L=lip_cfg.L if lip_cfg.kind == "spectral" else None)
            # each member's bootstrap resample of the training rows, drawn once
            boot = torch.randint(len(train), (K, len(train)), generator=g).to(data.device)
        else:
            net = ResidualMLP(
                obs_dim, act_dim, hidden_sizes=cfg.hidden_sizes, activation=cfg.activation,
                layer_class=reg.layer_class(),
            )
        net.set_normalization(*_normalization(train, cfg.chunk_size))
        net.to(device)
        reg.to(device)
        params = list(net.parameters()) + list(reg.parameters())
        optim = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

        def normalized(pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            if pos.dim() == 2:  # [K, B]: one minibatch per ensemble member (gathered per member: reads keep order)
                parts = [normalized(p) for p in pos]
                return torch.stack([z for z, _ in parts]), torch.stack([y for _, y in parts])
            obs, act, nxt = local.get(pos)
            return net.normalize_input(obs, act), (nxt - obs - net.out_shift) / net.out_scale * net.out_mask

        ddp = None
        if world > 1:  # torch's DDP over the loss module: gradient buckets, all-reduce, buffer broadcasts
            from torch.nn.parallel import DistributedDataParallel

            ddp = DistributedDataParallel(_RegularizedLoss(net, reg))

        def step_loss(z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            if ddp is not None:
                return ddp(z, y)
            if K == 1:
                return reg(net.normalized_net, z, y)[0]
            template, mask = net._template[0], net.out_mask

            def member(params, z_k, y_k):
                return reg(lambda x: functional_call(template, params, (x,)) * mask, z_k, y_k)[0]

            # every member's loss in one batched pass; their sum gives each member its own gradient
            return vmap(member, randomness="different")(net._params(), z, y).sum()

        best_state, best_val, best_epoch, bad_epochs = None, math.inf, 0, 0
        history: list[dict[str, float]] = []
        epoch, finished = -1, False
        saved = _load_checkpoint(cfg.checkpoint, fingerprint) if cfg.checkpoint is not None else None
        if saved is not None:
            net.load_state_dict(saved["net"])
            reg.load_state_dict(saved["reg"])
            optim.load_state_dict(saved["optim"])
            best_state, best_val = saved["best_state"], float(saved["best_val"])
            best_epoch, bad_epochs, epoch = int(saved["best_epoch"]), int(saved["bad_epochs"]), int(saved["epoch"])
            history, finished = list(saved["history"]), bool(saved["finished"])
            torch.set_rng_state(saved["rng"])
            if device.type == "cuda" and "cuda_rng" in saved:
                torch.cuda.set_rng_state(saved["cuda_rng"], device)

        def snapshot(done: bool) -> None:
            state = {"fingerprint": fingerprint, "net": net.state_dict(), "reg": reg.state_dict(),
                     "optim": optim.state_dict(), "best_state": best_state, "best_val": best_val,
                     "best_epoch": best_epoch, "bad_epochs": bad_epochs, "epoch": epoch, "history": history,
                     "finished": done, "rng": torch.get_rng_state()}
            if device.type == "cuda":
                state["cuda_rng"] = torch.cuda.get_rng_state(device)
            _save_checkpoint(cfg.checkpoint, state)

        start = cfg.epochs if finished else epoch + 1
        bar = progress(range(start, cfg.epochs), desc="dynamics", enabled=cfg.progress and rank == 0, unit="epoch",
                       initial=start, total=cfg.epochs)
        f = ResidualFunction(net.residual, net)
        last_save = time.monotonic()
        for epoch in bar:
            t_epoch = time.perf_counter()
            net.train()
            if K == 1:
                order = torch.randperm(len(local), device=local.device)
            else:  # a fresh order of each member's bootstrap sample
                order = torch.gather(boot, 1, torch.rand(K, len(train), device=boot.device).argsort(1))
            total, batches = torch.zeros((), device=device), 0
            for lo in range(0, order.shape[-1], batch_size):
                z, y = normalized(order[..., lo : lo + batch_size])
                loss = step_loss(z, y)
                optim.zero_grad(set_to_none=True)
                loss.backward()
                optim.step()
                total += loss.detach() / K  # summed on device: no host sync per step (mean over members)
                batches += 1
            total = total.item()
            zero_subnormals(net)  # what the flush mode misses: other threads of a multi-threaded matmul
            net.eval()
            with torch.no_grad():
                check = val if len(val) else train
                errs = _prediction_errors(f, check, cfg.chunk_size)
                val_err = errs.pow(2).mean().item()
                w = _slack_weights(reg, net, check, cfg.chunk_size)
                if w is None:
                    score = val_err if cfg.val_metric == "mse" else errs.mean().item()
                else:  # slack: held-out rows weigh as in training, or the rows it gave up on pick the epoch
                    w = w / w.sum().clamp_min(1e-12)
                    score = float((w * errs.pow(2)).sum()) if cfg.val_metric == "mse" else float((w * errs).sum())
            row = {"epoch": epoch, "train_loss": total / max(batches, 1), "val_mse": val_err,
                   "seconds": time.perf_counter() - t_epoch}  # training + validation of this epoch
            if cfg.val_metric != "mse":
                row[f"val_{cfg.val_metric}"] = score
            history.append(row)
            bar.set_postfix(loss=f"{row['train_loss']:.3g}", val=f"{val_err:.3g}")
            if logger is not None:
                logger.log_scalar("dynamics/train_loss", row["train_loss"], step=epoch)
                logger.log_scalar("dynamics/val_mse", val_err, step=epoch)
            if score < best_val - 1e-12:
                best_val, best_epoch, bad_epochs = score, epoch, 0
                best_state = copy.deepcopy(net.state_dict())
                if getattr(reg, "restore_with_best", False):  # the slack weights that go with these weights
                    best_state = {"net": best_state, "reg": copy.deepcopy(reg.state_dict())}
            else:
                bad_epochs += 1
                if bad_epochs >= cfg.patience:
                    break
            if cfg.checkpoint is not None and time.monotonic() - last_save >= cfg.checkpoint_seconds:
                snapshot(done=False)
                last_save = time.monotonic()
        bar.close()
        if cfg.checkpoint is not None and not finished:
            snapshot(done=True)
        if best_state is not None:
            if "net" in best_state and "reg" in best_state:
                reg.load_state_dict(best_state["reg"])
                best_state = best_state["net"]
            net.load_state_dict(best_state)
        net.eval()

        with torch.no_grad():
            train_err = _prediction_errors(f, train, cfg.chunk_size)
            val_err_all = _prediction_errors(f, val, cfg.chunk_size) if len(val) else train_err
            weights = _slack_weights(reg, net, train, cfg.chunk_size)
        ks, ka = _local_lipschitz(f, data, cfg.lipschitz_rows, cfg.seed)
    if K > 1:
        net.bake()  # the spectral clamp's exact norms, as for one model
        spread = _disagreement(net, data, cfg.chunk_size)
    else:
        bake_parametrizations(net)
        spread = {}
    _warn_if_first_epoch_best(best_epoch, epoch + 1, cfg.val_metric)
    zero_subnormals(net)  # a fit on CUDA (or resumed from one without flushing) keeps them; CPU inference would pay
    model = DynamicsModel(net, keys=keys)
    model.eval()
    report = DynamicsReport(
        train_error=_percentiles(train_err),
        val_error=_percentiles(val_err_all),
        lipschitz_state=_percentiles(ks),
        lipschitz_action=_percentiles(ka),
        n_train=len(train),
        n_val=len(val),
        epochs_run=epoch + 1,
        best_epoch=best_epoch,
        history=history,
        disagreement=spread,
        **data_ranges(data, cfg.chunk_size),
        slack_weight=_weight_summary(weights),
        regularizer=reg,
        **_versus_no_change(f, val_err_all, val if len(val) else train, cfg.chunk_size),
    )
    if logger is not None:
        for split, stats in (("train", report.train_error), ("val", report.val_error)):
            logger.log_scalar(f"dynamics/{split}_error_p95", stats["p95"], step=report.epochs_run)
        logger.log_scalar("dynamics/lipschitz_state_p95", report.lipschitz_state["p95"], step=report.epochs_run)
        logger.log_scalar("dynamics/lipschitz_action_p95", report.lipschitz_action["p95"], step=report.epochs_run)
    return model, report
