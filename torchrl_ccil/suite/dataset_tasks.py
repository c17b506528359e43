"""A user's dataset and Gymnasium env as a task of the suite: the recipe's ``--dataset`` / ``--env``.

:func:`dataset_task` reads the data (:func:`torchrl_ccil.data.open_dataset`), checks it against the env before any
work (the env id exists, observation and action sizes match, actions are continuous), and registers one
:class:`~torchrl_ccil.suite.TaskSpec`: the demonstrations are the data, evaluation runs the env batched with the
suite's disturbance ``(1 − n)·x + n·u``, success is the env's ``info["success"]`` / ``info["is_success"]`` where
it reports one, and the reference score is the data's own mean episode return (there is no expert to run).
:func:`data_defaults` chooses the settings a row's JSON config would hold, from the data, and says why.

>>> import tempfile, torch
>>> from tensordict import TensorDict
>>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
>>> obs = torch.randn(201, 3)
>>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200))
>>> _ = rb.extend(TensorDict(observation=obs[:-1], action=torch.rand(200, 1) * 4 - 2, next=TensorDict(
...     observation=obs[1:], reward=torch.zeros(200, 1), done=(torch.arange(200) % 100 == 99)[:, None],
...     batch_size=[200]), batch_size=[200]))
>>> folder = tempfile.mkdtemp()
>>> rb.dumps(folder)
>>> spec = dataset_task(folder, "Pendulum-v1")
>>> spec.max_steps, spec.num_trajectories, spec.success is None
(200, 2, True)
>>> from torchrl_ccil.suite import TASKS
>>> _ = TASKS.pop(spec.name)  # registered for this process only
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import torch
from tensordict import TensorDictBase

from ..data import open_dataset
from ..validation import OptionError
from .registry import TaskSpec, register_task

__all__ = ["DATASET_TASK_PREFIX", "data_defaults", "dataset_task", "episode_returns"]

DATASET_TASK_PREFIX = "data-"


def _task_name(dataset: str, env_id: str) -> str:
    """A file-name-safe task name for cells: ``data-<dataset stem>-<hash of dataset and env>``."""
    stem = Path(dataset.rstrip("/")).stem if ":" not in dataset else dataset.partition(":")[2]
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("_")[:40] or "dataset"
    digest = hashlib.sha1(f"{dataset}|{env_id}".encode()).hexdigest()[:6]
    return f"{DATASET_TASK_PREFIX}{stem}-{digest}"


def episode_returns(data: TensorDictBase) -> torch.Tensor:
    """Each episode's summed reward, ``[episodes]`` (every row of an episode, in order of the episode ids)."""
    episode = data.get("episode").reshape(-1)
    ids, inverse = episode.unique(sorted=True, return_inverse=True)
    reward = data.get(("next", "reward")).reshape(episode.shape[0], -1).sum(-1).double()
    return torch.zeros(ids.numel(), dtype=torch.float64).index_add_(0, inverse, reward)


def _gym_spec(env_id: str):
    try:
        import gymnasium as gym
    except ImportError as e:
        raise ImportError("evaluating on a Gymnasium env needs gymnasium: pip install 'torchrl_ccil[envs]'.") from e
    try:
        return gym.spec(env_id)
    except gym.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        raise OptionError(f"--env {env_id!r}: not a registered Gymnasium env ({e}). Import the package that "
                          f"registers it, or give the id of the env that recorded the data.") from None


def dataset_task(dataset: str, env: str | None = None, *, name: str | None = None, download: bool = True) -> TaskSpec:
    """Register ``dataset`` evaluated on the Gymnasium env ``env`` as a task, and return its record.

    Args:
        dataset: anything :func:`~torchrl_ccil.data.open_dataset` reads (``minari:<id>``, ``d4rl:<id>``, a
            ``.hdf5`` file, a folder written by ``rb.dumps``).
        env: a Gymnasium env id; for Minari data, default the env recorded in the dataset's metadata.
        name: the task's name (default ``data-<stem>-<hash>``, safe in file names).
        download: let TorchRL/Minari download a dataset not on this machine.

    Raises:
        OptionError: no env given or recorded, an unknown env id, sizes that do not match, discrete actions.
    """
    import gymnasium as gym

    from .envs.gym_tasks import info_success, make_gymnasium_env, success_key

    data, info = open_dataset(dataset, download=download)
    env_id = env or info.env_id
    if not env_id:
        raise OptionError(f"--env: {dataset} does not say which Gymnasium env recorded it; name the env to evaluate "
                          f"the policies on (e.g. --env Hopper-v5).")
    gym_spec = _gym_spec(env_id)
    probe = gym.make(env_id)
    try:
        obs_space, act_space = probe.observation_space, probe.action_space
    finally:
        probe.close()
    if not isinstance(act_space, gym.spaces.Box):
        raise OptionError(f"--env {env_id}: its actions are {type(act_space).__name__}; CCIL's labels solve for "
                          f"continuous actions (a Box space).")
    obs_dim, act_dim = int(torch.Size(obs_space.shape).numel()), int(torch.Size(act_space.shape).numel())
    if data.get("observation").shape[-1] != obs_dim or data.get("action").shape[-1] != act_dim:
        raise OptionError(
            f"--env {env_id}: observations of {obs_dim} dims and actions of {act_dim}, but {dataset} holds "
            f"{data.get('observation').shape[-1]} and {data.get('action').shape[-1]}: the data was not recorded "
            f"on this env.")
    episodes = int(data.get("episode").unique().numel())
    longest = int(torch.bincount(data.get("episode") - data.get("episode").min()).max())
    max_steps = int(gym_spec.max_episode_steps or longest)
    key = success_key(env_id)

    def make(batch_size=(), device="cpu", seed=None, reuse=False):
        return make_gymnasium_env(env_id, batch_size, device, seed, reuse, success=key)

    def no_expert():
        raise OptionError(f"{dataset} is a dataset: there is no expert to run; its reference score is the data's "
                          f"own returns (torchrl_ccil.suite.dataset_tasks.episode_returns).")

    spec = TaskSpec(
        name=name or _task_name(dataset, env_id), max_steps=max_steps, num_trajectories=episodes, make_base=make,
        make_expert=no_expert, success=info_success(key) if key else None,
        description=f"{dataset} ({data.batch_size[0]} transitions, {episodes} episodes) on {env_id}",
        eval_noise=(0.0, 0.01, 0.03), reusable=True,
        no_ground_truth_reason=f"a Gymnasium env's state cannot be set from its observation in general ({env_id})",
        requires=("gymnasium",), extra="envs", demos=lambda: data, demos_fingerprint=info.fingerprint,
    )
    return register_task(spec, overwrite=True)


def data_defaults(data: TensorDictBase) -> tuple[dict, list[str]]:
    """Settings for a dataset without a config file, in the JSON config's layout, and why each was chosen.

    Backtrack labels with the one-step solver (the paper's choice on its MuJoCo and MetaWorld tasks; it needs no
    action bounds), accepted within ε = 2 × the data's 95th-percentile step ‖s' − s‖ of their source state; the
    paper's locomotion model (sampled Lipschitz penalty L = 2, λ = 5e-4, σ = 3e-4) at 256×256; the table's four
    core methods (``ccil-isotropic`` is the control for backtrack labels).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> s = torch.zeros(10, 2); s[:, 0] = torch.arange(10.)
        >>> td = TensorDict(observation=s[:-1], action=torch.zeros(9, 1),
        ...                 next=TensorDict(observation=s[1:], batch_size=[9]), batch_size=[9])
        >>> data_defaults(td)[0]["labels"]["epsilon"]
        2.0
    """
    step = (data.get(("next", "observation")) - data.get("observation")).norm(dim=-1)
    p95 = float(step.quantile(0.95)) if step.numel() <= 16_000_000 else float(step[:16_000_000].quantile(0.95))
    epsilon = float(f"{2 * p95:.3g}") if p95 > 0 else 1.0
    settings = {
        "methods": ["bc", "noisebc", "ccil", "ccil-isotropic"],
        "dynamics": {"lipschitz": "sampled", "L": 2.0, "lam": 5e-4, "sigma": 3e-4, "hidden_sizes": [256, 256],
                     "epochs": 100, "batch_size": 512},
        "labels": {"technique": "backtrack", "solver": "one_step", "epsilon": epsilon},
    }
    why = [
        "labels: backtrack, one-step solver (the paper's choice on its MuJoCo and MetaWorld tasks; needs no action "
        "bounds)",
        f"epsilon {epsilon:g}: twice the data's 95th-percentile step ||s' - s|| ({p95:.3g}), so a label lies "
        f"within about two steps of its source state",
        "dynamics: the paper's locomotion model (sampled Lipschitz penalty L = 2, lambda 5e-4, sigma 3e-4), "
        "256x256, up to 100 epochs (early stopping on validation error)",
        "methods: bc, noisebc, ccil and ccil-isotropic (the control for backtrack labels)",
    ]
    return settings, why
