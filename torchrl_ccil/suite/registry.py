"""The task registry: one :class:`TaskSpec` record per task, and nothing else.

Everything task-specific the suite needs — how to build the (batched) env, the expert,
where demonstrations come from, success, the evaluation-noise levels, the ground-truth
step for label audits, the label-scatter axes — is a field of the task's record, so
``make_env``, ``make_expert``, ``load_demos``, ``evaluate`` and the label audit never
branch on a task name. Adding a task is adding one record (:func:`register_task`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..validation import OptionError, OptionTypeError

__all__ = ["TASKS", "TaskSpec", "deferred", "register_task", "task_spec"]


@dataclass(frozen=True)
class TaskSpec:
    """What the suite knows about one task.

    Attributes:
        name: the task's name (``make_env(name)``).
        max_steps: episode length.
        num_trajectories: the default demonstration count (the paper's Table 4).
        make_base: ``(batch_size=, device=, seed=, **options) -> EnvBase`` (plus ``reuse=``
            when ``reusable``): the simulator, before the suite's step counter and disturbance.
        make_expert: ``() -> TensorDictModule`` (``observation`` → ``action``).
        success: ``rollout [E, T] -> bool [E]``; ``None`` if the task defines none. ``evaluate`` stops
            once every episode has ended, so ``T`` is ``max_steps`` unless all ``E`` ended before it; each
            env's steps after its first ``done`` belong to a reset episode.
        description: one line for tables and ``--help``.
        demo_collection: ``"batched"`` (fixed-length episodes of a batched env: one
            ``Collector`` batch holds them all) or ``"sequential"`` (one env whose episodes
            may end early: collect until enough have ended).
        demo_options: ``make_env`` options used when collecting demonstrations.
        demo_exclude: keys dropped from collected demonstrations (what the policy does not see).
        reference: ``() -> Path`` of a published demonstration file (a pickle), if any.
        reference_by_default: ``load_demos(source="auto")`` reads ``reference`` (the paper's data).
        eval_noise: the evaluation's disturbance levels (n = 0, the paper's, one larger).
        reusable: ``make_base`` takes ``reuse=`` (simulators expensive to build).
        ground_truth: ``() -> step`` with ``step(observation [N, d], action [N, a]) -> next
            observation``, optionally ``step.unclipped(observation) -> bool [N]`` for the rows it
            determines; ``None`` where a state cannot be set from an observation.
        no_ground_truth_reason: why not, shown in label audits.
        scatter: ``observation [N, d] -> (x [N], y [N])`` for label scatter plots.
        scatter_labels: the two axis names.
        requires: modules the task's simulator imports (``"mujoco"``, ``"metaworld"``, ...).
        extra: the ``torchrl_ccil`` extra that installs them (``"envs"``, ``"metaworld"``).
        demos: ``() -> TensorDict`` of the demonstrations themselves (a user's dataset,
            :func:`~torchrl_ccil.suite.dataset_task`) instead of collecting them with the expert; such a
            task has no expert (``make_expert`` raises) and its reference score is the data's own returns.
        demos_fingerprint: changes when ``demos``' data does (part of its cache's name).

    Examples:
        >>> from torchrl_ccil.suite import task_spec
        >>> spec = task_spec("pendulum")
        >>> spec.max_steps, spec.num_trajectories, spec.demo_collection
        (500, 50, 'batched')
    """

    name: str
    max_steps: int
    num_trajectories: int
    make_base: Callable
    make_expert: Callable
    success: Callable | None = None
    description: str = ""
    demo_collection: Literal["batched", "sequential"] = "sequential"
    demo_options: dict = field(default_factory=dict)
    demo_exclude: tuple = ()
    reference: Callable[[], Path] | None = None
    reference_by_default: bool = False
    eval_noise: tuple[float, ...] = (0.0,)
    reusable: bool = False
    ground_truth: Callable[[], Callable] | None = None
    no_ground_truth_reason: str = ""
    scatter: Callable | None = None
    scatter_labels: tuple[str, str] = ("observation[0]", "observation[1]")
    requires: tuple[str, ...] = ()
    extra: str = ""
    demos: Callable | None = None
    demos_fingerprint: str = ""

    def missing_requirement(self) -> str | None:
        """A one-line instruction when a module this task needs is not installed, else ``None`` (imports nothing).

        Examples:
            >>> from torchrl_ccil.suite import task_spec
            >>> task_spec("pendulum").missing_requirement() is None
            True
        """
        import importlib.util

        missing = [m for m in self.requires if importlib.util.find_spec(m) is None]
        if not missing:
            return None
        return (f"the {self.name!r} task needs {', '.join(missing)}: pip install 'torchrl_ccil[{self.extra}]'"
                + (" (it pins mujoco==3.3.0 for MetaWorld)" if self.extra == "metaworld" else ""))


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, *, overwrite: bool = False) -> TaskSpec:
    """Add a task to the suite (``overwrite=True`` replaces one of the same name).

    Examples:
        >>> from torchrl_ccil.suite import TASKS, register_task, task_spec
        >>> from dataclasses import replace
        >>> _ = register_task(replace(task_spec("pendulum"), name="my-pendulum", max_steps=200))
        >>> task_spec("my-pendulum").max_steps
        200
        >>> _ = TASKS.pop("my-pendulum")
    """
    if not isinstance(spec, TaskSpec):
        raise OptionTypeError(f"register_task takes a TaskSpec, got {type(spec).__name__}.")
    if spec.name in TASKS and not overwrite:
        raise OptionError(f"task {spec.name!r} is already registered; pass overwrite=True to replace it.")
    if spec.demo_collection not in ("batched", "sequential"):
        raise OptionError(f"demo_collection must be 'batched' or 'sequential', got {spec.demo_collection!r}.")
    TASKS[spec.name] = spec
    return spec


def task_spec(task: str) -> TaskSpec:
    """The record of ``task``; an unknown name is an error that lists the tasks."""
    if not isinstance(task, str):
        raise OptionTypeError(f"task must be a task name (a string), got {task!r}; known tasks: {sorted(TASKS)}.")
    if task not in TASKS:
        raise OptionError(f"unknown task {task!r}; known tasks: {sorted(TASKS)}.")
    return TASKS[task]


def deferred(module: str, attr: str, *args, **kwargs) -> Callable:
    """``(*call_args) -> module.attr(*args)(*call_args)`` imported on first call.

    Records name their simulators, experts and success tests without importing them, so
    building the registry imports no simulator (MuJoCo, MetaWorld) until a task is used.
    With ``args``/``kwargs`` the attribute is a factory, called once with them.
    """
    target = None

    def call(*call_args, **call_kwargs):
        nonlocal target
        if target is None:
            obj = getattr(importlib.import_module(module), attr)
            target = obj(*args, **kwargs) if (args or kwargs) else obj
        return target(*call_args, **call_kwargs)

    call.__qualname__ = call.__name__ = f"{module.rsplit('.', 1)[-1]}.{attr}"
    return call
