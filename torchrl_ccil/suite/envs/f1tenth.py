"""F1TENTH LiDAR racing (the paper's racing domain), batched in torch.

A faithful re-implementation of f1tenth_gym (@cd56335) as the CCIL authors ran it
(``../shared/docs/domains-drone-racing.md`` §B), because f1tenth_gym does not install
here and its per-car NumPy/numba loop would make the paper's 100 episodes × 10 seeds per
method slow. Everything is batched over cars: the single-track model, the LiDAR ray
marching and the expert.

- Vehicle: CommonRoad single-track model with f1tenth_gym's default parameters, kinematic
  below |v| = 0.5 m/s, RK4 at dt = 0.01 s; the speed/steering low-level ``pid``; the
  two-physics-step steering delay; ``reset`` runs one zero-action physics step, like
  ``F110Env.reset``. Action (steer, v_des) in [−0.4189, 0.4189] × [−5, 20], repeated for 5
  physics steps (20 Hz control); 800 control steps (40 s).
- LiDAR: 1080 beams over 4.7 rad, 30 m range, ray marching on the Euclidean distance
  transform of the map image (flipped, binarized at ≤ 128, eps 1e-4, the 2000-bin angle
  table and the out-of-map lookup of the original), Gaussian noise σ = 0.01 m from
  ``default_rng(12345)`` restarted at every reset (every episode sees the same noise
  sequence, as in the original).
- Collision: iTTC (0 ≤ (range − d_side)/(v·cos θ) < 0.005 s) with the original's box
  (half-width 0.155 m, half-wheelbase 0.1651 m); a collision zeroes v, ψ̇, β and ends
  the episode; so does a state the model integrates to a non-finite value (reversing at speed:
  flagged ``diverged``, the car stopped at its last finite state). Lap counting is not
  implemented: two laps of map0 take 82 s > 40 s.
- Observation (62): [speed, every 18th beam of the last scan (60), collision flag].
- Reward (``speed_reward``): v − 5·|v_xy|·[collision] − 0.05·v²·|tan δ_cmd| − 0.5·|v_y|
  − 0.1·|δ_cmd − δ_prev|. As the authors ran it, v_y = 0 and v was already zeroed on a
  collision, so the skid and collision terms are always 0 (``fixed_reward=False``, the
  default); ``fixed_reward=True`` uses v_y = v·sin β and the pre-collision speed.
- Starts: a uniform centerline point, heading to the next point + U(±15°), position
  offsets U(±0.2·w·|sin ψ|), U(±0.2·w·|cos ψ|) with w = 0.5 (the original's sampler),
  seeded here (the original's was not).

The track files (``map0.png``/``.yaml``/``_centerline.csv``) are read from
``$TORCHRL_CCIL_F1TENTH_DATA`` or ``../shared/data/f1tenth`` (never copied into the package).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = [
    "success",
    "F1TenthEnv",
    "Track",
    "VehicleParams",
    "f1tenth_data_dir",
    "load_track",
    "pure_pursuit_action",
]

OBS_DIM = 62
NUM_BEAMS, FOV, MAX_RANGE, LIDAR_STD = 1080, 4.7, 30.0, 0.01
OBS_BEAMS = torch.arange(0, NUM_BEAMS, 18)  # 60 beams, −2.350 … +2.276 rad
THETA_DIS, RAY_EPS = 2000, 1e-4
DT, ACTION_REPEAT, MAX_STEPS = 0.01, 5, 800
TTC_THRESH = 0.005


@dataclass(frozen=True)
class VehicleParams:
    """f1tenth_gym's default vehicle parameters (the CCIL wrapper passes none)."""

    mu: float = 1.0489
    C_Sf: float = 4.718
    C_Sr: float = 5.4562
    lf: float = 0.15875
    lr: float = 0.17145
    h: float = 0.074
    m: float = 3.74
    I: float = 0.04712  # noqa: E741
    s_min: float = -0.4189
    s_max: float = 0.4189
    sv_min: float = -3.2
    sv_max: float = 3.2
    v_switch: float = 7.319
    a_max: float = 9.51
    v_min: float = -5.0
    v_max: float = 20.0
    width: float = 0.31
    length: float = 0.58


def success(rollout: TensorDictBase) -> torch.Tensor:
    """Survived all 800 control steps: no collision (the paper's Table 2 success), ``[E]``."""
    return ~rollout.get(("next", "collision")).reshape(*rollout.shape, -1).any(-1).any(-1)


def f1tenth_data_dir() -> Path:
    env = os.environ.get("TORCHRL_CCIL_F1TENTH_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3].parent / "shared" / "data" / "f1tenth"


@dataclass
class Track:
    """A map: distance transform (metres, [H, W], rows flipped like f1tenth_gym), origin, centerline."""

    dt: torch.Tensor
    resolution: float
    origin: tuple[float, float, float]
    centerline: torch.Tensor  # [P, 4]: x, y, w_right, w_left

    @property
    def height(self) -> int:
        return self.dt.shape[0]

    @property
    def width(self) -> int:
        return self.dt.shape[1]


@lru_cache(maxsize=4)
def load_track(name: str = "map0", folder: str | None = None) -> Track:
    """Load ``<name>.png/.yaml/_centerline.csv`` and build the distance transform as f1tenth_gym does."""
    try:
        from PIL import Image
        from scipy import ndimage
    except ImportError as e:
        raise ImportError("the racing task needs pillow and scipy: pip install 'torchrl_ccil[envs]'.") from e
    root = Path(folder) if folder else f1tenth_data_dir()
    yaml_path = root / f"{name}.yaml"
    if not yaml_path.exists():
        raise FileNotFoundError(
            f"racing track {yaml_path} not found: put the shared data at ../shared/data/f1tenth or set "
            f"$TORCHRL_CCIL_F1TENTH_DATA."
        )
    meta = {}
    for line in yaml_path.read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            meta[k.strip()] = v.strip()
    resolution = float(meta["resolution"])
    origin = tuple(float(x) for x in meta["origin"].strip("[] ").split(","))
    img = Image.open(root / meta.get("image", f"{name}.png")).transpose(Image.FLIP_TOP_BOTTOM)
    img = np.array(img).astype(np.float64)
    if img.ndim == 3:
        img = img[..., 0]
    img[img <= 128.0] = 0.0
    img[img > 128.0] = 255.0
    dt = ndimage.distance_transform_edt(img) * resolution
    centerline = np.loadtxt(root / f"{name}_centerline.csv", delimiter=",", comments="#")
    return Track(torch.as_tensor(dt, dtype=torch.float32), resolution, origin,
                 torch.as_tensor(centerline, dtype=torch.float32))


# ------------------------------------------------------------------------------ vehicle model
def _steering_constraint(delta, sv, p: VehicleParams):
    stop = ((delta <= p.s_min) & (sv <= 0)) | ((delta >= p.s_max) & (sv >= 0))
    return torch.where(stop, torch.zeros_like(sv), sv.clamp(p.sv_min, p.sv_max))


def _accl_constraints(v, accl, p: VehicleParams):
    pos_limit = torch.where(v > p.v_switch, p.a_max * p.v_switch / v.clamp_min(1e-6), torch.full_like(v, p.a_max))
    stop = ((v <= p.v_min) & (accl <= 0)) | ((v >= p.v_max) & (accl >= 0))
    return torch.where(stop, torch.zeros_like(accl), torch.minimum(accl.clamp_min(-p.a_max), pos_limit))


def _st_dynamics(x, sv, accl, p: VehicleParams) -> torch.Tensor:
    """CommonRoad single-track dynamics ``ẋ`` for x = [x, y, δ, v, ψ, ψ̇, β], kinematic below |v| = 0.5."""
    g = 9.81
    delta, v, psi, psid, beta = x[:, 2], x[:, 3], x[:, 4], x[:, 5], x[:, 6]
    u0 = _steering_constraint(delta, sv, p)
    u1 = _accl_constraints(v, accl, p)
    lwb = p.lf + p.lr
    # kinematic branch
    ks = torch.stack([
        v * torch.cos(psi), v * torch.sin(psi), u0, u1, v / lwb * torch.tan(delta),
        u1 / lwb * torch.tan(delta) + v / (lwb * torch.cos(delta) ** 2) * u0, torch.zeros_like(v),
    ], -1)
    # dynamic branch (v kept away from 0 where it is not used)
    vs = torch.where(v.abs() < 0.5, torch.ones_like(v), v)
    fr, rr = g * p.lr - u1 * p.h, g * p.lf + u1 * p.h
    c = p.mu * p.m / (p.I * lwb)
    psidd = (-c / vs * (p.lf ** 2 * p.C_Sf * fr + p.lr ** 2 * p.C_Sr * rr) * psid
             + c * (p.lr * p.C_Sr * rr - p.lf * p.C_Sf * fr) * beta
             + c * p.lf * p.C_Sf * fr * delta)
    betad = ((p.mu / (vs ** 2 * lwb) * (p.C_Sr * rr * p.lr - p.C_Sf * fr * p.lf) - 1) * psid
             - p.mu / (vs * lwb) * (p.C_Sr * rr + p.C_Sf * fr) * beta
             + p.mu / (vs * lwb) * (p.C_Sf * fr) * delta)
    st = torch.stack([vs * torch.cos(beta + psi), vs * torch.sin(beta + psi), u0, u1, psid, psidd, betad], -1)
    return torch.where((v.abs() < 0.5)[:, None], ks, st)


def _pid(speed, steer, cur_speed, cur_steer, p: VehicleParams):
    """f1tenth_gym's low-level control: bang-bang steering rate, proportional acceleration."""
    diff = steer - cur_steer
    sv = torch.where(diff.abs() > 1e-4, torch.sign(diff) * p.sv_max, torch.zeros_like(diff))
    vd = speed - cur_speed
    kp = torch.where(
        cur_speed > 0,
        torch.where(vd > 0, 10.0 * p.a_max / p.v_max, 10.0 * p.a_max / (-p.v_min)),
        torch.where(vd > 0, 2.0 * p.a_max / p.v_max, 2.0 * p.a_max / (-p.v_min)),
    )
    return kp * vd, sv


# ------------------------------------------------------------------------------ LiDAR
class Lidar:
    """Batched ray marching on a distance transform, as f1tenth_gym's ``ScanSimulator2D``."""

    def __init__(self, track: Track, device) -> None:
        self.track = track
        self.dt = track.dt.to(device).reshape(-1)
        self.h, self.w, self.res = track.height, track.width, track.resolution
        self.ox, self.oy, oth = track.origin
        self.oc, self.os = math.cos(oth), math.sin(oth)
        theta = torch.linspace(0.0, 2 * math.pi, THETA_DIS, dtype=torch.float64)  # the original's table
        self.sines, self.cosines = torch.sin(theta).float().to(device), torch.cos(theta).float().to(device)
        self.increment = THETA_DIS * (FOV / (NUM_BEAMS - 1)) / (2 * math.pi)
        self.device = device

    def _lookup(self, x, y):
        # the ray marcher's inner step (most of the racing task's time): as few tensor ops as give the same bits
        xr, yr = x - self.ox, y - self.oy
        if self.os != 0.0 or self.oc != 1.0:  # a rotated map (map0's is not: x·1 + y·0 is x, bit for bit)
            xr, yr = xr * self.oc + yr * self.os, -xr * self.os + yr * self.oc
        inside = (xr >= 0) & (xr < self.w * self.res) & (yr >= 0) & (yr < self.h * self.res)
        # inside the map the cell index is in range; outside it is replaced before indexing, so no clamp.
        # Outside the map the original indexes dt[-1, -1] (NumPy's negative index).
        idx = (yr / self.res).long() * self.w + (xr / self.res).long()
        return self.dt[torch.where(inside, idx, self.h * self.w - 1)]

    def nearest(self, xy: torch.Tensor) -> torch.Tensor:
        """Distance to the nearest obstacle at ``xy`` ``[B, 2]`` (the first step of every ray)."""
        return self._lookup(xy[:, 0], xy[:, 1])

    def scan(
        self, pose: torch.Tensor, beams: torch.Tensor | None = None, max_iter: int = 4000,
        limit: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Noise-free ranges ``[B, len(beams)]`` (default all 1080) from poses ``[B, 3]`` (x, y, ψ).

        ``limit`` (``[B, len(beams)]``) stops each ray once its range passes it: the ray's value is then its range
        so far, which is above ``limit`` and below its true range (a sum of non-negative steps only grows), every
        other ray's value is the full march's, bit for bit. A test that only asks whether a range is below a
        bound needs no more (the iTTC collision check).
        """
        b = pose.shape[0]
        beams = torch.arange(NUM_BEAMS, device=pose.device) if beams is None else beams.to(pose.device)
        k = beams.numel()
        start = THETA_DIS * (pose[:, 2].double() - FOV / 2) / (2 * math.pi)
        start = torch.remainder(torch.fmod(start, THETA_DIS), THETA_DIS)
        ti = start[:, None] + self.increment * beams.to(torch.float64)
        ti = torch.remainder(ti, THETA_DIS).long().clamp_max(THETA_DIS - 1)
        s, c = self.sines[ti].reshape(-1), self.cosines[ti].reshape(-1)
        x = pose[:, 0:1].expand(b, k).reshape(-1).clone()
        y = pose[:, 1:2].expand(b, k).reshape(-1).clone()
        d = self._lookup(x, y)
        total = d.clone()
        stop = MAX_RANGE if limit is None else limit.reshape(-1).clamp_max(MAX_RANGE)  # a tensor only if given
        active = ((d > RAY_EPS) & (total <= stop)).nonzero().squeeze(-1)
        xa, ya, da, ta, ca, sa = x[active], y[active], d[active], total[active], c[active], s[active]
        stop = stop[active] if limit is not None else stop
        live = torch.ones_like(da, dtype=torch.bool)
        for it in range(max_iter):
            if active.numel() == 0:
                break
            xa, ya = xa + da * ca, ya + da * sa  # finished rays have da = 0: they stay put
            dn = self._lookup(xa, ya)
            ta = ta + torch.where(live, dn, torch.zeros_like(dn))
            live = live & (dn > RAY_EPS) & (ta <= stop)
            da = torch.where(live, dn, torch.zeros_like(dn))
            if it % 4 == 3:  # compact every few steps: fewer scatters than every step
                total[active] = ta
                kept = [v[live] for v in (active, xa, ya, da, ta, ca, sa, live)]
                stop = stop[live] if limit is not None else stop
                active, xa, ya, da, ta, ca, sa, live = kept
        if active.numel():
            total[active] = ta
        return total.clamp_max(MAX_RANGE).reshape(b, k)


@lru_cache(maxsize=2)
def _noise_table(steps: int) -> torch.Tensor:
    """The original's per-reset LiDAR noise: ``default_rng(12345).normal(0, 0.01, 1080)`` per scan."""
    rng = np.random.default_rng(12345)
    return torch.as_tensor(np.stack([rng.normal(0.0, LIDAR_STD, size=NUM_BEAMS) for _ in range(steps)]),
                           dtype=torch.float32)


def _side_distances() -> tuple[torch.Tensor, torch.Tensor]:
    angles = -FOV / 2 + torch.arange(NUM_BEAMS, dtype=torch.float64) * FOV / (NUM_BEAMS - 1)
    to_side = 0.155 / angles.sin().abs().clamp_min(1e-12)
    to_fr = ((VehicleParams().lf + VehicleParams().lr) / 2) / angles.cos().abs().clamp_min(1e-12)
    return torch.minimum(to_side, to_fr).float(), angles.cos().float()


# ------------------------------------------------------------------------------ expert
def pure_pursuit_action(
    pose: torch.Tensor, centerline: torch.Tensor, *, lookahead: float = 1.0, kp: float = 1.1, speed: float = 4.0,
    search: int = 40,
) -> torch.Tensor:
    """Pure pursuit on the centerline: steer = kp·(bearing to the first point ≥ lookahead ahead), v = speed.

    ``pose`` ``[B, 3]`` (x, y, ψ); returns actions ``[B, 2]`` (steer, v_des).
    """
    pts = centerline[:, :2].to(pose)
    n = pts.shape[0]
    d = torch.cdist(pose[:, :2], pts)  # [B, P]
    closest = d.argmin(-1)
    ahead = (closest[:, None] + torch.arange(search, device=pose.device)) % n  # [B, S]
    far = d.gather(1, ahead) >= lookahead
    first = torch.where(far.any(-1), far.float().argmax(-1), torch.full_like(closest, search - 1))
    target = pts[ahead.gather(1, first[:, None]).squeeze(-1)]
    dx, dy = target[:, 0] - pose[:, 0], target[:, 1] - pose[:, 1]
    bearing = torch.atan2(dy, dx) - pose[:, 2]
    bearing = torch.atan2(torch.sin(bearing), torch.cos(bearing))
    p = VehicleParams()
    steer = (kp * bearing).clamp(p.s_min, p.s_max)
    return torch.stack([steer, torch.full_like(steer, speed)], -1)


# ------------------------------------------------------------------------------ the env
class F1TenthEnv(EnvBase):
    """Batched F1TENTH racing on ``map0`` (see the module doc for every modelling choice).

    Keys: ``observation`` [62], ``action`` [2] (steer, v_des), ``("next", "reward")``,
    ``done``/``terminated`` (collision)/``truncated`` (800 steps, via ``make_env``), plus
    ``state`` [7] (x, y, δ, v, ψ, ψ̇, β) and ``collision``.

    Examples:
        >>> env = F1TenthEnv(batch_size=[2], seed=0)                     # doctest: +SKIP
        >>> env.rollout(3)["observation"].shape                          # doctest: +SKIP
        torch.Size([2, 3, 62])
    """

    batch_locked = True

    def __init__(
        self,
        *,
        batch_size=(),
        device="cpu",
        seed: int | None = None,
        track: str = "map0",
        fixed_reward: bool = False,
        lidar_noise: bool = True,
        start_noise: bool = True,
        full_scan: bool = False,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.params = VehicleParams()
        self.track = load_track(track)
        self.lidar = Lidar(self.track, self.device)
        self.centerline = self.track.centerline.to(self.device)
        self.fixed_reward, self.lidar_noise, self.start_noise = fixed_reward, lidar_noise, start_noise
        self.full_scan = full_scan  # True: scan all 1080 beams every physics step (slow; same outcomes)
        self.noise = _noise_table(1 + ACTION_REPEAT * MAX_STEPS + 1).to(self.device)
        side, cos = _side_distances()
        self.side, self.beam_cos = side.to(self.device), cos.to(self.device)
        self._gen = torch.Generator(device="cpu")
        self._gen.manual_seed(0 if seed is None else int(seed))
        shape = self.batch_size
        p = self.params
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*shape, OBS_DIM), dtype=torch.float32, device=self.device),
            state=Unbounded(shape=(*shape, 7), dtype=torch.float32, device=self.device),
            collision=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            diverged=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            shape=shape,
        )
        self.action_spec = Bounded(
            low=torch.tensor([p.s_min, p.v_min]).expand(*shape, 2),
            high=torch.tensor([p.s_max, p.v_max]).expand(*shape, 2),
            shape=(*shape, 2), dtype=torch.float32, device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=self.device),
            shape=shape,
        )
        n = int(np.prod(shape)) if len(shape) else 1
        self._state = torch.zeros(n, 7, device=self.device)
        self._steer_buf = torch.zeros(n, 2, device=self.device)
        self._buf_len = torch.zeros(n, dtype=torch.long, device=self.device)
        self._scan_idx = torch.zeros(n, dtype=torch.long, device=self.device)
        self._collision = torch.zeros(n, dtype=torch.bool, device=self.device)
        self._diverged = torch.zeros(n, dtype=torch.bool, device=self.device)
        self._scan = torch.zeros(n, OBS_BEAMS.numel(), device=self.device)
        self._last_scan_idx = torch.zeros(n, dtype=torch.long, device=self.device)
        self.noise_max = float(self.noise.abs().max()) if lidar_noise else 0.0

    # -------------------------------------------------------------- helpers
    def _sample_starts(self, n: int) -> torch.Tensor:
        g, cl = self._gen, self.centerline.cpu()
        p = cl.shape[0]
        i = torch.randint(0, p, (n,), generator=g)
        nxt = cl[(i + 1) % p, :2] - cl[i, :2]
        psi_c = torch.atan2(nxt[:, 1], nxt[:, 0])
        psi = psi_c + (torch.rand(n, generator=g) * 2 - 1) * math.radians(15) if self.start_noise else psi_c
        psi = torch.remainder(psi, 2 * math.pi)
        w = cl[i, 3]
        u = (torch.rand(n, 2, generator=g) * 2 - 1) if self.start_noise else torch.zeros(n, 2)
        x = cl[i, 0] + u[:, 0] * (w * psi_c.sin() * 0.2).abs()
        y = cl[i, 1] + u[:, 1] * (w * psi_c.cos() * 0.2).abs()
        return torch.stack([x, y, psi], -1).to(self.device)

    def _physics_step(self, rows: torch.Tensor, steer_cmd: torch.Tensor, v_cmd: torch.Tensor) -> None:
        """One 0.01 s step of f1tenth_gym's ``RaceCar.update_pose`` + iTTC for ``rows``."""
        p = self.params
        x = self._state[rows]
        buf, blen = self._steer_buf[rows], self._buf_len[rows]
        # two-step steering delay: the oldest command once the buffer is full, else 0
        full = blen >= 2
        steer = torch.where(full, buf[:, 1], torch.zeros_like(steer_cmd))
        buf = torch.stack([steer_cmd, buf[:, 0]], -1)
        accl, sv = _pid(v_cmd, steer, x[:, 3], x[:, 2], p)
        k1 = _st_dynamics(x, sv, accl, p)
        k2 = _st_dynamics(x + DT * k1 / 2, sv, accl, p)
        k3 = _st_dynamics(x + DT * k2 / 2, sv, accl, p)
        k4 = _st_dynamics(x + DT * k3, sv, accl, p)
        x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        # The single-track model is unstable when reversing at speed (v ≤ −0.5: its −c/v terms feed back), and
        # f1tenth_gym's model diverges there too (measured: a BC policy reversing at 4.4 m/s took ψ̇ to −2e36
        # and then to inf). A car whose state is no longer finite stops at its last finite state and ends its
        # episode as a crash, flagged ``diverged``: never a NaN in an observation, a LiDAR index or a return.
        diverged = ~torch.isfinite(x).all(-1)
        if diverged.any():
            x = torch.where(diverged[:, None], self._state[rows], x)
        psi = x[:, 4]
        x[:, 4] = torch.where(psi > 2 * math.pi, psi - 2 * math.pi, torch.where(psi < 0, psi + 2 * math.pi, psi))
        # iTTC on the full 1080-beam scan. Every range is ≥ the distance to the nearest
        # obstacle d0 (the ray's first step), so a car with d0 − max|noise| ≥ max(d_side) +
        # 0.005·|v| cannot collide: its scan is skipped (exact, and most of the cost saved).
        v = x[:, 3]
        d0 = self.lidar.nearest(x[:, :2])
        near = d0 - self.noise_max < self.side.max() + TTC_THRESH * v.abs() + 1e-3
        check = torch.ones_like(near) if self.full_scan else near
        hit = torch.zeros_like(near)
        idx = check.nonzero().squeeze(-1)
        if idx.numel():
            vi = v[idx]
            # A beam hits only if its noisy range < side + 0.005·|v·cos θ| (both signs of v·cos θ, worked out
            # from the test below), so its ray can stop past side + 0.005·|v| + max|noise| (+1e-3 for
            # rounding): the hits are the full scan's exactly, and a car beside a wall no longer marches
            # 1080 rays 30 m out on every physics step (measured: most of a poor policy's evaluation time).
            limit = None if self.full_scan else (
                self.side + (TTC_THRESH * vi.abs() + self.noise_max + 1e-3)[:, None])
            scan = self.lidar.scan(x[idx][:, [0, 1, 4]], limit=limit)
            if self.lidar_noise:
                scan = scan + self.noise[self._scan_idx[rows[idx]].clamp_max(self.noise.shape[0] - 1)]
            proj = vi[:, None] * self.beam_cos
            ttc = (scan - self.side) / torch.where(proj == 0, torch.ones_like(proj), proj)
            hit[idx] = ((ttc < TTC_THRESH) & (ttc >= 0) & (proj != 0)).any(-1) & (vi != 0)
        hit = hit | diverged
        x[:, 3:] = torch.where(hit[:, None], torch.zeros_like(x[:, 3:]), x[:, 3:])
        self._state[rows], self._steer_buf[rows] = x, buf
        self._buf_len[rows] = (blen + 1).clamp_max(2)
        self._last_scan_idx[rows] = self._scan_idx[rows]
        self._scan_idx[rows] += 1
        self._collision[rows] = self._collision[rows] | hit
        self._diverged[rows] = self._diverged[rows] | diverged

    def _observe_scan(self) -> None:
        """The 60 observed beams of each car's last physics-step scan (with that scan's noise)."""
        beams = OBS_BEAMS.to(self.device)
        scan = self.lidar.scan(self._state[:, [0, 1, 4]], beams)
        if self.lidar_noise:
            scan = scan + self.noise[self._last_scan_idx.clamp_max(self.noise.shape[0] - 1)][:, beams]
        self._scan = scan

    def _observation(self) -> torch.Tensor:
        speed = self._state[:, 3:4]
        return torch.cat([speed, self._scan, self._collision[:, None].float()], -1)

    def _out(self, reward=None) -> TensorDict:
        shape = self.batch_size
        out = TensorDict(
            observation=self._observation().reshape(*shape, OBS_DIM),
            state=self._state.reshape(*shape, 7).clone(),
            collision=self._collision.reshape(*shape, 1).clone(),
            diverged=self._diverged.reshape(*shape, 1).clone(),
            batch_size=shape, device=self.device,
        )
        done = self._collision.reshape(*shape, 1).clone()
        out.set("done", done)
        out.set("terminated", done.clone())
        out.set("truncated", torch.zeros_like(done))
        if reward is not None:
            out.set("reward", reward.reshape(*shape, 1))
        return out

    # -------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self._state.shape[0]
        if tensordict is not None and "_reset" in tensordict.keys():
            rows = tensordict.get("_reset").reshape(n).nonzero().squeeze(-1)
        else:
            rows = torch.arange(n, device=self.device)
        if rows.numel():
            st = torch.zeros(rows.numel(), 7, device=self.device)
            st[:, [0, 1, 4]] = self._sample_starts(rows.numel())
            self._state[rows] = st
            self._steer_buf[rows] = 0.0
            self._buf_len[rows] = 0
            self._scan_idx[rows] = 0
            self._collision[rows] = False
            self._diverged[rows] = False
            zero = torch.zeros(rows.numel(), device=self.device)
            self._physics_step(rows, zero, zero)  # F110Env.reset runs one zero-action step
        self._observe_scan()
        return self._out()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self._state.shape[0]
        action = tensordict.get("action").reshape(n, 2).to(torch.float32)
        p = self.params
        steer_cmd = action[:, 0].clamp(p.s_min, p.s_max)
        v_cmd = action[:, 1].clamp(p.v_min, p.v_max)
        delta_prev = self._state[:, 2].clone()
        v_before = self._state[:, 3].clone()
        beta_before = self._state[:, 6].clone()
        rows = torch.arange(n, device=self.device)
        for _ in range(ACTION_REPEAT):
            live = rows[~self._collision[rows]]  # the repeat loop stops once the base env is done
            if live.numel() == 0:
                break
            v_before[live] = self._state[live, 3]
            beta_before[live] = self._state[live, 6]
            self._physics_step(live, steer_cmd[live], v_cmd[live])
        self._observe_scan()
        v = self._state[:, 3]
        coll = self._collision.float()
        if self.fixed_reward:  # the two terms the original leaves dead
            v_y = (v * torch.sin(self._state[:, 6])).abs()
            crash = 5.0 * v_before.abs() * coll
        else:
            v_y = torch.zeros_like(v)
            crash = 5.0 * v.abs() * coll  # v is already 0 after a collision: always 0
        reward = (v - crash - 0.05 * v ** 2 * torch.tan(steer_cmd).abs() - 0.5 * v_y
                  - 0.1 * (steer_cmd - delta_prev).abs())
        return self._out(reward)

    def _set_seed(self, seed: int | None) -> None:
        self._gen.manual_seed(0 if seed is None else int(seed))
