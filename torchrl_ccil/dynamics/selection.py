"""Choosing the dynamics model by the paper's error bound (App. E.9), instead of by hand.

Each candidate configuration is trained, its validation error ε and local constant K (the
p95 of ‖∂f/∂s‖₂ at the data) are measured, and it is scored by the objective of the label
technique it will serve:

- backtrack (Thm C.1): ``ε + 2·K·‖C‖``;
- disturbed action (Thm C.2): ``0.001·K + (1 + K)·ε``.

Two choices differ from the paper's text, both stated in the report: K is *measured* (the
paper uses the nominal ``L̄²`` of a two-layer network, which the unregularized reference does
not have), and ``‖C‖`` is the mean norm of the expert's steps ``s_{t+1} − s_t`` (the paper's
"average step"; the norm of the mean step can vanish on periodic motion, while a one-step
backtrack label sits one step-norm from its expert state, as measured in
``results/table.md``).

Candidates that share the architecture and training options and differ only in the sampled
penalty's ``L``, ``λ``, ``σ`` (or have none: ``λ = 0``), such as :func:`paper_grid`, train
in one batched pass (:func:`fit_candidates`: stacked parameters under ``vmap``, as the
ensemble trains); any other set trains one candidate after another.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch.func import functional_call, vmap

from ..data.transitions import DEFAULT_KEYS, TransitionKeys
from ..progress import progress as progress_bar
from ..validation import OptionError, OptionTypeError, check_choice
from .denormals import flush_denormals, zero_subnormals
from .ensemble import EnsembleResidualMLP
from .functional import ResidualFunction
from .lipschitz import LipschitzConfig, SampledPenalty, make_regularizer
from .model import DynamicsModel, ResidualMLP
from .report import DynamicsReport, _local_lipschitz, _percentiles, _prediction_errors, _versus_no_change, data_ranges
from .training import (
    _NOT_FINGERPRINTED,
    DynamicsConfig,
    _fit_fingerprint,
    _load_checkpoint,
    _normalization,
    _save_checkpoint,
    _warn_if_first_epoch_best,
    _warn_if_large_steps,
    fit_dynamics,
    split_train_val,
)
from .transition_tensors import load_transitions

__all__ = ["SelectionResult", "batchable", "bound_objective", "fit_candidates", "paper_grid", "select_dynamics"]

# what may differ between candidates trained in one batched pass
_SWEPT = ("lipschitz", "L", "lam", "sigma")


def bound_objective(technique: str, epsilon: float, lipschitz: float, step: float) -> float:
    """The App. E.9 score of a model (smaller is better); see the module doc.

    Examples:
        >>> round(bound_objective("backtrack", epsilon=0.1, lipschitz=2.0, step=0.5), 6)
        2.1
        >>> round(bound_objective("disturbed_action", epsilon=0.1, lipschitz=2.0, step=0.5), 6)
        0.302
    """
    check_choice("technique", technique, ("backtrack", "disturbed_action"))
    if technique == "backtrack":
        return epsilon + 2.0 * lipschitz * step
    return 0.001 * lipschitz + (1.0 + lipschitz) * epsilon


def paper_grid(**base) -> list[dict]:
    """The paper's sweep (sampled penalty, L̄ ∈ {2, 3, 5, 10}, λ ∈ {0.3, 0.5}, σ ∈ {1e-4, 3e-4, 5e-4})
    plus the unregularized reference: 25 candidates, each ``base`` plus its own options.

    Examples:
        >>> len(paper_grid(hidden_sizes=(64, 64))), paper_grid()[0]
        (25, {'lipschitz': 'none'})
    """
    grid = [{**base, "lipschitz": "none"}]
    for L in (2.0, 3.0, 5.0, 10.0):
        for lam in (0.3, 0.5):
            for sigma in (1e-4, 3e-4, 5e-4):
                grid.append({**base, "lipschitz": "sampled", "L": L, "lam": lam, "sigma": sigma})
    return grid


@dataclass
class SelectionResult:
    """The chosen model, its report, and every candidate's numbers (``table``)."""

    best: int
    model: DynamicsModel
    report: DynamicsReport
    table: list[dict] = field(default_factory=list)
    technique: str = "backtrack"
    step: float = 0.0
    batched: bool = False
    """whether the candidates trained in one batched pass (:func:`fit_candidates`)"""

    def to_markdown(self) -> str:
        head = "| # | candidate | val ε (mean) | K (p95 ‖∂f/∂s‖) | objective |\n|---|---|---|---|---|"
        rows = [f"| {r['index']}{' ★' if r['index'] == self.best else ''} | {r['label']} | {r['epsilon']:.4g} | "
                f"{r['lipschitz']:.4g} | {r['objective']:.4g} |" for r in self.table]
        return "\n".join([head, *rows])

    def plot(self, path: str | os.PathLike) -> None:
        """Validation error against the local constant, one point per candidate, the chosen one marked."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.4))
        eps = [r["epsilon"] for r in self.table]
        ks = [r["lipschitz"] for r in self.table]
        ax.scatter(ks, eps, s=18, label="candidates")
        ax.scatter([ks[self.best]], [eps[self.best]], s=80, marker="*", color="C3", label="selected")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("local constant K (p95 of ‖∂f/∂s‖₂)")
        ax.set_ylabel("validation error ε (mean)")
        ax.set_title(f"model selection by the {self.technique} bound", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)


def batchable(configs: Sequence[DynamicsConfig]) -> bool:
    """Whether :func:`fit_candidates` can train ``configs`` together: one architecture and training
    setup, each ``lipschitz`` ``"none"`` or ``"sampled"``, differing only in ``L``, ``λ``, ``σ``."""
    if len(configs) < 2 or any(c.lipschitz not in ("none", "sampled") or c.ensemble != 1 for c in configs):
        return False
    rest = [{k: v for k, v in dataclasses.asdict(c).items() if k not in _SWEPT} for c in configs]
    return all(r == rest[0] for r in rest[1:])


@flush_denormals()  # as fit_dynamics: subnormal weights slow CPU training several-fold
def fit_candidates(
    source,
    configs: Sequence[DynamicsConfig],
    *,
    keys: TransitionKeys = DEFAULT_KEYS,
    progress: bool = True,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_seconds: float = 60.0,
) -> list[tuple[DynamicsModel, DynamicsReport]]:
    """Train candidates that differ only in the sampled penalty's ``L``, ``λ``, ``σ`` in one batched pass.

    Every candidate starts from the same initialization (the one a fit under the config's
    seed draws), sees the same minibatches in the same order and is scored on the same
    held-out rows (the split :func:`fit_dynamics` makes); only its regularizer differs
    (``lipschitz="none"``: ``λ = 0``). Their parameters are
    stacked and trained under ``vmap`` with per-member ``L``/``λ``/``σ`` (the ensemble's
    batched pass: one matmul per layer for all candidates), each with its own early stopping.
    Returns one ``(model, report)`` per config, as :func:`fit_dynamics` would (shuffles and the
    penalty's perturbations are drawn differently, so the numbers match a sequential fit within
    training noise, not bit for bit).

    ``checkpoint``: one resume file for the whole batched pass (the candidates' own ``checkpoint``
    stays None): every candidate's parameters, Adam, early stopping, history and the random stream
    are saved there at the end of an epoch at most every ``checkpoint_seconds`` and when training
    ends, so a killed pass resumes bit for bit and a finished one is read back without training; a
    file of other candidates or other data is an error, never used.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s, a = torch.randn(512, 3), torch.randn(512, 1)
        >>> td = TensorDict({"observation": s, "action": a, ("next", "observation"): s + 0.1 * a}, [512])
        >>> base = DynamicsConfig(hidden_sizes=(16,), epochs=2, progress=False)
        >>> fits = fit_candidates(td, [dataclasses.replace(base, lipschitz="sampled", L=L) for L in (1.0, 5.0)])
        >>> len(fits), fits[0][1].n_train
        (2, 461)
    """
    configs = list(configs)
    if not batchable(configs):
        raise OptionError("fit_candidates trains configs that differ only in lipschitz ('none'/'sampled'), L, lam and "
                          "sigma; train others one by one with fit_dynamics (select_dynamics does so by itself).")
    if any(c.checkpoint is not None for c in configs):
        raise OptionError("fit_candidates keeps one resume file for the whole pass: pass it as "
                          "fit_candidates(..., checkpoint=path) and leave each candidate's checkpoint None.")
    if checkpoint is not None and not isinstance(checkpoint, (str, os.PathLike)):
        raise OptionTypeError(f"checkpoint must be a file path or None, got {checkpoint!r}.")
    cfg, K = configs[0], len(configs)
    device = torch.device(cfg.device)
    data = load_transitions(source, chunk_size=cfg.chunk_size, device=device,
                            max_in_memory_bytes=cfg.max_in_memory_bytes, keys=keys)
    _warn_if_large_steps(data, cfg.chunk_size, keys)
    fingerprint = ""
    if checkpoint is not None:  # every candidate's options and the data, in order
        checkpoint = os.fspath(checkpoint)
        opts = [{f.name: getattr(c, f.name) for f in dataclasses.fields(c) if f.name not in _NOT_FINGERPRINTED}
                for c in configs]  # the data is hashed once, with the first candidate's options
        fingerprint = hashlib.sha1((_fit_fingerprint(cfg, data) + json.dumps(opts, sort_keys=True, default=str))
                                   .encode()).hexdigest()
    val, train, _ = split_train_val(data, cfg)
    n_samples = cfg.n_samples
    sampled = [c.lipschitz == "sampled" for c in configs]
    penalty = SampledPenalty(LipschitzConfig(kind="sampled", **{**cfg.lipschitz_params(), "n_samples": n_samples}))
    hyper = {name: torch.tensor([getattr(c, name) if on else default for c, on in zip(configs, sampled)],
                                dtype=torch.float32, device=device)
             for name, default in (("L", 1.0), ("lam", 0.0), ("sigma", 1e-4))}  # "none": λ = 0, no penalty

    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(cfg.seed)
        obs0, act0, _ = data.get(torch.zeros(1, dtype=torch.long, device=data.device))
        obs_dim, act_dim = obs0.shape[-1], act0.shape[-1]
        first = ResidualMLP(obs_dim, act_dim, hidden_sizes=cfg.hidden_sizes, activation=cfg.activation)
        net = EnsembleResidualMLP(obs_dim, act_dim, size=K, hidden_sizes=cfg.hidden_sizes, activation=cfg.activation)
        with torch.no_grad():  # every candidate from the one initialization a fit under cfg.seed draws
            for name, p in zip(net._names, net.stacked):
                p.copy_(dict(first.net.named_parameters())[name].expand_as(p))
        norm = _normalization(train, cfg.chunk_size)
        net.set_normalization(*norm)
        net.to(device)
        optim = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        template, mask = net._template[0], net.out_mask

        def member(params, L, lam, sigma, z, y):
            def f(x):
                return functional_call(template, params, (x,)) * mask
            return penalty.penalized(f, z, y, L, lam, sigma)[0]

        losses = vmap(member, in_dims=(0, 0, 0, 0, None, None), randomness="different")

        def val_mse() -> torch.Tensor:  # [K]: each candidate's validation score (cfg.val_metric) in data units
            check = val if len(val) else train
            total = torch.zeros(K, device=device)
            for obs, act, nxt in check.chunks(cfg.chunk_size):
                z = net.normalize_input(obs, act)
                outs = net.member_outputs(z.unsqueeze(0).expand(K, *z.shape))
                pred = obs + net.out_shift + net.out_scale * outs
                err = (pred - nxt).norm(dim=-1)
                total += (err.pow(2) if cfg.val_metric == "mse" else err).sum(-1)
            return total / len(check)

        best_val = torch.full((K,), math.inf, device=device)
        best_epoch = torch.zeros(K, dtype=torch.long)
        bad = torch.zeros(K, dtype=torch.long)
        best_params = [p.detach().clone() for p in net.stacked]
        histories: list[list[dict]] = [[] for _ in range(K)]
        epoch, finished = -1, False
        saved = _load_checkpoint(checkpoint, fingerprint) if checkpoint is not None else None
        if saved is not None:
            net.load_state_dict(saved["net"])
            optim.load_state_dict(saved["optim"])
            best_val, best_epoch, bad = saved["best_val"].to(device), saved["best_epoch"], saved["bad"]
            best_params = [b.to(device) for b in saved["best_params"]]
            histories, epoch, finished = saved["histories"], int(saved["epoch"]), bool(saved["finished"])
            torch.set_rng_state(saved["rng"])
            if device.type == "cuda" and "cuda_rng" in saved:
                torch.cuda.set_rng_state(saved["cuda_rng"], device)

        def snapshot(done: bool) -> None:
            state = {"fingerprint": fingerprint, "net": net.state_dict(), "optim": optim.state_dict(),
                     "best_val": best_val, "best_epoch": best_epoch, "bad": bad, "best_params": best_params,
                     "histories": histories, "epoch": epoch, "finished": done, "rng": torch.get_rng_state()}
            if device.type == "cuda":
                state["cuda_rng"] = torch.cuda.get_rng_state(device)
            _save_checkpoint(checkpoint, state)

        start = cfg.epochs if finished else epoch + 1
        last_save = time.monotonic()
        for epoch in progress_bar(range(start, cfg.epochs), desc="candidates", enabled=progress, unit="epoch",
                                  initial=start, total=cfg.epochs):
            t0 = time.perf_counter()
            net.train()
            order = torch.randperm(len(train), device=train.device)
            total, batches = torch.zeros(K, device=device), 0
            for lo in range(0, len(train), cfg.batch_size):
                obs, act, nxt = train.get(order[lo : lo + cfg.batch_size])
                z = net.normalize_input(obs, act)
                y = (nxt - obs - net.out_shift) / net.out_scale * net.out_mask
                loss = losses(net._params(), hyper["L"], hyper["lam"], hyper["sigma"], z, y)
                optim.zero_grad(set_to_none=True)
                loss.sum().backward()  # the sum gives each candidate its own gradient
                optim.step()
                total += loss.detach()
                batches += 1
            zero_subnormals(net.stacked)  # as fit_dynamics: what the flush mode misses in other threads
            net.eval()
            with torch.no_grad():
                v = val_mse()
                improved = v < best_val - 1e-12
                best_val = torch.where(improved, v, best_val)
                for p, b in zip(net.stacked, best_params):
                    b[improved] = p.detach()[improved]
            improved = improved.cpu()
            best_epoch[improved], bad[improved] = epoch, 0
            bad[~improved] += 1
            seconds = time.perf_counter() - t0
            for k in range(K):
                histories[k].append({"epoch": epoch, "train_loss": float(total[k]) / max(batches, 1),
                                     f"val_{cfg.val_metric}": float(v[k]), "seconds": seconds / K})
            if bool((bad >= cfg.patience).all()):
                break
            if checkpoint is not None and time.monotonic() - last_save >= checkpoint_seconds:
                snapshot(done=False)
                last_save = time.monotonic()
        if finished:
            epoch = int(saved["epoch"])
        elif checkpoint is not None:
            snapshot(done=True)

        out = []
        names = net._names
        ranges = data_ranges(data, cfg.chunk_size)
        for k, c in enumerate(configs):
            m = ResidualMLP(obs_dim, act_dim, hidden_sizes=cfg.hidden_sizes, activation=cfg.activation)
            m.net.load_state_dict({n: b[k].detach().clone() for n, b in zip(names, best_params)})
            zero_subnormals(m)
            m.set_normalization(*norm)
            m.to(device).eval()
            f = ResidualFunction(m.residual, m)
            with torch.no_grad():
                train_err = _prediction_errors(f, train, cfg.chunk_size)
                val_err = _prediction_errors(f, val, cfg.chunk_size) if len(val) else train_err
            ks, ka = _local_lipschitz(f, data, cfg.lipschitz_rows, cfg.seed)
            report = DynamicsReport(
                train_error=_percentiles(train_err), val_error=_percentiles(val_err),
                lipschitz_state=_percentiles(ks), lipschitz_action=_percentiles(ka), n_train=len(train),
                n_val=len(val), epochs_run=epoch + 1, best_epoch=int(best_epoch[k]),
                history=copy.deepcopy(histories[k]), **ranges,
                regularizer=make_regularizer(c.lipschitz_config(), obs_dim + act_dim),
                **_versus_no_change(f, val_err, val if len(val) else train, cfg.chunk_size),
            )
            _warn_if_first_epoch_best(int(best_epoch[k]), epoch + 1, cfg.val_metric, what=f"candidate {k}")
            out.append((DynamicsModel(m, keys=keys).eval(), report))
    return out


def _label(options: dict) -> str:
    shown = {k: v for k, v in options.items() if k in ("lipschitz", "L", "lam", "sigma", "hidden_sizes", "epochs")}
    return ", ".join(f"{k}={v}" for k, v in shown.items())


def select_dynamics(
    source,
    candidates: Sequence[dict | DynamicsConfig],
    *,
    technique: str = "backtrack",
    base: DynamicsConfig | None = None,
    keys: TransitionKeys = DEFAULT_KEYS,
    progress: bool = True,
    batched: bool | None = None,
) -> SelectionResult:
    """Train every candidate on ``source`` and return the one with the smallest bound objective.

    Args:
        source: a replay buffer, storage or TensorDict of expert transitions.
        candidates: ``DynamicsConfig`` objects, or dicts of options applied over ``base``
            (e.g. :func:`paper_grid`).
        technique: the label technique the model will serve (it sets the objective).
        base: the options every dict candidate starts from (default ``DynamicsConfig()``).
        batched: train the candidates in one batched pass (:func:`fit_candidates`); ``None``
            (default): whenever :func:`batchable` says they can be.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s, a = torch.randn(512, 3), torch.randn(512, 1)
        >>> td = TensorDict({"observation": s, "action": a, ("next", "observation"): s + 0.1 * a}, [512])
        >>> res = select_dynamics(td, [{"lipschitz": "none"}, {"lipschitz": "sampled", "L": 2.0}],
        ...                       base=DynamicsConfig(hidden_sizes=(16,), epochs=2), progress=False)
        >>> len(res.table), res.best in (0, 1)
        (2, True)
    """
    check_choice("technique", technique, ("backtrack", "disturbed_action"))
    if not candidates:
        raise OptionError("select_dynamics needs at least one candidate configuration.")
    base = base or DynamicsConfig()
    configs = []
    for i, c in enumerate(candidates):
        if isinstance(c, DynamicsConfig):
            configs.append((c, _label(dataclasses.asdict(c))))
        elif isinstance(c, dict):
            # a resumable base gives each candidate its own resume file
            ckpt = None if base.checkpoint is None else f"{base.checkpoint}.candidate{i}"
            configs.append((dataclasses.replace(base, progress=False, **{"checkpoint": ckpt, **c}), _label(c)))
        else:
            raise OptionTypeError(f"a candidate must be a DynamicsConfig or a dict of its options, got {c!r}.")
    data = load_transitions(source, chunk_size=base.chunk_size, keys=keys)
    steps = [(nxt - obs).norm(dim=-1) for obs, _, nxt in data.chunks(base.chunk_size)]
    step = float(torch.cat(steps).mean())
    cfgs = [c for c, _ in configs]
    resumable = any(c.checkpoint is not None for c in cfgs)
    together = (batchable(cfgs) and not resumable) if batched is None else bool(batched)
    if together and resumable:  # one resume file for the batched pass, beside where the candidates' would be
        fits = fit_candidates(source, [dataclasses.replace(c, checkpoint=None) for c in cfgs], keys=keys,
                              progress=progress, checkpoint=f"{base.checkpoint}.batched",
                              checkpoint_seconds=base.checkpoint_seconds)
    elif together:
        fits = fit_candidates(source, cfgs, keys=keys, progress=progress)
    else:
        fits = [fit_dynamics(source, c, keys=keys) for c in progress_bar(cfgs, desc="model selection",
                                                                           unit="model", enabled=progress)]
    table, fitted = [], []
    for i, ((_, label), (model, report)) in enumerate(zip(configs, fits)):
        eps, k = report.val_error["mean"], report.lipschitz_state["p95"]
        table.append({"index": i, "label": label, "epsilon": eps, "lipschitz": k,
                      "objective": bound_objective(technique, eps, k, step), "epochs_run": report.epochs_run})
        fitted.append((model, report))
    best = min(range(len(table)), key=lambda j: table[j]["objective"])
    model, report = fitted[best]
    return SelectionResult(best, model, report, table, technique, step, together)
