"""The task suite: the paper's tasks (envs, experts, demonstrations, evaluation), apart from the core.

The core (``dynamics/``, ``labels/``, ``augment.py``, ``data/``) knows no task; this
package knows all of them, through one registry (:class:`TaskSpec` records in
:mod:`~torchrl_ccil.suite.tasks`). Simulators live in :mod:`torchrl_ccil.suite.envs`, expert
policies in :mod:`torchrl_ccil.suite.experts`. Arrows go from the suite to the core, never back.

>>> from torchrl_ccil.suite import TASKS, make_env, make_expert
>>> len(TASKS)  # the paper's 18 and four DeepMind Control tasks
22
>>> env = make_env("pendulum", batch_size=[2], seed=0)
>>> env.rollout(5, policy=make_expert("pendulum"))["action"].shape
torch.Size([2, 5, 1])

The suite's demonstrations are also a TorchRL dataset prefix:
``torchrl.data.datasets.load_dataset("ccil:hopper", allow_pickle=True)`` is
``load_demos("hopper", allow_pickle=True)``.
"""

from . import tasks as _tasks  # noqa: F401  (registers the suite's tasks)
from .dataset_tasks import data_defaults, dataset_task
from .demos import load_demos, reference_data_dir, reference_tasks
from .environments import make_env
from .evaluation import EvalResult, evaluate, expert_evaluation, expert_mean_return, normalized_score
from .experts import make_expert
from .registry import TASKS, TaskSpec, deferred, register_task, task_spec


def _register_with_torchrl() -> None:
    """``torchrl.data.datasets.load_dataset("ccil:<task>", ...)`` → :func:`load_demos` (TorchRL's extension point)."""
    from torchrl.data.datasets import register_dataset

    register_dataset("ccil", "torchrl_ccil.suite.demos:load_demos", replace=True)


_register_with_torchrl()

__all__ = [
    "TASKS",
    "EvalResult",
    "TaskSpec",
    "data_defaults",
    "dataset_task",
    "deferred",
    "evaluate",
    "expert_evaluation",
    "expert_mean_return",
    "load_demos",
    "make_env",
    "make_expert",
    "normalized_score",
    "reference_data_dir",
    "reference_tasks",
    "register_task",
    "task_spec",
]
