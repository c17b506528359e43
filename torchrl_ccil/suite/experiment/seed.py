"""One seed of a row: its held-out split, its models and labels (built once, cached), each method's policy.

:class:`Seed` is what every cell of one (task, seed) shares: the dynamics models (``CCILAugment.fit``, resumable),
their labels (``CCILAugment.write_labels``, audited in the true simulator, cached in the run directory under a
fingerprint of everything they depend on), and ``run(method, width)``, which trains one method's policy.
:func:`select_width` picks each method's policy width on the development seeds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict

from ...augment import CCILAugment
from ...labels import control_labels, label_novelty, observation_scale
from ...labels.diagnostics import ExtrapolatedActionWarning, ModelSkillWarning
from ..demos import load_demos
from ..environments import make_env
from ..report import atomic_write_json, audit_labels, label_geometry, label_scatter
from .bc import bc_rows, gaussian_mean_norm, rows_buffer, run_eval, train_bc
from .cells import fingerprint, measured_config
from .config import LABEL_KIND, Config, parse_width, selected_options
from .policy import action_box
from .runtime import make_logger

__all__ = ["Seed", "demos_digest", "expert_transitions", "select_width"]


def expert_transitions(cfg: Config, progress: bool = False) -> TensorDict:
    """The task's demonstrations (``cfg.num_trajectories``, ``cfg.demo_seed``) as one TensorDict of the keys the
    recipe reads, copied out of the storage."""
    rb = load_demos(cfg.task, cfg.num_trajectories or None, seed=cfg.demo_seed, allow_pickle=True, progress=progress)
    expert = rb.storage[: len(rb.storage)]
    if cfg.exclude_key and cfg.exclude_key not in expert.keys(True):
        raise SystemExit(f"exclude_key {cfg.exclude_key!r} is not in {cfg.task}'s demonstrations "
                         f"(keys: {sorted(map(str, expert.keys(True, True)))}).")
    return expert.select(*[k for k in ("observation", "action", ("next", "observation"), ("next", "done"),
                                       ("next", "terminated"), ("next", "truncated"), "episode",
                                       cfg.exclude_key or None)
                           if k is not None and k in expert.keys(True)]).clone()


def demos_digest(expert: TensorDict) -> str:
    """The demonstrations' content (sha1): what every cache and resume file built from them is keyed by."""
    h = hashlib.sha1()
    for key in ("observation", "action", ("next", "observation"), ("next", "done")):
        h.update(expert[key].contiguous().numpy().tobytes())
    return h.hexdigest()


class Seed:
    """Everything one seed's cells share: the held-out split, the labels (built once), the models."""

    def __init__(self, cfg: Config, seed: int, expert: TensorDict, run_dir: Path, figure_dir: Path):
        self.cfg, self.seed, self.expert, self.run_dir, self.figure_dir = cfg, seed, expert, run_dir, figure_dir
        n = expert.shape[0]
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
        self.is_val = torch.zeros(n, dtype=torch.bool)
        self.is_val[perm[: int(round(cfg.bc.val_fraction * n))]] = True
        obs = expert["observation"]
        act = expert["action"].float()
        self.obs_stats = (obs.mean(0), obs.std(0), action_box(cfg.task, expert["action"]),
                          (act.min(0).values, act.max(0).values))  # the box, and the demonstrations' own range
        self._labels: dict[str, tuple[TensorDict, dict]] = {}
        self._augs: dict[str, CCILAugment] = {}
        self.demo_digest = demos_digest(expert)  # caches built from other demonstrations are never served

    def label_action_bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The env's action box for CCILAugment(action_bounds=...) when ``clip_label_actions`` is set."""
        return self.obs_stats[2] if self.cfg.clip_label_actions else None

    def label_state_bounds(self):
        """The env's observation spec for CCILAugment(state_bounds=...) when ``bound_label_states`` is set."""
        if not self.cfg.bound_label_states:
            return None
        spec = make_env(self.cfg.task).observation_spec["observation"]
        return spec if hasattr(spec.space, "low") else None  # no box: nothing to bound

    def expert_rows(self) -> dict:
        e = bc_rows(self.expert)
        return {"train": e[~self.is_val], "val": e[self.is_val]}

    def augmenter(self, kind: str) -> CCILAugment:
        cfg = self.cfg
        if kind not in self._augs:
            dyn = dataclasses.asdict(cfg.dynamics)
            for k in ("seed", "progress", "device"):
                dyn.pop(k)
            if kind == "unreg":
                dyn["lipschitz"] = "none"
            if kind == "sel":  # ccil-selected: the bound's choice among the paper's grid
                dyn.update(selected_options(cfg.task, cfg.selection_file))
            labels = dataclasses.asdict(cfg.labels)
            if kind == "ens":  # ccil-filtered: an ensemble of the same model, labels filtered by its spread
                dyn["ensemble"] = cfg.filter_ensemble
                labels["max_disagreement"] = cfg.filter_threshold
            # a killed fit resumes from its own file (named by everything it depends on) instead of starting over
            # (new demonstrations: a new file, not an error)
            digest = fingerprint(dyn, cfg.exclude_key, self.demo_digest)
            dyn["checkpoint"] = str(self.run_dir / "dynamics" / f"{cfg.task}_s{self.seed}_{kind}_{digest}.pt")
            logger = make_logger(cfg.logger, f"dynamics_{kind}_s{self.seed}", self.run_dir)
            aug = CCILAugment(**labels, seed=self.seed, progress=cfg.progress, logger=logger,
                              device=cfg.dynamics.device, exclude_key=cfg.exclude_key or None,
                              action_bounds=self.label_action_bounds(), state_bounds=self.label_state_bounds(),
                              slack_threshold=cfg.slack_threshold, **dyn)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                if cfg.preset == "tiny":  # a smoke test's one-epoch model is not meant to predict
                    warnings.simplefilter("ignore", ModelSkillWarning)
                self._augs[kind] = aug.fit(rows_buffer(self.expert, 512))
            print(f"[bc_ccil] s{self.seed} dynamics ({kind}): {time.perf_counter() - t0:.0f}s, "
                  f"val ε p50 {aug.report.val_error['p50']:.3g}", flush=True)
        return self._augs[kind]

    def labels(self, kind: str) -> tuple[TensorDict, dict]:
        """Accepted labels of the regularized ("reg") or unregularized model, and their record."""
        if kind in self._labels:
            return self._labels[kind]
        # keyed by everything the labels depend on, so a changed config never reads stale labels
        dyn = dataclasses.asdict(self.cfg.dynamics)
        dyn.pop("checkpoint"), dyn.pop("checkpoint_seconds")  # where a fit resumes from, not what it learns
        cfg = self.cfg
        parts = [dyn, dataclasses.asdict(cfg.labels), cfg.num_trajectories, cfg.demo_seed, cfg.audit_rows,
                 cfg.exclude_key, cfg.clip_label_actions, cfg.bound_label_states]
        if cfg.slack_threshold != 0.5:  # the default's caches keep their names (written before the option)
            parts.append(["slack_threshold", cfg.slack_threshold])
        if kind == "ens":
            parts.append([cfg.filter_ensemble, cfg.filter_threshold])
        if kind == "sel":
            parts.append(selected_options(cfg.task, cfg.selection_file))
        digest = fingerprint(*parts)
        path = self.run_dir / "labels" / f"{self.cfg.task}_s{self.seed}_{kind}_{digest}.pt"
        saved = torch.load(path, weights_only=True) if path.exists() else None  # our own file: plain tensors
        if saved is not None and saved.get("demos", self.demo_digest) != self.demo_digest:
            # built from other demonstrations (a retrained expert's): rebuilt, never served. Files written before
            # the digest was kept have none; their demonstrations were checked unchanged when it was added.
            print(f"[bc_ccil] {path.name} was built from other demonstrations: rebuilding it", flush=True)
            saved = None
        if saved is not None:
            labels = TensorDict.from_dict(saved["labels"], batch_size=[int(saved["rows"])])
            info = json.loads(saved["info"])
        else:
            aug = self.augmenter(kind)
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                written = aug.write_labels(rows_buffer(self.expert, 512), progress=self.cfg.progress).storage
            for w in caught:  # advice in the recipe names the recipe's flag
                text = str(w.message)
                if issubclass(w.category, ExtrapolatedActionWarning):
                    text = text.replace("action_bounds=env.action_spec clips them", "--clip-label-actions clips them")
                warnings.warn_explicit(text, w.category, w.filename, w.lineno)
            labels = written[: len(written)] if len(written) else TensorDict({}, batch_size=[0])
            info = {"dynamics": {k: v for k, v in aug.report.to_dict().items() if k != "history"},
                    "label_counts": aug.counts.to_dict(), "label_summary": aug.label_summary.to_dict(),
                    "label_seconds": time.perf_counter() - t0}
            info["audit"] = audit_labels(self.cfg.task, labels, self.expert, self.cfg.audit_rows, seed=self.seed)
            figure = self.figure_dir / f"labels_{kind}.png"
            if not figure.exists():  # one picture per task and model (the first seed to get there), beside the cells
                model = {"reg": "the task's regularized", "unreg": "an unregularized", "ens": "an ensemble's filtered",
                         "sel": "the bound-selected"}.get(kind, kind)
                label_scatter(self.cfg.task, self.expert, labels, figure,
                              title=f"{self.cfg.task}, seed {self.seed}: corrective labels of {model} dynamics model")
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            torch.save({"labels": labels.to_dict(), "rows": labels.shape[0], "info": json.dumps(info),
                        "demos": self.demo_digest}, tmp)
            os.replace(tmp, path)
        info["geometry"] = label_geometry(labels, self.expert)  # afresh: older caches get fields added since
        # what the labels add to the demonstrations: reach (distance to the nearest row) and a different answer
        info["novelty"] = label_novelty(labels, self.expert, seed=self.seed).to_dict() if labels.shape[0] else {}
        self._labels[kind] = (labels, info)
        return labels, info

    def label_rows(self, kind: str, states_only: bool = False, isotropic: bool = False) -> dict:
        """Expert rows plus labels, split by the source row's held-out flag; ``states_only`` / ``isotropic``: the
        labels' control of that name instead (``torchrl_ccil.labels.control_labels``)."""
        labels, _ = self.labels(kind)
        self.isotropic_summary = {"rows": 0}
        if labels.shape[0] == 0:
            rows = self.expert_rows()
            return rows
        lab = bc_rows(labels)
        src = labels["ccil", "source_index"].reshape(-1)
        if states_only or isotropic:
            std = observation_scale(self.expert)
            ctl = control_labels(labels, self.expert, "isotropic" if isotropic else "states", seed=self.seed, std=std)
            if isotropic:  # what the control keeps (the length) and what it changes (the direction)
                source, scale = self.expert["observation"][src], torch.where(std > 0, std, torch.ones_like(std))
                was, now = (lab["observation"] - source) / scale, (ctl["observation"] - source) / scale
                self.isotropic_summary = {
                    "rows": int(src.numel()), "mean_length_std": float(now.norm(dim=-1).mean()),
                    "label_mean_length_std": float(was.norm(dim=-1).mean()),
                    "cosine_with_label_median": float(torch.nn.functional.cosine_similarity(was, now, -1).median())}
            lab.set("observation", ctl["observation"])
            lab.set("action", ctl["action"])
        lab.set("is_corrective", torch.ones(lab.shape, dtype=torch.bool))
        e = bc_rows(self.expert)
        e.set("is_corrective", torch.zeros(e.shape, dtype=torch.bool))
        val_lab = self.is_val[src]
        return {"train": torch.cat([e[~self.is_val], lab[~val_lab]], 0),
                "val": torch.cat([e[self.is_val], lab[val_lab]], 0)}

    def bc_resume(self, method: str, hidden) -> Path:
        """Where one policy's training resumes from: named by everything it depends on (settings, seed, method,
        width, demonstrations), so a file of another configuration is never read."""
        settings = measured_config(dataclasses.asdict(self.cfg))
        digest = fingerprint(settings, method, self.seed, list(hidden), self.demo_digest)
        return self.run_dir / "bc" / f"{self.cfg.task}_s{self.seed}_{method}_{'x'.join(map(str, hidden))}_{digest}.pt"

    def run(self, method: str, hidden, logger):
        """Train one method's policy; returns (policy, record)."""
        cfg, extra = self.cfg, {}
        resume = self.bc_resume(method, hidden)
        if method in ("bc", "noisebc", "noisebc-matched"):
            data, noise = self.expert_rows(), None
            std = self.obs_stats[1].clamp_min(1e-6)
            if method == "noisebc":
                if cfg.bc.noisebc_mode == "uniform_half":  # the authors': half the batch, scale·U[0,1) in std units
                    def noise(x, g):
                        half = torch.rand(x.shape[0], 1, generator=g) < 0.5
                        return x + cfg.bc.noisebc_scale * torch.rand(x.shape, generator=g) * std * half
                else:
                    def noise(x, g):
                        return x + cfg.bc.noisebc_scale * torch.randn(x.shape, generator=g) * std
            elif method == "noisebc-matched":  # mean ‖noise‖ = this seed's mean CCIL label distance
                labels, _ = self.labels("reg")
                dist = float(labels["ccil", "distance"].mean()) if labels.shape[0] else 0.0
                scale = dist / gaussian_mean_norm(self.expert["observation"].shape[-1])
                extra["noise_std"], extra["matched_distance"] = scale, dist

                def noise(x, g):
                    return x + scale * torch.randn(x.shape, generator=g)
            policy, rec = train_bc(cfg, self.seed, hidden, data, self.obs_stats, method, logger, noise=noise,
                                   resume=resume)
        elif method == "ccil-online":
            aug = self.augmenter("reg")
            online_aug = CCILAugment(**dataclasses.asdict(cfg.labels), dynamics=aug.dynamics, seed=self.seed,
                                     label_ratio=cfg.online_label_ratio, progress=False,
                                     action_bounds=self.label_action_bounds(),
                                     state_bounds=self.label_state_bounds(),
                                     cache_labels=cfg.labels.technique == "backtrack")
            data = self.expert_rows()
            rb = rows_buffer(self.expert[~self.is_val], cfg.bc.batch_size // (1 + cfg.online_label_ratio))
            online_aug.fit(rb)  # a given model: measures its ε and constants on the training rows
            rb.append_transform(online_aug)
            policy, rec = train_bc(cfg, self.seed, hidden, data, self.obs_stats, method, logger, online=rb,
                                   resume=resume)
            extra["sample_counts"] = online_aug.sample_counts.to_dict()
        else:
            kind = LABEL_KIND[method]
            data = self.label_rows(kind, states_only=method == "ccil-states", isotropic=method == "ccil-isotropic")
            policy, rec = train_bc(cfg, self.seed, hidden, data, self.obs_stats, method, logger, resume=resume)
            _, info = self.labels(kind)
            if method == "ccil-isotropic":  # not the labels' own states: their audit, geometry and novelty don't apply
                info = {k: v for k, v in info.items() if k not in ("audit", "geometry", "novelty")}
                info["isotropic"] = self.isotropic_summary
            extra.update(info)
        rec["train_rows"] = int(data["train"].shape[0])
        return policy, rec | extra


def select_width(cfg: Config, method: str, seeds: dict, expert, run_dir: Path, select_dir: Path):
    """The policy width for ``method``: best mean return on the development seeds (cells kept in ``select_dir``)."""
    current = measured_config(dataclasses.asdict(cfg))
    if len(cfg.bc.hidden_candidates) == 1:
        return parse_width(cfg.bc.hidden_candidates[0]), {}
    scores = {}
    for name in cfg.bc.hidden_candidates:
        hidden, vals = parse_width(name), []
        for s in cfg.select_seeds:
            path = select_dir / f"{cfg.task}_s{s}_{method}_{name}.json"
            if path.exists():
                cell = json.loads(path.read_text())
            else:
                seed = seeds.setdefault(s, Seed(cfg, s, expert, run_dir, select_dir.parent))
                logger = make_logger(cfg.logger, f"select_{method}_{name}_s{s}", run_dir)
                policy, rec = seed.run(method, hidden, logger)
                kept = ("hidden", "steps_run", "best_step", "best_val_loss")
                partial = seed.bc_resume(method, hidden).with_suffix(f".eval{cfg.eval.select_episodes}.json")
                cell = {"task": cfg.task, "seed": s, "method": method,
                        "eval": run_eval(cfg, policy, s, cfg.eval.select_episodes, partial),
                        "bc": {k: v for k, v in rec.items() if k in kept}, "config": current,
                        "demos": seed.demo_digest}
                atomic_write_json(path, cell)
            vals.append(sum(v["return_mean"] for v in cell["eval"].values()) / len(cell["eval"]))
        scores[name] = sum(vals) / len(vals)
    best = max(scores, key=scores.get)
    return parse_width(best), {"scores": scores, "seeds": list(cfg.select_seeds)}
