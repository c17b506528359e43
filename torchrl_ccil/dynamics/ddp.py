"""Dynamics training across processes with torch's ``DistributedDataParallel`` (gloo on CPU, nccl on GPUs).

:func:`fit_dynamics_ddp` starts ``world_size`` processes (``torch.multiprocessing.spawn``), each
running :func:`~torchrl_ccil.dynamics.fit_dynamics` inside a process group: the same held-out
split and normalization on every rank, a contiguous shard of the training rows per rank with its
share of the batch (the global batch stays ``batch_size``), gradients averaged by DDP, so every
rank takes the same steps and stops at the same epoch. Rank 0's model and report come back.
"""

from __future__ import annotations

import dataclasses
import socket
import tempfile
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from ..data.transitions import DEFAULT_KEYS, TransitionKeys
from ..validation import OptionError, check_int
from .lipschitz import LearnedSlack, make_regularizer
from .model import ACTIVATIONS, DynamicsModel, ResidualMLP
from .report import DynamicsReport
from .training import DynamicsConfig, fit_dynamics

__all__ = ["fit_dynamics_ddp"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, backend: str, source, cfg: DynamicsConfig, keys, out: str,
            threads: int) -> None:
    torch.set_num_threads(threads)
    dist.init_process_group(backend, init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        if cfg.device.startswith("cuda"):  # one GPU per rank
            cfg = dataclasses.replace(cfg, device=f"cuda:{rank}")
        if rank != 0:  # one progress bar
            cfg = dataclasses.replace(cfg, progress=False)
        model, report = fit_dynamics(source, cfg, keys=keys)
        if rank == 0:
            net = model.residual_net
            reg = report.regularizer
            torch.save({"net": {k: v.cpu() for k, v in net.state_dict().items()},
                        "arch": {"obs_dim": net.obs_dim, "action_dim": net.action_dim,
                                 "hidden_sizes": list(net.hidden_sizes),
                                 "activation": next(k for k, v in ACTIVATIONS.items() if v is net.activation_class)},
                        "report": report.to_dict(),
                        "regularizer": {k: v.cpu() for k, v in reg.state_dict().items()} if reg is not None else {}},
                       out)
    finally:
        dist.destroy_process_group()


def fit_dynamics_ddp(
    source,
    config: DynamicsConfig | None = None,
    *,
    world_size: int = 2,
    backend: str | None = None,
    threads_per_rank: int = 1,
    keys: TransitionKeys = DEFAULT_KEYS,
) -> tuple[DynamicsModel, DynamicsReport]:
    """:func:`fit_dynamics` over ``world_size`` processes with DDP; returns rank 0's model and report.

    ``source`` must be picklable (a TensorDict of transitions, or a ``LazyMemmapStorage``
    buffer whose files every process reads); ``backend`` defaults to ``"nccl"`` for CUDA
    devices and ``"gloo"`` otherwise. Ensembles (``ensemble > 1``) already batch their
    members in one process and are refused.

    Example::

        model, report = fit_dynamics_ddp(demos, DynamicsConfig(hidden_sizes=(512, 512)), world_size=4)
    """
    cfg = config or DynamicsConfig()
    world_size = check_int("world_size", world_size, minimum=1)
    if cfg.ensemble > 1:
        raise OptionError("ensembles train in one process (their members are already batched); use ensemble=1.")
    backend = backend or ("nccl" if cfg.device.startswith("cuda") else "gloo")
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "rank0.pt")
        mp.spawn(_worker, args=(world_size, _free_port(), backend, source, cfg, keys, out, threads_per_rank),
                 nprocs=world_size, join=True)
        saved = torch.load(out, weights_only=True)
    a = saved["arch"]
    net = ResidualMLP(a["obs_dim"], a["action_dim"], hidden_sizes=a["hidden_sizes"], activation=a["activation"])
    net.load_state_dict(saved["net"])
    net.to(cfg.device)
    reg = make_regularizer(cfg.lipschitz_config(), a["obs_dim"] + a["action_dim"])
    if isinstance(reg, LearnedSlack):
        reg.load_state_dict(saved["regularizer"])
    report = DynamicsReport(**saved["report"], regularizer=reg)
    return DynamicsModel(net, keys=keys).eval(), report

