"""Crazyflie drone tasks (hover, circle, fly-through-gate), simulated in MuJoCo, batched.

A faithful re-implementation of the authors' gym-pybullet-drones fork (``../shared/docs/
domains-drone-racing.md`` §A), which does not install here (PyBullet). Model file:
``assets/cf2x.xml`` (``cf2x_gate.xml`` adds the gate). Choices, where the originals leave
them open (§C.1), are marked *choice*.

- Physics at 240 Hz, control at 240 Hz (``aggregate_phy_steps=1``), gravity 9.8. Each rotor
  pushes ``kf·rpm²`` along body z at its prop (±0.028, ±0.028); the yaw torque is
  ``km·(−rpm0² + rpm1² − rpm2² + rpm3²)``; Bullet's default base damping (K1 = K2 = 0.04:
  force ``−m·v·(K1 + K2‖v‖)``, torque ``−I·ω·(K1 + K2‖ω‖)`` in the body frame) is applied too.
  All three through ``xfrc_applied`` (MuJoCo actuators are linear in ctrl). MuJoCo's
  semi-implicit Euler, like Bullet's. No drone–ground contact (as the fork).
- Observation: the 20-dim state the authors used (``getDroneStateVector``): position,
  quaternion **x, y, z, w**, roll/pitch/yaw (Bullet's extrinsic XYZ), world-frame linear and
  angular velocity (MuJoCo's free-joint angular velocity is body-frame: rotated), the last
  applied RPMs (zero after a reset).
- Action: raw RPMs, unclipped (faithful); the spec is the box [0, MAX_RPM] (for
  disturbance sampling only; the env does not clip).
- Episode: 4802 steps (done when step/240 > 20, checked before the increment), no crash
  termination. Start (0, 0, 0.1125) + N(0, 0.002) on x, y, max(0, N(0, 0.002)) on z, linear
  and angular velocity N(0, 0.005) per axis, level attitude.
- Tasks: ``hover``: goal (0, 0, 0.7) + N(0, 0.002)³ (*choice*: 0.7, the goal of the commit
  CCIL's setup.py pins; the fork's CCIL branch uses 1.0), via points ramp from the start to
  the goal over the first 85 % of 4800, reward −‖goal − pos‖². ``circle``: r = |0.3 +
  N(0, 0.002)|, via point i = start + (r, 0, 0) + (−r·cos θi, r·sin θi, 0.1), θi =
  2.05π·i/4800, reward −‖via_i − pos‖². ``gate``: goal (0, −1.8, 0.45) + N(0, 0.002) on x, y
  and N(0, 0.001) on z, ramp over 80 %, reward −‖goal − pos‖².
- The current via point is exposed as ``target`` (the expert's input), ``contact`` flags a
  drone–gate contact. Success (the original defines none; *choice*): hover within 5 cm of the
  goal for the last second; circle mean tracking error < 5 cm after the first second; gate
  crossing y = −1 inside the opening (|x| < 0.275, 0 < z < 0.49) without any contact.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ...validation import OptionError

__all__ = [
    "drone_success",
    "DRONE_TASKS",
    "DroneEnv",
    "HOVER_RPM",
    "MAX_RPM",
    "quat_to_matrix",
    "quat_to_rpy",
]

ASSETS = Path(__file__).parent / "assets"
G, MASS, KF, KM, ARM = 9.8, 0.027, 3.16e-10, 7.94e-12, 0.0397
INERTIA = (1.4e-5, 1.4e-5, 2.17e-5)
HOVER_RPM = math.sqrt(G * MASS / (4 * KF))
MAX_RPM = math.sqrt(2.25 * G * MASS / (4 * KF))
PROPS = ((0.028, 0.028), (-0.028, 0.028), (-0.028, -0.028), (0.028, -0.028))
DAMPING = 0.04  # Bullet's btMultiBody default linear and angular damping (K1 = K2)
FREQ, EPISODE_SEC, TRAJ_STEPS = 240, 20, 4800
EPISODE_STEPS = 4802
DRONE_TASKS = ("drone-hover", "drone-circle", "drone-gate")


# success thresholds (the original defines none): hover within 5 cm of the goal for the last
# second; circle tracking error under 5 cm after the first second; gate crossed inside the opening
SUCCESS_RADIUS = 0.05
GATE_OPENING = {"half_width": 0.275, "z_low": 0.0, "z_high": 0.49, "y": -1.0}


def drone_success(task: str):
    """``rollout [E, T] -> bool [E]`` for a drone task (thresholds above, 240 steps = 1 s)."""

    def success(rollout: TensorDictBase) -> torch.Tensor:
        pos, target = rollout.get(("next", "observation"))[..., :3], rollout.get("target")
        if task == "drone-hover":
            return ((pos[..., -240:, :] - target[..., -240:, :]).norm(dim=-1) < SUCCESS_RADIUS).all(-1)
        if task == "drone-circle":
            return (pos[..., 240:, :] - target[..., 240:, :]).norm(dim=-1).mean(-1) < SUCCESS_RADIUS
        g = GATE_OPENING
        y = pos[..., 1]
        cross = (y[..., :-1] > g["y"]) & (y[..., 1:] <= g["y"])
        x, z = pos[..., 1:, 0], pos[..., 1:, 2]
        inside = cross & (x.abs() < g["half_width"]) & (z > g["z_low"]) & (z < g["z_high"])
        touched = rollout.get(("next", "contact")).reshape(*rollout.shape, -1).any(-1).any(-1)
        return inside.any(-1) & ~touched

    return success


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` from quaternions ``[..., 4]`` in x, y, z, w order."""
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)


def quat_to_rpy(q: torch.Tensor) -> torch.Tensor:
    """Roll, pitch, yaw (Bullet's ``getEulerFromQuaternion``) from x, y, z, w quaternions."""
    x, y, z, w = q.unbind(-1)
    roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = torch.asin((2 * (w * y - z * x)).clamp(-1, 1))
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return torch.stack([roll, pitch, yaw], -1)


class DroneEnv(EnvBase):
    """``batch_size=[n]`` Crazyflies stepped together by ``mujoco.rollout`` (see the module doc).

    The physics state of every drone lives in one array (``mjSTATE_FULLPHYSICS`` rows; the
    :attr:`qpos` / :attr:`qvel` views), and each step is one ``rollout`` call over the whole
    batch with the rotor forces as ``xfrc_applied`` controls: no Python loop per drone.

    Examples:
        >>> env = DroneEnv("drone-hover", batch_size=[2], seed=0)
        >>> env.rollout(3)["observation"].shape
        torch.Size([2, 3, 20])
    """

    batch_locked = True

    def __init__(self, task: str = "drone-hover", *, batch_size=(), device="cpu", seed: int | None = None,
                 hover_z: float = 0.7) -> None:
        if task not in DRONE_TASKS:
            raise OptionError(f"unknown drone task {task!r}; choose one of {DRONE_TASKS}.")
        try:
            import mujoco
        except ImportError as e:
            raise ImportError("the drone tasks need mujoco: pip install 'torchrl_ccil[envs]'.") from e
        from mujoco import rollout as mj_rollout

        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self._mj, self._rollout = mujoco, mj_rollout.rollout
        self.task, self.hover_z = task, float(hover_z)
        xml = "cf2x_gate.xml" if task == "drone-gate" else "cf2x.xml"
        self.model = mujoco.MjModel.from_xml_path(str(ASSETS / xml))
        self.n = int(np.prod(self.batch_size)) if len(self.batch_size) else 1
        self.body = self.model.body("drone").id
        self._mj_state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._mj_control_spec = mujoco.mjtState.mjSTATE_XFRC_APPLIED
        self._scratch = mujoco.MjData(self.model)  # resets are built here, then copied into the state array
        self._rollout_data = mujoco.MjData(self.model)
        self._S = np.zeros((self.n, mujoco.mj_stateSize(self.model, self._mj_state_spec)))
        nq, nv = self.model.nq, self.model.nv
        self._qpos_cols, self._qvel_cols = slice(1, 1 + nq), slice(1 + nq, 1 + nq + nv)  # after `time`
        self._touch = self.model.sensor("hull_touch").adr[0]
        self._rng = np.random.default_rng(seed)
        shape = self.batch_size
        f32 = dict(dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, 20), **f32),
            target=Unbounded(shape=(*shape, 3), **f32),
            contact=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            shape=shape,
        )
        self.action_spec = Bounded(low=0.0, high=MAX_RPM, shape=(*shape, 4), **f32)
        self.reward_spec = Unbounded(shape=(*shape, 1), **f32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            shape=shape,
        )
        self._step_count = np.zeros(self.n, dtype=np.int64)
        self._last_rpm = np.zeros((self.n, 4))
        self._via = np.zeros((self.n, TRAJ_STEPS, 3))
        self._goal = np.zeros((self.n, 3))
        self._contact = np.zeros(self.n, dtype=bool)
        self._props = np.asarray(PROPS)
        self._inertia = np.asarray(INERTIA)

    # -------------------------------------------------------------- task definition
    @property
    def qpos(self) -> np.ndarray:
        """``[n, 7]`` view of every drone's position and quaternion (w, x, y, z: MuJoCo's order)."""
        return self._S[:, self._qpos_cols]

    @property
    def qvel(self) -> np.ndarray:
        """``[n, 6]`` view of every drone's world linear and body angular velocity."""
        return self._S[:, self._qvel_cols]

    def _new_episode(self, i: int) -> None:
        rng, d = self._rng, self._scratch
        self._mj.mj_resetData(self.model, d)
        start = np.array([rng.normal(0, 0.002), rng.normal(0, 0.002), 0.1125 + max(0.0, rng.normal(0, 0.002))])
        d.qpos[:3], d.qpos[3:7] = start, (1.0, 0.0, 0.0, 0.0)
        d.qvel[:3] = rng.normal(0, 0.005, 3)
        d.qvel[3:6] = rng.normal(0, 0.005, 3)  # level attitude: body frame = world frame
        self._mj.mj_forward(self.model, d)
        self._mj.mj_getState(self.model, d, self._S[i], self._mj_state_spec)
        steps = np.arange(TRAJ_STEPS)
        if self.task == "drone-circle":
            r = abs(0.3 + rng.normal(0, 0.002))
            th = 2.05 * math.pi * steps / TRAJ_STEPS
            via = start + np.array([r, 0, 0]) + np.stack([-r * np.cos(th), r * np.sin(th), np.full_like(th, 0.1)], -1)
            goal = via[-1]
        else:
            if self.task == "drone-hover":
                goal, frac = np.array([0.0, 0.0, self.hover_z]) + rng.normal(0, 0.002, 3), 0.85
            else:
                goal = np.array([0.0, -1.8, 0.45]) + np.array([rng.normal(0, 0.002), rng.normal(0, 0.002),
                                                               rng.normal(0, 0.001)])
                frac = 0.8
            ramp = int(frac * TRAJ_STEPS)
            alpha = np.minimum(steps / ramp, 1.0)[:, None]
            via = start + alpha * (goal - start)
        self._via[i], self._goal[i] = via, goal
        self._step_count[i] = 0
        self._last_rpm[i] = 0.0
        self._contact[i] = False

    # -------------------------------------------------------------- state
    def _state_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        qpos, qvel = self.qpos, self.qvel
        return qpos[:, :3], qpos[:, [4, 5, 6, 3]], qvel[:, :3], qvel[:, 3:6]  # pos, quat xyzw, v, ω_body

    def _observation(self) -> torch.Tensor:
        pos, quat, vel, w_body = (torch.as_tensor(a, dtype=torch.float64) for a in self._state_arrays())
        rot = quat_to_matrix(quat)
        w_world = (rot @ w_body.unsqueeze(-1)).squeeze(-1)
        obs = torch.cat([pos, quat, quat_to_rpy(quat), vel, w_world, torch.as_tensor(self._last_rpm)], -1)
        return obs.to(torch.float32)

    def _out(self, reward=None, done=None) -> TensorDict:
        shape = self.batch_size
        idx = np.minimum(self._step_count, TRAJ_STEPS - 1)
        target = torch.as_tensor(self._via[np.arange(self.n), idx], dtype=torch.float32)
        out = TensorDict(
            observation=self._observation().reshape(*shape, 20).to(self.device),
            target=target.reshape(*shape, 3).to(self.device),
            contact=torch.as_tensor(self._contact).reshape(*shape, 1).to(self.device),
            batch_size=shape, device=self.device,
        )
        d = torch.zeros(*shape, 1, dtype=torch.bool, device=self.device) if done is None else done
        out.set("done", d)
        out.set("terminated", torch.zeros_like(d))
        out.set("truncated", d.clone())
        if reward is not None:
            out.set("reward", reward.reshape(*shape, 1).to(self.device))
        return out

    # -------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys():
            rows = tensordict.get("_reset").reshape(self.n).nonzero().squeeze(-1).tolist()
        else:
            rows = range(self.n)
        for i in rows:
            self._new_episode(i)
        return self._out()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        rpm = tensordict.get("action").reshape(self.n, 4).detach().cpu().to(torch.float64).numpy()
        pos, quat, vel, w_body = self._state_arrays()
        rot = quat_to_matrix(torch.as_tensor(quat)).numpy()
        f = KF * rpm ** 2  # [n, 4] thrust per rotor, body z
        torque_b = np.stack([
            (f * self._props[:, 1]).sum(-1), -(f * self._props[:, 0]).sum(-1),
            KM * (-rpm[:, 0] ** 2 + rpm[:, 1] ** 2 - rpm[:, 2] ** 2 + rpm[:, 3] ** 2),
        ], -1)
        # Bullet's default damping on the base (body-frame angular velocity, world-frame linear)
        speed = np.linalg.norm(vel, axis=-1, keepdims=True)
        wn = np.linalg.norm(w_body, axis=-1, keepdims=True)
        force_w = rot[:, :, 2] * f.sum(-1, keepdims=True) - MASS * vel * DAMPING * (1 + speed)
        torque_b = torque_b - self._inertia * w_body * DAMPING * (1 + wn)
        torque_w = np.einsum("nij,nj->ni", rot, torque_b)
        control = np.zeros((self.n, 1, 6 * self.model.nbody))
        control[:, 0, 6 * self.body:6 * self.body + 3] = force_w
        control[:, 0, 6 * self.body + 3:6 * self.body + 6] = torque_w
        state, sensordata = self._rollout(self.model, self._rollout_data, self._S, control,
                                          control_spec=self._mj_control_spec, nstep=1)
        self._S = np.ascontiguousarray(state[:, 0])
        self._contact |= sensordata[:, 0, self._touch] > 0
        self._last_rpm = rpm
        # done when step/240 > 20, checked before the increment: 4802 steps
        done = self._step_count / FREQ > EPISODE_SEC
        idx = np.minimum(self._step_count, TRAJ_STEPS - 1)
        pos_new = self.qpos[:, :3]
        ref = self._via[np.arange(self.n), idx] if self.task == "drone-circle" else self._goal
        reward = -((ref - pos_new) ** 2).sum(-1)
        self._step_count += 1
        shape = self.batch_size
        return self._out(torch.as_tensor(reward, dtype=torch.float32),
                         torch.as_tensor(done).reshape(*shape, 1).to(self.device))

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)


class DroneGroundTruth:
    """``(observation [N, 20], action [N, 4]) -> next observation [N, 20]``: the true drone step.

    The 20-dim observation holds the whole simulator state (position, attitude, world
    velocities; the last RPMs are only reported), so the step is exact. One batched
    ``mujoco.rollout`` call per chunk of rows.
    """

    def __init__(self, task: str = "drone-hover", chunk_size: int = 8192) -> None:
        self.task, self.chunk_size = task, int(chunk_size)

    def __call__(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        obs = observation.detach().reshape(-1, 20).cpu().double()
        act = action.detach().reshape(obs.shape[0], 4).cpu().float()
        out = []
        for start in range(0, obs.shape[0], self.chunk_size):
            o, a = obs[start:start + self.chunk_size], act[start:start + self.chunk_size]
            env = DroneEnv(self.task, batch_size=[o.shape[0]])
            env.reset()
            quat_xyzw = o[:, 3:7]
            w_body = (quat_to_matrix(quat_xyzw).transpose(-1, -2) @ o[:, 13:16].unsqueeze(-1)).squeeze(-1)
            env.qpos[:, :3], env.qpos[:, 3:7] = o[:, :3].numpy(), quat_xyzw[:, [3, 0, 1, 2]].numpy()
            env.qvel[:, :3], env.qvel[:, 3:6] = o[:, 10:13].numpy(), w_body.numpy()
            td = TensorDict(action=a.reshape(*env.batch_size, 4), batch_size=env.batch_size)
            out.append(env._step(td)["observation"].reshape(-1, 20))
        return torch.cat(out, 0).to(observation.dtype).to(observation.device).reshape(observation.shape)
