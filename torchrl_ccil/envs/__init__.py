"""Environments by task name, as TorchRL envs, with an optional disturbance.

>>> from torchrl_ccil.envs import make_env
>>> env = make_env("pendulum-wall", batch_size=[4], obs_noise=0.01, act_noise=0.01)
>>> env.rollout(10)["next", "observation"].shape
torch.Size([4, 10, 3])
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torchrl.envs import Compose, EnvBase, InitTracker, RewardSum, StepCounter, TransformedEnv

from ..validation import OptionError, OptionTypeError, check_int
from . import pendulum
from .disturbance import DISTURBANCE_MODES, Disturbance
from .gym_tasks import LOCOMOTION, METAWORLD, make_gym_task
from .pendulum import PendulumEnv

__all__ = ["DISTURBANCE_MODES", "LOCOMOTION", "METAWORLD", "TASKS", "Disturbance", "PendulumEnv", "TaskSpec", "make_env", "task_spec"]


@dataclass(frozen=True)
class TaskSpec:
    """What the library knows about a task: its episode length, demo count and success test.

    ``success(rollout)`` maps a rollout TensorDict ``[E, T]`` to a bool ``[E]`` (``None`` if
    the task defines no success).
    """

    name: str
    max_steps: int
    num_trajectories: int
    make_base: Callable[..., EnvBase]
    success: Callable | None = None
    description: str = ""
    demo_options: dict = field(default_factory=dict)  # make_env options used when collecting demonstrations
    reusable: bool = False  # make_base takes ``reuse=``: its simulators are expensive to build (gymnasium tasks)
    # ``() -> step``: the true ``step(observation [N, d], action [N, a]) -> next observation``,
    # with an optional ``step.unclipped(observation) -> bool [N]`` for rows it determines;
    # ``None`` where a state cannot be set from an observation (label audits say so)
    ground_truth: Callable[[], Callable] | None = None
    no_ground_truth_reason: str = ""
    # ``observation [N, d] -> (x [N], y [N])`` and the axis names, for label scatter plots
    scatter: Callable | None = None
    scatter_labels: tuple[str, str] = ("observation[0]", "observation[1]")


def _pendulum_success(rollout) -> torch.Tensor:
    """Upright (|θ − π| < 0.1) for each of the last 100 steps (2 s) of the episode."""
    up = rollout.get(("next", "upright")).squeeze(-1)
    return up[..., -100:].all(-1)


def _metaworld_success(rollout) -> torch.Tensor:
    """MetaWorld's ``info["success"]`` at any step of the episode (the usual MetaWorld metric)."""
    return rollout.get(("next", "success")).reshape(*rollout.shape, -1).any(-1).any(-1)


def _pendulum_truth(wall: bool):
    return lambda: (lambda observation, action: pendulum.transition(observation, action, wall=wall))


def _pendulum_axes(observation: torch.Tensor):
    return pendulum.angle(observation), observation[..., 2]


def _mujoco_truth(task: str):
    def make():
        from .ground_truth import MujocoGroundTruth

        return MujocoGroundTruth(task)

    return make


def _column_axes(i: int, j: int):
    return lambda observation: (observation[..., i], observation[..., j])


_PENDULUM_AXES = {"scatter": _pendulum_axes, "scatter_labels": ("θ (rad, π = upright)", "θ̇ (rad/s)")}
TASKS: dict[str, TaskSpec] = {
    "pendulum": TaskSpec(
        "pendulum", pendulum.MAX_STEPS, 50,
        lambda batch_size=(), device="cpu", seed=None: PendulumEnv(batch_size=batch_size, device=device, seed=seed),
        _pendulum_success, "pendulum swing-up (App. E.7)", ground_truth=_pendulum_truth(False), **_PENDULUM_AXES,
    ),
    "pendulum-wall": TaskSpec(
        "pendulum-wall", pendulum.MAX_STEPS, 500,
        lambda batch_size=(), device="cpu", seed=None: PendulumEnv(wall=True, batch_size=batch_size, device=device, seed=seed),
        _pendulum_success, "discontinuous pendulum: elastic wall at θ = π/3", ground_truth=_pendulum_truth(True),
        **_PENDULUM_AXES,
    ),
}
# label scatter axes per locomotion task: the torso's angle against its angular velocity
_LOCOMOTION_AXES = {
    "hopper": (1, 7, ("torso angle", "torso angular velocity")),
    "walker2d": (1, 10, ("torso angle", "torso angular velocity")),
    "halfcheetah": (1, 10, ("torso angle", "torso angular velocity")),
    "ant": (0, 13, ("torso height", "torso z velocity")),
}
# Table 4's demonstration counts; Hopper/Walker2d come as the paper's D4RL subsets
for _task, (_id, _), _n in zip(LOCOMOTION, LOCOMOTION.values(), (25, 20, 50, 10)):
    TASKS[_task] = TaskSpec(
        _task, 1000, _n,
        lambda batch_size=(), device="cpu", seed=None, reuse=False, _t=_task: make_gym_task(_t, batch_size, device, seed, reuse),
        None, f"MuJoCo locomotion, Gymnasium {_id}", reusable=True, ground_truth=_mujoco_truth(_task),
        scatter=_column_axes(*_LOCOMOTION_AXES[_task][:2]), scatter_labels=_LOCOMOTION_AXES[_task][2],
    )
def _f1tenth_success(rollout) -> torch.Tensor:
    """Survived all 800 control steps: no collision (the paper's Table 2 success)."""
    return ~rollout.get(("next", "collision")).reshape(*rollout.shape, -1).any(-1).any(-1)


def _make_f1tenth(batch_size=(), device="cpu", seed=None, **options):
    from .f1tenth import F1TenthEnv

    return F1TenthEnv(batch_size=batch_size, device=device, seed=seed, **options)


def _make_drone(task):
    def make(batch_size=(), device="cpu", seed=None, **options):
        from .drone import DroneEnv

        return DroneEnv(task, batch_size=batch_size, device=device, seed=seed, **options)

    return make


def _drone_truth(task):
    def make():
        from .drone import DroneGroundTruth

        return DroneGroundTruth(task)

    return make


def _drone_success(task):
    def success(rollout) -> torch.Tensor:
        obs = rollout.get(("next", "observation"))
        pos, target = obs[..., :3], rollout.get("target")
        if task == "drone-hover":  # within 5 cm of the goal for the last second
            return ((pos[..., -240:, :] - target[..., -240:, :]).norm(dim=-1) < 0.05).all(-1)
        if task == "drone-circle":  # mean tracking error after the first second under 5 cm
            return (pos[..., 240:, :] - target[..., 240:, :]).norm(dim=-1).mean(-1) < 0.05
        # gate: crosses y = -1 inside the opening, never touching the gate
        y = pos[..., 1]
        cross = (y[..., :-1] > -1.0) & (y[..., 1:] <= -1.0)
        x, z = pos[..., 1:, 0], pos[..., 1:, 2]
        inside = cross & (x.abs() < 0.275) & (z > 0.0) & (z < 0.49)
        touched = rollout.get(("next", "contact")).reshape(*rollout.shape, -1).any(-1).any(-1)
        return inside.any(-1) & ~touched

    return success


for _task, _what in (("drone-hover", "hover at (0, 0, 0.7)"), ("drone-circle", "circle r = 0.3 m"),
                     ("drone-gate", "fly through the gate")):
    # demonstrations: the executed action is the PID's + 0.1·N(0, 1) RPM, the recorded one is clean
    TASKS[_task] = TaskSpec(_task, 4802, 50, _make_drone(_task), _drone_success(_task),
                            f"Crazyflie in MuJoCo, 240 Hz: {_what}",
                            demo_options={"act_noise": 0.1, "noise_mode": "gaussian"},
                            scatter=_column_axes(0, 2), scatter_labels=("x (m)", "z (m)"),
                            ground_truth=_drone_truth(_task))

TASKS["f1tenth"] = TaskSpec(
    "f1tenth", 800, 1, _make_f1tenth, _f1tenth_success,
    "F1TENTH LiDAR racing on map0 (f1tenth_gym re-implemented, batched)",
    no_ground_truth_reason="the policy sees a 1080-beam LiDAR scan: the car's state cannot be set from it",
)
for _task in METAWORLD:
    TASKS[_task] = TaskSpec(
        _task, 500, 50,
        lambda batch_size=(), device="cpu", seed=None, reuse=False, _t=_task: make_gym_task(_t, batch_size, device, seed, reuse),
        _metaworld_success, f"MetaWorld v3 {_task}-v3 (MT1, goal observable)", reusable=True,
        scatter=_column_axes(0, 1), scatter_labels=("hand x", "hand y"),
        no_ground_truth_reason="the 39-dim observation holds object poses but not the arm's joint state or the "
        "objects' velocities, so the simulator cannot be set from it",
    )


def task_spec(task: str) -> TaskSpec:
    if not isinstance(task, str):
        raise OptionTypeError(f"task must be a task name (a string), got {task!r}; known tasks: {sorted(TASKS)}.")
    if task not in TASKS:
        raise OptionError(f"unknown task {task!r}; known tasks: {sorted(TASKS)}.")
    return TASKS[task]


def _check_batch_size(batch_size) -> torch.Size:
    if isinstance(batch_size, bool):
        raise OptionTypeError(f"batch_size must be () or a list of positive ints such as [100], got {batch_size!r}.")
    if isinstance(batch_size, int):
        batch_size = [batch_size]
    if isinstance(batch_size, (str, bytes)) or not hasattr(batch_size, "__iter__"):
        raise OptionTypeError(f"batch_size must be () or a list of positive ints such as [100], got {batch_size!r}.")
    return torch.Size([check_int("batch_size entry", b, minimum=1) for b in batch_size])


def make_env(
    task: str,
    *,
    batch_size=(),
    device: str | torch.device = "cpu",
    seed: int | None = None,
    obs_noise: float = 0.0,
    act_noise: float = 0.0,
    noise_mode: str = "mix",
    max_steps: int | None = None,
    reuse: bool = False,
    **options,
) -> TransformedEnv:
    """Build a task by name as a TorchRL env (float32 observations, episodes of the task's length).

    Args:
        task: a name in :data:`TASKS` (``pendulum``, ``pendulum-wall``, ``hopper``,
            ``walker2d``, ``halfcheetah``, ``ant``, the MetaWorld names such as ``coffee-pull``).
        batch_size: batch of independent episodes simulated together (batched envs only).
        seed: seeds the reset distribution and the disturbance noise.
        obs_noise, act_noise, noise_mode: sensor/actuator disturbance of size ``n``
            (``"mix"``: ``(1 − n)·x + n·u``, the authors'; ``"gaussian"``: ``x + n·N(0, I)``).
        max_steps: episode length (default: the task's).
        reuse: keep expensive simulators (gymnasium/MetaWorld vector envs) of an earlier
            call with the same task and batch, reseeded by ``seed``. For sequential use
            only: envs built with ``reuse=True`` share simulators, never step two at once.
        **options: task-specific options (e.g. ``f1tenth``: ``fixed_reward``,
            ``full_scan``, ``lidar_noise``, ``start_noise``).
    """
    spec = task_spec(task)
    batch_size = _check_batch_size(batch_size)
    if seed is not None:
        seed = check_int("seed", seed)
    if spec.reusable:
        options["reuse"] = bool(reuse)
    try:
        base = spec.make_base(batch_size=batch_size, device=device, seed=seed, **options)
    except TypeError as e:
        if options and "unexpected keyword" in str(e):
            raise OptionError(f"task {task!r} does not take the option(s) {sorted(options)}: {e}") from e
        raise
    transforms = [StepCounter(max_steps or spec.max_steps), InitTracker(), RewardSum()]
    if obs_noise or act_noise:
        transforms.append(Disturbance(obs_noise, act_noise, mode=noise_mode, seed=seed))
    if isinstance(base, TransformedEnv):  # e.g. a Gymnasium env already in DoubleToFloat: extend, don't nest
        for t in transforms:
            base.append_transform(t)
        return base
    return TransformedEnv(base, Compose(*transforms))


def _register_gym() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium is an optional extra
        return
    for env_id, wall in (("torchrl_ccil/Pendulum-v0", False), ("torchrl_ccil/PendulumWall-v0", True)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="torchrl_ccil.envs.pendulum:PendulumGymEnv", kwargs={"wall": wall})


_register_gym()
