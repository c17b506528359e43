"""The suite's eighteen tasks, one record each (see :class:`~torchrl_ccil.suite.TaskSpec`).

Simulators live in :mod:`torchrl_ccil.suite.envs`, experts in :mod:`torchrl_ccil.suite.experts`; a
record names them through :func:`deferred`, so building the registry imports neither
MuJoCo nor MetaWorld. Evaluation noise: n = 0, the paper's level for the task, and one
larger level per task family fixed before any result (locomotion 0.03, MetaWorld 0.01,
drone 0.003; racing: the paper's 2e-4…8e-4 sweep and 0.003).
"""

from __future__ import annotations

import os
from pathlib import Path

from .envs import pendulum
from .envs.gym_tasks import LOCOMOTION, METAWORLD, make_gym_task, metaworld_success
from .experts import expert_weights_path
from .registry import TaskSpec, deferred, register_task

__all__ = ["reference_data_dir"]


def reference_data_dir() -> Path:
    """Where the paper's D4RL subsets live: ``$TORCHRL_CCIL_REFERENCE_DATA`` or ``../shared/data/ccil-reference``."""
    env = os.environ.get("TORCHRL_CCIL_REFERENCE_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ccil-reference"


def _reference(name: str):
    return lambda: reference_data_dir() / name


def _f1tenth_reference() -> Path:
    from .envs.f1tenth import f1tenth_data_dir

    return f1tenth_data_dir() / "f1.pkl"  # the authors' single racing demonstration lives with the track


def _columns(i: int, j: int):
    return lambda observation: (observation[..., i], observation[..., j])


def _make_pendulum(wall: bool):
    def make(batch_size=(), device="cpu", seed=None):
        return pendulum.PendulumEnv(wall=wall, batch_size=batch_size, device=device, seed=seed)

    return make


def _pendulum_truth(wall: bool):
    return lambda: (lambda observation, action: pendulum.transition(observation, action, wall=wall))


def _make_gym(task: str):
    def make(batch_size=(), device="cpu", seed=None, reuse=False):
        return make_gym_task(task, batch_size, device, seed, reuse)

    return make


def _make_drone(task: str):
    def make(batch_size=(), device="cpu", seed=None, **options):
        from .envs.drone import DroneEnv  # MuJoCo: imported when a drone task is built

        return DroneEnv(task, batch_size=batch_size, device=device, seed=seed, **options)

    return make


def _neural_expert(task: str):
    def make():
        path = expert_weights_path(task)
        if not path.exists():
            raise FileNotFoundError(f"no trained expert for {task!r} at {path}: train one with "
                                    f"`python recipes/train_expert.py --task {task}`.")
        return deferred("torchrl_ccil.suite.experts.sac", "load_expert_file")(path)

    return make


# ---------------------------------------------------------------- pendulum (App. E.7)
for _name, _wall, _n, _what in (("pendulum", False, 50, "pendulum swing-up (App. E.7)"),
                                ("pendulum-wall", True, 500, "discontinuous pendulum: elastic wall at θ = π/3")):
    register_task(TaskSpec(
        _name, pendulum.MAX_STEPS, _n, _make_pendulum(_wall),
        deferred("torchrl_ccil.suite.experts.pendulum", "pendulum_expert"),
        pendulum.success, _what, demo_collection="batched", eval_noise=(0.0, 0.01, 0.03),
        ground_truth=_pendulum_truth(_wall), scatter=pendulum.scatter_axes,
        scatter_labels=("θ (rad, π = upright)", "θ̇ (rad/s)"),
    ))

# ---------------------------------------------------------------- MuJoCo locomotion (Gymnasium)
# (demo count: Table 4; paper's noise level; scatter: the torso's angle against its angular velocity)
_LOCOMOTION = {
    "hopper": (25, 0.01, (1, 7), ("torso angle", "torso angular velocity"), "hopper-expert-v2_25.pkl"),
    "walker2d": (20, 0.03, (1, 10), ("torso angle", "torso angular velocity"), "walker2d-expert-v2_20.pkl"),
    "halfcheetah": (50, 0.005, (1, 10), ("torso angle", "torso angular velocity"), None),
    "ant": (10, 1e-4, (0, 13), ("torso height", "torso z velocity"), None),
}
for _name, (_n, _paper_noise, _axes, _labels, _subset) in _LOCOMOTION.items():
    register_task(TaskSpec(
        _name, 1000, _n, _make_gym(_name), _neural_expert(_name), None,
        f"MuJoCo locomotion, Gymnasium {LOCOMOTION[_name][0]}",
        reference=_reference(_subset) if _subset else None, reference_by_default=_subset is not None,
        eval_noise=tuple(sorted({0.0, _paper_noise, 0.03})), reusable=True,
        ground_truth=(lambda _t=_name: deferred("torchrl_ccil.suite.envs.ground_truth", "MujocoGroundTruth")(_t)),
        scatter=_columns(*_axes), scatter_labels=_labels, requires=("gymnasium", "mujoco"), extra="envs",
    ))

# ---------------------------------------------------------------- MetaWorld v3 (MT1, goal observable)
for _name in METAWORLD:
    register_task(TaskSpec(
        _name, 500, 50, _make_gym(_name), (lambda _t=_name: deferred("torchrl_ccil.suite.experts.metaworld",
                                                                     "metaworld_expert")(_t)),
        metaworld_success, f"MetaWorld v3 {_name}-v3 (MT1, goal observable)", eval_noise=(0.0, 3e-4, 0.01),
        reusable=True, scatter=_columns(0, 1), scatter_labels=("hand x", "hand y"),
        no_ground_truth_reason="the 39-dim observation holds object poses but not the arm's joint state or the "
        "objects' velocities, so the simulator cannot be set from it",
        requires=("gymnasium", "mujoco", "metaworld"), extra="metaworld",
    ))

# ---------------------------------------------------------------- drone (Crazyflie in MuJoCo, 240 Hz)
for _name, _what in (("drone-hover", "hover at (0, 0, 0.7)"), ("drone-circle", "circle r = 0.3 m"),
                     ("drone-gate", "fly through the gate")):
    register_task(TaskSpec(
        _name, 4802, 50,
        _make_drone(_name),
        deferred("torchrl_ccil.suite.experts.drone", "drone_expert"),
        deferred("torchrl_ccil.suite.envs.drone", "drone_success", _name), f"Crazyflie in MuJoCo, 240 Hz: {_what}",
        # the executed action is the PID's + 0.1·N(0, 1) RPM, the recorded one is clean
        demo_collection="batched", demo_options={"act_noise": 0.1, "noise_mode": "gaussian"},
        eval_noise=(0.0, 3e-4, 0.003), scatter=_columns(0, 2), scatter_labels=("x (m)", "z (m)"),
        ground_truth=(lambda _t=_name: deferred("torchrl_ccil.suite.envs.drone", "DroneGroundTruth")(_t)),
        requires=("mujoco",), extra="envs",
    ))

# ---------------------------------------------------------------- racing (f1tenth_gym re-implemented)
register_task(TaskSpec(
    "f1tenth", 800, 1,
    (lambda batch_size=(), device="cpu", seed=None, **options:
     deferred("torchrl_ccil.suite.envs.f1tenth", "F1TenthEnv")(batch_size=batch_size, device=device, seed=seed,
                                                               **options)),
    deferred("torchrl_ccil.suite.experts.f1tenth", "f1tenth_expert"),
    deferred("torchrl_ccil.suite.envs.f1tenth", "success"),
    "F1TENTH LiDAR racing on map0 (f1tenth_gym re-implemented, batched)",
    demo_collection="batched", demo_exclude=("state", ("next", "state")),  # the expert reads the true state
    reference=_f1tenth_reference, eval_noise=(0.0, 2e-4, 4e-4, 8e-4, 0.003),
    no_ground_truth_reason="the policy sees a 1080-beam LiDAR scan: the car's state cannot be set from it",
    requires=("scipy", "PIL"), extra="envs",
))

# ---------------------------------------------------------------- DeepMind Control Suite (TorchRL's DMControlEnv)
# experts: SAC by recipes/train_expert.py; demos: 10 trajectories (few enough that BC suffers, as Table 4 does
# for MuJoCo); evaluation noise fixed before any result: n = 0, 0.01, 0.03 (the locomotion family's levels)
# the true step of every DMC task, from its observation (torchrl_ccil/suite/envs/dmc.py; tests/test_dmc.py)
_DMC_TRUTH = {"dmc-cartpole-swingup": "CartpoleGroundTruth", "dmc-reacher-easy": "ReacherGroundTruth",
              "dmc-finger-spin": "FingerGroundTruth", "dmc-walker-walk": "WalkerGroundTruth"}


def _make_dmc(task: str):
    def make(batch_size=(), device="cpu", seed=None, reuse=False):
        from .envs.dmc import make_dmc

        return make_dmc(task, batch_size, device, seed, reuse)

    return make


# success where the reward is an event that a good policy holds (reacher on target): envs.dmc.rewarded_tail.
# Finger spin's event (spinner above 15 rad/s) is not held even by its 814-return expert: the finger flicks the
# spinner, which slows below the line between flicks (75-88 % of the last 100 steps rewarded, 0 of 10 episodes on
# all of them), so finger spin has no natural threshold and reports return only, like cartpole and walker.
_DMC_SUCCESS = {"dmc-reacher-easy": deferred("torchrl_ccil.suite.envs.dmc", "rewarded_tail")}

for _name in ("dmc-cartpole-swingup", "dmc-reacher-easy", "dmc-finger-spin", "dmc-walker-walk"):
    register_task(TaskSpec(
        _name, 1000, 10, _make_dmc(_name), _neural_expert(_name), _DMC_SUCCESS.get(_name),
        f"DeepMind Control {_name[4:].replace('-', ' ')} (TorchRL DMControlEnv, observations concatenated)",
        demo_collection="batched", eval_noise=(0.0, 0.01, 0.03), reusable=True,
        ground_truth=deferred("torchrl_ccil.suite.envs.dmc", _DMC_TRUTH[_name]),
        scatter=_columns(0, 1), scatter_labels=("observation[0]", "observation[1]"), requires=("dm_control",),
        extra="envs",
    ))
