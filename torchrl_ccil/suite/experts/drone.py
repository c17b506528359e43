"""The drone expert: gym-pybullet-drones' DSLPIDControl (position + attitude loops), batched.

Gains and structure as in ``../shared/docs/domains-drone-racing.md`` §A.6: a position PID
gives the thrust vector (its z-body component → PWM), a desired attitude with body z along
it and yaw 0, and an attitude PID on the rotation error with the finite-difference rate
error; the CF2X mixer, PWM clipped to [20000, 65535], RPM = 0.2685·PWM + 4070.3. The target
is the env's current via point (``target``), target velocity 0 as the demo script passes.

*Choice* (§C.1.5): the controller's integrals and last attitude reset at every episode start
(read from ``is_init``); the original never resets them across its demo episodes.

>>> expert = drone_expert()
>>> expert.in_keys
['observation', 'target', 'is_init']
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

__all__ = ["DSLPIDControl", "drone_expert"]

P_FOR, I_FOR, D_FOR = (0.4, 0.4, 1.25), (0.05, 0.05, 0.05), (0.2, 0.2, 0.5)
P_TOR, I_TOR, D_TOR = (70000.0, 70000.0, 60000.0), (0.0, 0.0, 500.0), (20000.0, 20000.0, 12000.0)
PWM2RPM_SCALE, PWM2RPM_CONST, MIN_PWM, MAX_PWM = 0.2685, 4070.3, 20000.0, 65535.0
MIXER = ((0.5, -0.5, -1.0), (0.5, 0.5, 1.0), (-0.5, 0.5, -1.0), (-0.5, -0.5, 1.0))


def _euler_xyz_from_matrix(r: torch.Tensor) -> torch.Tensor:
    """Intrinsic 'XYZ' Euler angles (scipy's ``as_euler('XYZ')``) of rotation matrices."""
    b = torch.asin(r[..., 0, 2].clamp(-1, 1))
    a = torch.atan2(-r[..., 1, 2], r[..., 2, 2])
    c = torch.atan2(-r[..., 0, 1], r[..., 0, 0])
    return torch.stack([a, b, c], -1)


def _matrix_from_euler_xyz(e: torch.Tensor) -> torch.Tensor:
    """``Rx(a) @ Ry(b) @ Rz(c)`` (scipy's ``from_euler('XYZ')``)."""
    a, b, c = e.unbind(-1)
    ca, sa, cb, sb, cc, sc = a.cos(), a.sin(), b.cos(), b.sin(), c.cos(), c.sin()
    return torch.stack([
        cb * cc, -cb * sc, sb,
        ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb,
        sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb,
    ], -1).reshape(*e.shape[:-1], 3, 3)


class DSLPIDControl(nn.Module):
    """``(observation [n, 20], target [n, 3], is_init [n, 1])`` → RPMs ``[n, 4]``; keeps per-env PID state."""

    def __init__(self, dt: float = 1 / 240) -> None:
        super().__init__()
        from ..envs.drone import KF, MASS, G

        self.dt, self.kf, self.gravity = dt, KF, G * MASS
        for name, v in (("p_for", P_FOR), ("i_for", I_FOR), ("d_for", D_FOR), ("p_tor", P_TOR), ("i_tor", I_TOR),
                        ("d_tor", D_TOR), ("mixer", MIXER)):
            self.register_buffer(name, torch.tensor(v, dtype=torch.float64))
        self.int_pos = self.int_rpy = self.last_rpy = None

    def forward(self, observation: torch.Tensor, target: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
        from ..envs.drone import quat_to_matrix

        shape = observation.shape[:-1]
        obs = observation.reshape(-1, 20).to(torch.float64)
        tgt = target.reshape(-1, 3).to(torch.float64)
        n = obs.shape[0]
        init = is_init.reshape(n).bool()
        if self.int_pos is None or self.int_pos.shape[0] != n:
            self.int_pos = torch.zeros(n, 3, dtype=torch.float64)
            self.int_rpy = torch.zeros(n, 3, dtype=torch.float64)
            self.last_rpy = torch.zeros(n, 3, dtype=torch.float64)
        z = torch.zeros_like(self.int_pos)
        self.int_pos = torch.where(init[:, None], z, self.int_pos)
        self.int_rpy = torch.where(init[:, None], z, self.int_rpy)
        self.last_rpy = torch.where(init[:, None], z, self.last_rpy)
        pos, quat, rpy, vel = obs[:, 0:3], obs[:, 3:7], obs[:, 7:10], obs[:, 10:13]
        rot = quat_to_matrix(quat)
        # ---- position loop
        pos_e, vel_e = tgt - pos, -vel
        ip = (self.int_pos + pos_e * self.dt).clamp(-2.0, 2.0)
        ip = torch.cat([ip[:, :2], ip[:, 2:].clamp(-0.15, 0.15)], -1)
        self.int_pos = ip
        thrust_vec = self.p_for * pos_e + self.i_for * ip + self.d_for * vel_e
        thrust_vec = thrust_vec + torch.tensor([0.0, 0.0, self.gravity], dtype=torch.float64)
        scalar = (thrust_vec * rot[:, :, 2]).sum(-1).clamp_min(0.0)
        thrust = (torch.sqrt(scalar / (4 * self.kf)) - PWM2RPM_CONST) / PWM2RPM_SCALE
        z_ax = thrust_vec / thrust_vec.norm(dim=-1, keepdim=True)
        x_c = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(n, 3)  # target yaw 0
        y_ax = torch.linalg.cross(z_ax, x_c)
        y_ax = y_ax / y_ax.norm(dim=-1, keepdim=True)
        x_ax = torch.linalg.cross(y_ax, z_ax)
        target_rot = torch.stack([x_ax, y_ax, z_ax], -1)  # columns
        target_euler = _euler_xyz_from_matrix(target_rot)
        # ---- attitude loop
        rd = _matrix_from_euler_xyz(target_euler)
        rot_e_m = rd.transpose(-1, -2) @ rot - rot.transpose(-1, -2) @ rd
        rot_e = torch.stack([rot_e_m[:, 2, 1], rot_e_m[:, 0, 2], rot_e_m[:, 1, 0]], -1)
        rate_e = -(rpy - self.last_rpy) / self.dt
        self.last_rpy = rpy
        ir = (self.int_rpy - rot_e * self.dt).clamp(-1500.0, 1500.0)
        ir = torch.cat([ir[:, :2].clamp(-1.0, 1.0), ir[:, 2:]], -1)
        self.int_rpy = ir
        torques = (-self.p_tor * rot_e + self.d_tor * rate_e + self.i_tor * ir).clamp(-3200.0, 3200.0)
        pwm = (thrust[:, None] + torques @ self.mixer.T).clamp(MIN_PWM, MAX_PWM)
        rpm = PWM2RPM_SCALE * pwm + PWM2RPM_CONST
        return rpm.to(observation.dtype).reshape(*shape, 4)


def drone_expert() -> TensorDictModule:
    """The DSL PID expert (reads ``observation``, ``target``, ``is_init``; writes ``action``)."""
    return TensorDictModule(DSLPIDControl(), in_keys=["observation", "target", "is_init"], out_keys=["action"])
