"""Corrective labels for a batch of transitions: targets, solve, reject, bound.

=================  ================  ===========  ======================  =============
technique          action used       target       label next state        distance
=================  ================  ===========  ======================  =============
backtrack (Eq.1)   expert ``a_t``    ``s_t``      ``s_t``                 ‖s_G − s_t‖
disturbed (Eq.2)   ``a_t + Δ``       ``s_{t+1}``  ``s_{t+1}``             ‖s_G − s_t‖
=================  ================  ===========  ======================  =============
"""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass, fields

import torch
from tensordict import TensorDict

from ..data.transitions import DEFAULT_KEYS
from ..dynamics.functional import ResidualFunction
from ..validation import OptionError, OptionTypeError, check_bool, check_choice, check_float, check_int
from .bounds import BoundConstants, backtrack_bound, disturbed_action_bound
from .layout import CCIL_KEY, CORRECTIVE_KEY, FATES, label_field_names
from .solvers import SOLVERS, solve

__all__ = ["TECHNIQUES", "LabelConfig", "LabelCounts", "as_action_bounds", "corrective_labels", "label_tensordict",
           "label_tensors"]

TECHNIQUES = ("backtrack", "disturbed_action")


@dataclass
class LabelConfig:
    """How labels are made.

    Attributes:
        technique: ``backtrack`` (Eq. 1) or ``disturbed_action`` (Eq. 2).
        solver: ``one_step`` (backward Euler, one model call), ``newton`` (exact root) or
            ``fixed_point`` (exact root by the Anderson-accelerated backward-Euler fixed
            point, Newton where it does not contract; same tolerance as ``newton``).
        epsilon: keep a label only if ``‖s_G − s_t‖ ≤ epsilon`` (``None``: no distance test).
        num_labels: action perturbations per transition (``disturbed_action``).
        delta: std δ of the action perturbation ``Δ ~ N(0, δ²I)``.
        tol, max_iter: the exact solvers' stopping rule on ``‖x + f(x, a) − s_target‖``.
        compute_residual: for ``one_step``, spend a second model call to report each
            label's residual (``NaN`` otherwise; the disturbed-action bound then omits it).
        bound_lipschitz: ``report`` (the model report's percentile constants) or ``exact``
            (per-label Jacobian norms at ``(s_G, a)``; about ten forward passes per label).
        bound_percentile: which percentile of the report's ε and constants the bounds use.
        max_disagreement: with an ensemble model, reject labels where its members' spread
            (normalized units) exceeds this (``None``: no test; counted as ``uncertain``).
    """

    technique: str = "backtrack"
    solver: str = "one_step"
    epsilon: float | None = None
    num_labels: int = 20
    delta: float = 1e-4
    tol: float = 1e-5
    max_iter: int = 50
    compute_residual: bool = True
    bound_lipschitz: str = "report"
    bound_percentile: int = 95
    max_disagreement: float | None = None

    def __post_init__(self) -> None:
        check_choice("technique", self.technique, TECHNIQUES)
        check_choice("solver", self.solver, SOLVERS)
        self.num_labels = check_int("num_labels", self.num_labels, minimum=1)
        self.max_iter = check_int("max_iter", self.max_iter, minimum=1)
        check_bool("compute_residual", self.compute_residual)
        if isinstance(self.bound_percentile, bool) or not isinstance(self.bound_percentile, numbers.Integral):
            raise OptionTypeError(f"bound_percentile must be one of 50, 90, 95, 99, 100 (an int), got "
                                  f"{self.bound_percentile!r}.")
        self.epsilon = check_float("epsilon", self.epsilon, minimum=0.0, strict_minimum=True, allow_none=True)
        if self.num_labels < 1:
            raise OptionError(f"num_labels must be >= 1, got {self.num_labels}.")
        self.delta = check_float("delta", self.delta, minimum=0.0)
        self.max_disagreement = check_float("max_disagreement", self.max_disagreement, minimum=0.0,
                                            strict_minimum=True, allow_none=True)
        self.tol = check_float("tol", self.tol, minimum=0.0, strict_minimum=True)
        if self.bound_lipschitz not in ("report", "exact"):
            raise OptionError(f"bound_lipschitz must be 'report' or 'exact', got {self.bound_lipschitz!r}.")
        if self.bound_percentile not in (50, 90, 95, 99, 100):
            raise OptionError("bound_percentile must be one of 50, 90, 95, 99, 100.")


def as_action_bounds(bounds) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """``(low, high)`` as two tuples of floats, from a pair of numbers / sequences / tensors or a TorchRL spec.

    A TorchRL ``Bounded`` spec (e.g. ``env.action_spec``) gives its ``space.low`` / ``space.high``.
    A number bounds every action dim alike (``(-1.0, 1.0)``); a sequence gives one bound per dim.

    Examples:
        >>> as_action_bounds((-1.0, 1.0))
        ((-1.0,), (1.0,))
        >>> as_action_bounds(([-2.0, -1.0], [2.0, 1.0]))
        ((-2.0, -1.0), (2.0, 1.0))
    """
    return _as_box(bounds, "action_bounds", "action", infinite=False)


def as_state_bounds(bounds) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """Like :func:`as_action_bounds`, for the states the env can be in; ``±inf`` marks an unbounded dim.

    A TorchRL spec with a box (``env.observation_spec["observation"]``, where ``Bounded``) gives its
    ``space.low`` / ``space.high``: MetaWorld's, for example, bounds the hand position and the gripper.

    Examples:
        >>> as_state_bounds(([-1.0, float("-inf")], [1.0, float("inf")]))
        ((-1.0, -inf), (1.0, inf))
    """
    return _as_box(bounds, "state_bounds", "observation", infinite=True)


def _as_box(bounds, name: str, what: str, infinite: bool) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    if bounds is None:
        return None
    space = getattr(bounds, "space", None)
    if space is not None and hasattr(space, "low") and hasattr(space, "high"):
        bounds = (space.low, space.high)
    elif hasattr(bounds, "shape") and hasattr(bounds, "is_in"):  # a spec without a box (Unbounded, Categorical)
        raise OptionTypeError(f"{name} got a {type(bounds).__name__} spec, which has no box: pass a "
                              f"Bounded spec or (low, high).")
    if not isinstance(bounds, (tuple, list)) or len(bounds) != 2:
        raise OptionTypeError(f"{name} must be (low, high) or a TorchRL Bounded spec, got {bounds!r}.")
    try:
        low, high = (torch.as_tensor(b, dtype=torch.float64).detach().cpu().reshape(-1) for b in bounds)
    except (TypeError, ValueError, RuntimeError) as e:
        raise OptionTypeError(f"{name} must hold numbers, got {bounds!r} ({e}).") from None
    if low.numel() != high.numel() and 1 not in (low.numel(), high.numel()):
        raise OptionError(f"{name}: low has {low.numel()} values and high {high.numel()}; give one per "
                          f"{what} dim (or one number for every dim).")
    low, high = torch.broadcast_tensors(low, high)
    if infinite:
        if low.isnan().any() or high.isnan().any():
            raise OptionError(f"{name} holds NaN (low {low.tolist()}, high {high.tolist()}): use ±inf for an "
                              f"unbounded {what} dim.")
    elif not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise OptionError(f"{name} must be finite, got low {low.tolist()}, high {high.tolist()}: leave "
                          f"{name}=None for unbounded {what}s.")
    if (low > high).any():
        dim = int((low > high).nonzero()[0])
        raise OptionError(f"{name}: low > high at {what} dim {dim} ({low[dim].item()} > {high[dim].item()}).")
    return tuple(low.tolist()), tuple(high.tolist())


@dataclass
class LabelCounts:
    """How many labels were generated, accepted, and why the others were not.

    ``rejected``: solved but farther than ε from the expert state. ``unconverged``: the
    solver did not reach its tolerance. ``nonfinite``: a step produced NaN/inf.
    ``unusable``: the source row has no real next state (D4RL's zeroed done rows).
    ``discontinuous``: the source row lies where the slack model found the dynamics
    discontinuous (Eq. 8), so the model is not trusted around it. ``uncertain``: an
    ensemble's members disagree at the label by more than ``max_disagreement``. ``infeasible``:
    the label's state lies outside ``state_bounds`` (a state the env can never be in).
    """

    generated: int = 0
    accepted: int = 0
    rejected: int = 0
    unconverged: int = 0
    nonfinite: int = 0
    unusable: int = 0
    discontinuous: int = 0
    uncertain: int = 0
    infeasible: int = 0

    def __iadd__(self, other: "LabelCounts") -> "LabelCounts":
        for f in fields(self):  # not asdict(): this runs on every sampled batch
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        return self

    @classmethod
    def from_tally(cls, generated: int, tally: torch.Tensor) -> "LabelCounts":
        """From ``generated`` and a tally ``[NUM_FATES]`` in :data:`~torchrl_ccil.labels.layout.FATES` order."""
        return cls(int(generated), *(int(v) for v in tally.tolist()))

    @property
    def acceptance_rate(self) -> float:
        return self.accepted / self.generated if self.generated else float("nan")

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class LabelSummary:
    """Where the accepted labels lie and how well their solve hit its target: running sums over labels.

    ``distance_mean``: mean ``‖s_G − s_t‖`` (the label's offset from its expert state).
    ``residual_mean``: mean ``‖s_G + f(s_G, a) − s_target‖`` (how far the solve itself missed its
    target in the model; NaN where residuals were not computed). ``solver_share`` is their ratio:
    the part of a label's offset that is the solver's own error rather than the displacement the
    technique asked for. Near 0 the labels are what they claim; around 0.5 and above most of each
    offset is the one-step approximation's error (it evaluates ``f`` at the target state, not at
    ``s_G``), which the exact solvers (``"newton"``, ``"fixed_point"``) remove. Measured on the
    results table's seed-40 labels: 0.19–0.31 on Hopper, Walker2d and the pendulum, 0.66–0.88 on
    coffee-pull, coffee-push, HalfCheetah and Ant (``results/table/reading.md``).

    Examples:
        >>> summary = LabelSummary(labels=2, distance_sum=4.0, residual_sum=1.0)
        >>> summary.distance_mean, summary.residual_mean, summary.solver_share
        (2.0, 0.5, 0.25)
    """

    labels: int = 0
    distance_sum: float = 0.0
    residual_sum: float = 0.0
    clipped: int = 0
    beyond_data: int = 0

    def __iadd__(self, other: "LabelSummary") -> "LabelSummary":
        self.labels += other.labels
        self.distance_sum += other.distance_sum
        self.residual_sum += other.residual_sum
        self.clipped += other.clipped
        self.beyond_data += other.beyond_data
        return self

    @classmethod
    def of(cls, distance: torch.Tensor, residual: torch.Tensor, clipped: int = 0,
           beyond_data: int = 0) -> "LabelSummary":
        """From the accepted labels' ``("ccil", "distance")`` and ``("ccil", "residual")``, how many of them had
        their disturbed action clipped into ``action_bounds``, and how many have an action outside the
        demonstrations' range (``DynamicsReport.action_range``: the model's extrapolation)."""
        return cls(int(distance.numel()), float(distance.double().sum()), float(residual.double().sum()),
                   int(clipped), int(beyond_data))

    @property
    def distance_mean(self) -> float:
        return self.distance_sum / self.labels if self.labels else float("nan")

    @property
    def residual_mean(self) -> float:
        return self.residual_sum / self.labels if self.labels else float("nan")

    @property
    def solver_share(self) -> float:
        d = self.distance_mean
        return self.residual_mean / d if self.labels and d > 0 else float("nan")

    @property
    def clipped_share(self) -> float:
        """The share of accepted labels whose disturbed action was clipped into ``action_bounds``."""
        return self.clipped / self.labels if self.labels else float("nan")

    @property
    def beyond_data_share(self) -> float:
        """The share of accepted labels whose action lies outside the demonstrations' action range."""
        return self.beyond_data / self.labels if self.labels else float("nan")

    def to_dict(self) -> dict[str, float]:
        return {"labels": self.labels, "distance_sum": self.distance_sum, "residual_sum": self.residual_sum,
                "clipped": self.clipped, "beyond_data": self.beyond_data}


# the tally's order is the schema's fate order (labels/layout.py): one definition, checked here
assert tuple(f.name for f in fields(LabelCounts))[1:] == FATES


def label_tensors(
    f: ResidualFunction,
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor | None,
    config: LabelConfig,
    constants: BoundConstants,
    *,
    usable: torch.Tensor | None = None,
    trusted: torch.Tensor | None = None,
    source_index: torch.Tensor | None = None,
    draws: int | None = None,
    generator: torch.Generator | None = None,
    action_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
    state_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Candidate labels as plain tensors ``[M, ...]`` (see :func:`corrective_labels`), and their tally.

    ``action_bounds``: the env's action box ``(low, high)`` (:func:`as_action_bounds`); a disturbed
    action ``a_t + Δ`` is clipped into it before the solve, so every label's action is one the env can
    execute (an env clips what it is given: a label solved for an action outside its box claims a motion
    the env never makes), and ``clipped`` marks those labels. ``None``: actions as drawn.
    ``state_bounds``: the states the env can be in (:func:`as_state_bounds`); a label whose state
    ``s_G`` lies outside them is never accepted (fate ``infeasible``). ``None``: no test.

    Keys: ``observation`` (s_G), ``action``, ``next_observation`` (the target), the
    schema's per-label fields (:data:`~torchrl_ccil.labels.layout.LABEL_FIELDS`),
    ``accepted`` and ``fate`` (int8 codes in :data:`~torchrl_ccil.labels.layout.FATES`
    order). The tally is an int64 device tensor ``[NUM_FATES]`` (no host sync here; see
    :meth:`LabelCounts.from_tally`). The transform path assembles these directly, without
    an intermediate TensorDict.
    """
    n, d = obs.shape
    dev = obs.device
    if source_index is None:
        source_index = torch.arange(n, device=dev)
    if usable is None:
        usable = torch.ones(n, dtype=torch.bool, device=dev)
    if trusted is None:
        trusted = torch.ones(n, dtype=torch.bool, device=dev)
    clipped = None
    if config.technique == "backtrack":
        k = 1
        ref, act, target = obs, action, obs
        delta_norm = torch.zeros(n, device=dev)
    else:
        if next_obs is None:
            raise OptionError("disturbed_action labels need ('next', 'observation').")
        k = draws or config.num_labels
        ref = obs.repeat_interleave(k, 0)
        target = next_obs.repeat_interleave(k, 0)
        noise = torch.randn(n * k, action.shape[-1], device=dev, generator=generator)
        dist_act = config.delta * noise
        base = action.repeat_interleave(k, 0)
        act = base + dist_act
        if action_bounds is not None:  # the action the env will execute; the bound uses the Δ it got
            low, high = (torch.tensor(b, dtype=act.dtype, device=dev) for b in action_bounds)
            if low.numel() not in (1, act.shape[-1]):
                raise OptionError(f"action_bounds has {low.numel()} values per side but the actions have "
                                  f"{act.shape[-1]} dims.")
            clipped = ((act < low) | (act > high)).any(-1)
            act = torch.maximum(torch.minimum(act, high), low)
            dist_act = act - base
        delta_norm = dist_act.norm(dim=-1)
        usable = usable.repeat_interleave(k, 0)
        trusted = trusted.repeat_interleave(k, 0)
        source_index = source_index.repeat_interleave(k, 0)
    # Newton starts at the expert state s_t (the authors' choice); one-step ignores x0
    sol = solve(
        config.solver, f, target, act, ref,
        tol=config.tol, max_iter=config.max_iter, compute_residual=config.compute_residual,
    )
    x = sol.x
    finite = torch.isfinite(x).all(-1) & torch.isfinite(act).all(-1)
    if config.solver != "one_step" or config.compute_residual:
        finite &= torch.isfinite(sol.residual)
    distance = (x - ref).norm(dim=-1)
    within = torch.ones_like(finite) if config.epsilon is None else distance <= config.epsilon
    converged = sol.converged & finite
    spread = getattr(f, "disagreement", None)
    disagreement = None  # an optional field: only an ensemble has an estimate of its own error
    if spread is not None:  # its members' spread at the label (at s_t where the solve diverged)
        # at x itself when every solve is finite (one host sync): the solver's last model call was there
        if bool(finite.all()):  # (finite covers the action too)
            disagreement = spread(x, act)
        else:
            disagreement = spread(torch.where(finite[:, None], x, ref), torch.nan_to_num(act))
    if config.max_disagreement is None:
        certain = torch.ones_like(finite)
    else:
        if spread is None:
            raise OptionError("max_disagreement needs an ensemble dynamics model (ensemble=K with K >= 2).")
        certain = disagreement <= config.max_disagreement
    if state_bounds is None:
        feasible = torch.ones_like(finite)
    else:
        low, high = (torch.tensor(b, dtype=x.dtype, device=dev) for b in state_bounds)
        if low.numel() not in (1, d):
            raise OptionError(f"state_bounds has {low.numel()} values per side but the observations have {d} dims.")
        feasible = ((x >= low) & (x <= high)).all(-1)  # NaN compares False: such rows are nonfinite first
    accepted = finite & converged & within & usable & trusted & certain & feasible

    if config.bound_lipschitz == "exact":
        k_s, k_a = _exact_constants(f, torch.where(finite[:, None], x, ref), act)
    else:
        k_s, k_a = constants.lipschitz_state, constants.lipschitz_action
    if config.technique == "backtrack":
        bound = backtrack_bound(constants.epsilon, k_s, distance)
    else:
        res = torch.nan_to_num(sol.residual, nan=0.0)
        bound = disturbed_action_bound(k_a, k_s, delta_norm, distance, res)

    # each candidate counts once, under the first reason in this order
    unusable = ~usable
    discontinuous = usable & ~trusted
    considered = usable & trusted
    # each candidate's fate as a code (the LabelCounts order after `generated`), and all counts
    # in one device tensor: read (one host sync) only when asked
    by_fate = {
        "accepted": accepted,
        "rejected": considered & finite & converged & ~within,
        "unconverged": considered & finite & ~converged,
        "nonfinite": considered & ~finite,
        "unusable": unusable,
        "discontinuous": discontinuous,
        "uncertain": considered & finite & converged & within & ~certain,
        "infeasible": considered & finite & converged & within & certain & ~feasible,
    }
    fates = torch.stack([by_fate[name] for name in FATES])
    tally = fates.sum(1)
    fate = fates.to(torch.int8).argmax(0).to(torch.int8)  # exactly one row of `fates` is set per candidate
    out = {
        "observation": x, "action": act, "next_observation": target, "distance": distance,
        "residual": sol.residual, "bound": bound, "converged": converged,
        "source_index": source_index.to(torch.int64), "accepted": accepted, "iterations": sol.iterations,
        "fate": fate,
    }
    if disagreement is not None:
        out["disagreement"] = disagreement
    if clipped is not None:  # not a schema field: counted in LabelSummary.clipped, never written
        out["clipped"] = clipped
    return out, tally


def corrective_labels(*args, **kwargs) -> tuple[TensorDict, LabelCounts]:
    """Candidate labels for a batch of transitions, with per-label diagnostics.

    Same arguments as :func:`label_tensors`. Returns every candidate (accepted or not) as a
    TensorDict ``[M]`` in the label layout (:func:`label_tensordict`), plus
    ``("ccil", "accepted")``; ``M = N`` for backtrack and ``N·draws`` for disturbed action
    (``draws`` defaults to ``config.num_labels``), ordered row-major (all draws of row 0 first).
    """
    t, tally = label_tensors(*args, **kwargs)
    return label_tensordict(t, accepted=True), LabelCounts.from_tally(t["observation"].shape[0], tally)


def label_tensordict(t: dict[str, torch.Tensor], *, keys=None, accepted: bool = False) -> TensorDict:
    """Solver tensors (:func:`label_tensors`) as labels in the buffer's layout, ``[M]``.

    ``keys``: a :class:`~torchrl_ccil.data.TransitionKeys` naming where observation, action
    and next observation go (default: TorchRL's). ``accepted``: keep ``("ccil", "accepted")``.

    Examples:
        >>> import torch
        >>> from torchrl_ccil.data import TransitionKeys
        >>> t = {"observation": torch.zeros(2, 3), "action": torch.zeros(2, 1), "next_observation": torch.ones(2, 3),
        ...      "distance": torch.zeros(2), "residual": torch.zeros(2), "bound": torch.ones(2),
        ...      "converged": torch.ones(2, dtype=torch.bool), "source_index": torch.arange(2),
        ...      "iterations": torch.ones(2, dtype=torch.int32)}
        >>> td = label_tensordict(t, keys=TransitionKeys(observation="state", next_observation=("next", "state")))
        >>> td["next", "state"].shape, bool(td["is_corrective"].all())
        (torch.Size([2, 3]), True)
    """
    keys = keys or DEFAULT_KEYS
    m = t["observation"].shape[0]
    names = label_field_names(t) + (("accepted",) if accepted else ())
    out = TensorDict(
        {CORRECTIVE_KEY: torch.ones(m, dtype=torch.bool, device=t["observation"].device),
         CCIL_KEY: TensorDict({k: t[k] for k in names}, batch_size=[m])},
        batch_size=[m],
    )
    out.set(keys.observation, t["observation"])
    out.set(keys.action, t["action"])
    out.set(keys.next_observation, t["next_observation"])
    return out


def _exact_constants(f: ResidualFunction, x: torch.Tensor, a: torch.Tensor, chunk: int = 4096):
    ks, ka = [], []
    for lo in range(0, x.shape[0], chunk):
        Js, Ja = f.jacobians(x[lo : lo + chunk], a[lo : lo + chunk])
        ks.append(torch.linalg.matrix_norm(Js.detach(), ord=2))
        ka.append(torch.linalg.matrix_norm(Ja.detach(), ord=2))
    return torch.cat(ks), torch.cat(ka)
