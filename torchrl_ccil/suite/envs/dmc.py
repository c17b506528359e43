"""DeepMind Control Suite tasks through TorchRL's ``DMControlEnv``, observations flattened to one key.

``dmc-cartpole-swingup``, ``dmc-reacher-easy``, ``dmc-finger-spin``, ``dmc-walker-walk``:
1000-step episodes, float32 observations concatenated in the suite's own key order
(``CatTensors``), actions in [-1, 1]. A batch ``[n]`` is a :class:`DMCVectorEnv`: n suite
environments stepped in one TorchRL env, with the observations, rewards and seeds of a
``SerialEnv`` of n single envs (sub-env 0 seeded ``seed``, each next one by TorchRL's seed
chain) at close to the raw simulator's rate (``SerialEnv`` pays TorchRL's per-env
TensorDict overhead n times per step; ``benchmarks/env_speed.py``).

The true step for label audits exists where the physics state can be set from the
observation, stepped batched with ``mujoco.rollout`` on the task's own model: cartpole
(``[x, cos θ, sin θ, ẋ, θ̇]`` gives qpos/qvel exactly) and reacher (joint angles and velocities;
the target from the finger's forward kinematics plus the observed offset) and walker (joint
angles from the observed body pitches, root height from the torso's) and finger (the spinner's
hinge angle from the tip's position around it; the touch sensors from the rollout's last
substep). The model is the one the task sets at an episode's start (finger's spinner damping).

>>> env = make_dmc("dmc-cartpole-swingup", seed=0)
>>> env.rollout(3)["observation"].shape
torch.Size([3, 5])
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.envs import CatTensors, DoubleToFloat, EnvBase, TransformedEnv

from ...validation import OptionError

__all__ = ["DMC_TASKS", "CartpoleGroundTruth", "DMCVectorEnv", "FingerGroundTruth", "ReacherGroundTruth",
           "WalkerGroundTruth", "make_dmc", "rewarded_tail"]

DMC_TASKS: dict[str, tuple[str, str]] = {
    "dmc-cartpole-swingup": ("cartpole", "swingup"),
    "dmc-reacher-easy": ("reacher", "easy"),
    "dmc-finger-spin": ("finger", "spin"),
    "dmc-walker-walk": ("walker", "walk"),
}


def rewarded_tail(rollout: TensorDictBase, steps: int = 100) -> torch.Tensor:
    """Success of the DMC tasks whose reward is an event (0 or 1 each step), ``[E]``.

    Reacher's reward is 1 exactly while the fingertip is inside the target: success is that event
    on every one of the episode's last ``steps`` steps (as the pendulum's is being upright for its
    last 100). Cartpole's and walker's rewards are smooth products of tolerances with no natural
    threshold, and finger spin's event (spinner above 15 rad/s) is one its expert does not hold (the
    spinner slows between flicks: 75-88 % of the expert's last 100 steps): they have none.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> r = torch.ones(2, 1000, 1); r[1, -5] = 0.0
    >>> rewarded_tail(TensorDict({("next", "reward"): r}, [2, 1000])).tolist()
    [True, False]
    """
    return (rollout.get(("next", "reward")).squeeze(-1)[..., -steps:] >= 1.0).all(-1)


def _import_dmc():
    try:
        import dm_control  # noqa: F401
        from torchrl.envs import DMControlEnv
    except ImportError as e:  # optional extra
        raise ImportError("DeepMind Control tasks need dm-control: pip install 'torchrl_ccil[envs]'.") from e
    return DMControlEnv


def _single(task: str, device="cpu") -> EnvBase:
    domain, name = DMC_TASKS[task]
    env = _import_dmc()(domain, name, device=device)
    keys = list(env.observation_spec.keys())  # the suite's order: what the ground truth writes too
    env = TransformedEnv(env, CatTensors(in_keys=keys, out_key="observation", del_keys=True))
    env.append_transform(DoubleToFloat())
    return env


class DMCVectorEnv(EnvBase):
    """``n`` copies of one DMC task as one TorchRL env of batch ``[n]``, float32 throughout.

    The same episodes as ``SerialEnv(n, <the single env>)`` under the same seed (checked bit
    for bit in ``tests/test_dmc.py``): observations concatenated in the single env's
    ``CatTensors`` order, rewards, ``done``/``terminated``/``truncated`` as TorchRL's
    ``DMControlEnv`` sets them, seeds chained as ``SerialEnv.set_seed`` chains them. The step
    loops over the n suite environments in Python, as ``gymnasium.vector.SyncVectorEnv`` does:
    dm_control has no vectorized step, and what this removes is TorchRL's per-env overhead.

    Examples:
        >>> env = DMCVectorEnv("dmc-cartpole-swingup", 4)
        >>> _ = env.set_seed(0)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([4, 3, 5])
    """

    def __init__(self, task: str, n: int, device="cpu", *, suite_envs: list | None = None) -> None:
        if task not in DMC_TASKS:
            raise OptionError(f"unknown DMC task {task!r}; DMC tasks: {sorted(DMC_TASKS)}.")
        super().__init__(device=device, batch_size=torch.Size([n]))
        single = _single(task)
        self._keys = list(single.transform[0].in_keys)  # CatTensors' own order
        if suite_envs is not None and len(suite_envs) != n:
            raise OptionError(f"DMCVectorEnv got {len(suite_envs)} suite envs for a batch of {n}.")
        self._envs = suite_envs if suite_envs is not None else [_single(task).base_env._env for _ in range(n)]
        for name in ("observation_spec", "action_spec", "reward_spec", "full_done_spec"):
            setattr(self, name, getattr(single, name).expand(n, *getattr(single, name).shape).clone().to(device))
        self._obs = np.zeros((n, self.observation_spec["observation"].shape[-1]), dtype=np.float32)

    def _flat(self, observation) -> np.ndarray:
        return np.concatenate([np.asarray(observation[k], dtype=np.float64).reshape(-1) for k in self._keys])

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        for env in self._envs:  # as DMControlEnv._set_seed (then one reset), chained as SerialEnv does
            env.task._random = np.random.RandomState(seed)
            env.reset()
            seed = seed_generator(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = range(len(self._envs)) if mask is None else mask.reshape(-1).nonzero().reshape(-1).tolist()
        for k in which:
            self._obs[k] = self._flat(self._envs[k].reset().observation)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict(observation=torch.as_tensor(self._obs.copy(), device=self.device), done=false,
                          terminated=false.clone(), truncated=false.clone(), batch_size=self.batch_size,
                          device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().cpu().double().numpy()
        n = len(self._envs)
        reward = np.zeros((n, 1), dtype=np.float32)
        terminated, truncated = np.zeros((n, 1), dtype=bool), np.zeros((n, 1), dtype=bool)
        for k, env in enumerate(self._envs):
            ts = env.step(actions[k])
            self._obs[k] = self._flat(ts.observation)
            reward[k] = 0.0 if ts.reward is None else ts.reward
            if ts.last():  # DMControlEnv: discount 1 at the end is a time limit, else a termination
                truncated[k] = np.isclose(ts.discount, 1)
                terminated[k] = not truncated[k]
        dev = self.device
        return TensorDict(observation=torch.as_tensor(self._obs.copy(), device=dev),
                          reward=torch.as_tensor(reward, device=dev),
                          done=torch.as_tensor(terminated | truncated, device=dev),
                          terminated=torch.as_tensor(terminated, device=dev),
                          truncated=torch.as_tensor(truncated, device=dev), batch_size=self.batch_size, device=dev)


# suite environments kept for reuse (``make_dmc(..., reuse=True)``): building 100 takes 6-9 s here, about as long
# as a 100-episode evaluation; a seeded reset (task RNG reseeded, physics reset) makes a reused one a fresh one
_SUITE_ENVS: dict[tuple[str, int], list] = {}


def make_dmc(task: str, batch_size=(), device="cpu", seed: int | None = None, reuse: bool = False) -> EnvBase:
    """One DMC task as a TorchRL env (``batch_size=[n]``: a :class:`DMCVectorEnv` of n envs).

    ``reuse=True`` keeps the n suite environments of a ``(task, n)`` pair for the next call
    (reseeded by ``seed``: the same episodes as fresh ones); for sequential evaluations only.
    """
    if task not in DMC_TASKS:
        raise OptionError(f"unknown DMC task {task!r}; DMC tasks: {sorted(DMC_TASKS)}.")
    batch_size = tuple(batch_size)
    if not batch_size:
        env = _single(task, device)
    else:
        if len(batch_size) != 1:
            raise OptionError(f"DMC tasks take batch_size=[n], got {list(batch_size)}.")
        n = batch_size[0]
        envs = None
        if reuse:
            envs = _SUITE_ENVS.get((task, n))
            if envs is None:
                envs = _SUITE_ENVS[(task, n)] = [_single(task).base_env._env for _ in range(n)]
        env = DMCVectorEnv(task, n, device, suite_envs=envs)
    if seed is not None:
        env.set_seed(seed)
    return env


class _RolloutGroundTruth:
    """``(observation [N, d], action [N, k]) -> next observation [N, d]`` in the task's own MuJoCo model.

    Subclasses map an observation to the physics state (``_state``) and a stepped state back
    to the observation (``_observe``); every row runs in one ``mujoco.rollout`` call of the
    control step's physics substeps, from the task's own model and settings.
    """

    task = ""
    obs_dim = 0

    def __init__(self, task: str | None = None) -> None:
        import mujoco
        from mujoco import rollout

        env = _single(task or self.task)
        env.set_seed(0)  # one episode start: the task sets model parameters there (finger: the spinner's damping)
        physics = env.base_env._env.physics
        self.model = physics.model.ptr
        self.n_sub_steps = int(env.base_env._env._n_sub_steps)
        self._rollout = rollout.rollout
        self._data = mujoco.MjData(self.model)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._template = np.zeros(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self._data, self._template, spec)
        nq, nv = self.model.nq, self.model.nv
        self._qpos, self._qvel = slice(1, 1 + nq), slice(1 + nq, 1 + nq + nv)  # after `time`

    def _state(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _observe(self, qpos: np.ndarray, qvel: np.ndarray, obs: np.ndarray, sensors: np.ndarray) -> np.ndarray:
        """The next observation from the stepped state (``sensors``: the last substep's sensor readings)."""
        raise NotImplementedError

    def __call__(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        obs = observation.detach().reshape(-1, self.obs_dim).cpu().double().numpy()
        act = action.detach().reshape(obs.shape[0], -1).cpu().double().numpy()
        state = np.repeat(self._template[None], obs.shape[0], 0)
        state[:, self._qpos], state[:, self._qvel] = self._state(obs)
        control = np.repeat(act[:, None, :], self.n_sub_steps, 1)
        states, sensors = self._rollout(self.model, self._data, state, control, nstep=self.n_sub_steps)
        last = states[:, -1]
        nxt = self._observe(last[:, self._qpos], last[:, self._qvel], obs, sensors[:, -1])
        return torch.from_numpy(nxt).to(observation.dtype).to(observation.device).reshape(observation.shape)


class CartpoleGroundTruth(_RolloutGroundTruth):
    """Cartpole: ``[x, cos θ, sin θ, ẋ, θ̇]`` gives qpos ``(x, θ)`` and qvel exactly.

    Examples:
        >>> step = CartpoleGroundTruth()
        >>> step(torch.zeros(4, 5) + torch.tensor([0., 1., 0., 0., 0.]), torch.zeros(4, 1)).shape
        torch.Size([4, 5])
    """

    task, obs_dim = "dmc-cartpole-swingup", 5

    def _state(self, obs):
        return np.stack([obs[:, 0], np.arctan2(obs[:, 2], obs[:, 1])], -1), obs[:, 3:5]

    def _observe(self, qpos, qvel, obs, sensors):
        return np.concatenate([qpos[:, :1], np.cos(qpos[:, 1:2]), np.sin(qpos[:, 1:2]), qvel], -1)


class ReacherGroundTruth(_RolloutGroundTruth):
    """Reacher: ``[θ₁, θ₂, target − finger (x, y), θ̇₁, θ̇₂]``.

    The joint angles and velocities are the state; the target is where the observation says
    it is, the finger position plus the offset (the target does not touch the physics: the
    task disables contacts), and the finger comes from the arm's planar forward kinematics,
    read off the model (link offsets ``body_pos``), before and after the step.
    """

    task, obs_dim = "dmc-reacher-easy", 6

    def __init__(self, task: str | None = None) -> None:
        import mujoco

        super().__init__(task)
        pos = self.model.body_pos
        body = {name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name) for name in ("arm", "hand",
                                                                                             "finger")}
        self._base, self._l1, self._l2 = pos[body["arm"], :2], pos[body["hand"], :2], pos[body["finger"], :2]

    def _finger(self, q: np.ndarray) -> np.ndarray:
        def rotate(v, a):
            c, s = np.cos(a), np.sin(a)
            return np.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]], -1)

        return self._base + rotate(self._l1, q[:, 0]) + rotate(self._l2, q[:, 0] + q[:, 1])

    def _state(self, obs):
        return obs[:, 0:2], obs[:, 4:6]

    def _observe(self, qpos, qvel, obs, sensors):
        target = self._finger(obs[:, 0:2]) + obs[:, 2:4]
        return np.concatenate([qpos, target - self._finger(qpos), qvel], -1)


class WalkerGroundTruth(_RolloutGroundTruth):
    """Walker: ``[torso height, (cos, sin) of 7 body pitches, 9 joint velocities]`` (CatTensors' order).

    The walker is planar: every body's orientation is a pitch about y, the torso's is the
    root hinge and each child's is its parent's minus its joint angle (the leg joints turn
    about −y), so the joint angles are differences of observed pitches; the root height is
    the torso height minus the torso's rest height, and the horizontal root position, which
    the observation leaves out, is set to 0 (the floor is flat and unbounded: the step does
    not depend on it). The next observation is rebuilt the same way from the stepped state.
    """

    task, obs_dim = "dmc-walker-walk", 24
    # bodies in the observation's order and each one's parent (index into it; -1: the root hinge)
    _PARENT = (-1, 0, 1, 2, 0, 4, 5)

    def __init__(self, task: str | None = None) -> None:
        import mujoco

        super().__init__(task)
        torso = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self._rest_height = float(self.model.body_pos[torso, 2])

    def _state(self, obs):
        pitch = np.arctan2(obs[:, 2:16:2], obs[:, 1:15:2])  # [N, 7]: xx = cos, xz = sin
        qpos = np.zeros((obs.shape[0], 9))
        qpos[:, 0] = obs[:, 0] - self._rest_height  # rootz
        qpos[:, 2] = pitch[:, 0]  # rooty; rootx (qpos[:, 1]) stays 0
        for child, parent in enumerate(self._PARENT[1:], start=1):
            qpos[:, 2 + child] = np.angle(np.exp(1j * (pitch[:, parent] - pitch[:, child])))  # wrapped difference
        return qpos, obs[:, 15:24]

    def _observe(self, qpos, qvel, obs, sensors):
        pitch = np.zeros((qpos.shape[0], 7))
        pitch[:, 0] = qpos[:, 2]
        for child, parent in enumerate(self._PARENT[1:], start=1):
            pitch[:, child] = pitch[:, parent] - qpos[:, 2 + child]
        orient = np.stack([np.cos(pitch), np.sin(pitch)], -1).reshape(-1, 14)
        return np.concatenate([self._rest_height + qpos[:, :1], orient, qvel], -1)


class FingerGroundTruth(_RolloutGroundTruth):
    """Finger: ``[proximal, distal, tip − hinge (x, z), log1p(touch top, bottom), 3 joint velocities]``.

    The two finger joints and all velocities are observed directly; the spinner's hinge angle
    is the angle of the tip around the hinge (the tip site's offset, rotated about the joint's
    axis, read off the model). After the step the positions and velocities come from the
    stepped state; the touch sensors come from ``mujoco.rollout``'s sensor readings of the last
    physics substep: acceleration-stage sensors that dm_control's legacy step also leaves from
    its last ``mj_step2`` (its ``mj_step1`` refreshes only the position and velocity stages).
    """

    task, obs_dim = "dmc-finger-spin", 9

    def __init__(self, task: str | None = None) -> None:
        import mujoco

        super().__init__(task)
        m = self.model
        hinge = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
        tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self._axis_sign = float(np.sign(m.jnt_axis[hinge, 1]))  # a hinge about ±y: the task's x-z plane
        self._tip = m.site_pos[tip, [0, 2]]  # (x, z) in the spinner's frame, whose origin is the hinge
        touch = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n) for n in ("touchtop", "touchbottom")]
        self._touch = [int(m.sensor_adr[i]) for i in touch]

    def _tip_rel(self, theta: np.ndarray) -> np.ndarray:
        phi = self._axis_sign * theta  # rotation about +y by phi, in (z, x) coordinates a plane rotation
        x, z = self._tip
        return np.stack([z * np.sin(phi) + x * np.cos(phi), z * np.cos(phi) - x * np.sin(phi)], -1)

    def _state(self, obs):
        x, z = self._tip
        phi = np.arctan2(obs[:, 2], obs[:, 3]) - np.arctan2(x, z)
        qpos = np.stack([obs[:, 0], obs[:, 1], self._axis_sign * phi], -1)
        return qpos, obs[:, 6:9]

    def _observe(self, qpos, qvel, obs, sensors):
        touch = np.log1p(sensors[:, self._touch])
        return np.concatenate([qpos[:, :2], self._tip_rel(qpos[:, 2]), touch, qvel], -1)
