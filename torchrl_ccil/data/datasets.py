"""A user's own offline dataset, by one string: a TorchRL dataset id, a D4RL-format HDF5 file, a dumped buffer.

:func:`open_dataset` reads

- ``"minari:<id>"``: Minari's own reader, the local Minari folder first (``$MINARI_DATASETS_PATH``, default
  ``~/.minari/datasets``), then a copy TorchRL's ``MinariExperienceReplay`` processed earlier under ``root``, the
  hub only with ``download=True``; the Gymnasium env that recorded it comes from its metadata;
- ``"d4rl:<id>"`` and every other prefix of ``torchrl.data.datasets.load_dataset`` (``openx``, ``lerobot``,
  ``roboset``, ``vd4rl``, ...): TorchRL's loader (internet on first use), converted where the data holds
  ``observation``, ``action`` and ``("next", "observation")``;
- ``path/to/file.hdf5`` (``.h5``): D4RL's format — ``observations``, ``actions``, optional ``rewards``,
  ``terminals``, ``timeouts``, ``next_observations`` — episodes ending at ``terminals | timeouts`` (and at the
  file's end);
- ``path/to/folder``: a TorchRL replay buffer written with ``rb.dumps(folder)``; only its storage's memmap
  files and JSON are read (never the dump's pickle).

Each comes back as one real transition per row in this package's layout (:func:`convert_offline_dataset`:
float32, ``episode``, ``step_count``, ``("next", "done"|"terminated"|"truncated")``), checked: no NaN/inf, no
row whose next observation is another episode's, and, where no next observation is stored, an episode's last
row dropped (it has no next state), never invented.

>>> import tempfile, torch
>>> from tensordict import TensorDict
>>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
>>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
>>> s = torch.arange(8.).reshape(4, 2)
>>> _ = rb.extend(TensorDict(observation=s, action=torch.zeros(4, 1), next=TensorDict(observation=s + 1,
...     done=torch.tensor([[False], [True], [False], [True]]), batch_size=[4]), batch_size=[4]))
>>> folder = tempfile.mkdtemp()
>>> rb.dumps(folder)
>>> td, info = open_dataset(folder)
>>> td.batch_size, td["episode"].tolist(), info.source
(torch.Size([4]), [0, 0, 1, 1], 'buffer')
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from ..validation import OptionError
from .external import EXTERNAL_SOURCES, convert_offline_dataset
from .transitions import NEXT_STEP_COUNT_KEY, STEP_COUNT_KEY, TransitionError, check_episode_boundaries

__all__ = ["DatasetInfo", "load_dumped_buffer", "load_external_dataset", "load_hdf5_dataset", "open_dataset"]

HDF5_SUFFIXES = (".hdf5", ".h5")


@dataclass(frozen=True)
class DatasetInfo:
    """Where a dataset came from.

    Attributes:
        source: ``"minari"``, ``"d4rl"`` (or another TorchRL prefix), ``"hdf5"`` or ``"buffer"``.
        name: the string it was opened by.
        env_id: the Gymnasium env that recorded it, where the data says (Minari's metadata), else ``None``.
        fingerprint: a short hash that changes when the data does (file sizes and times; Minari's id and size).
        dropped: rows left out because they have no next state (an episode's last row without
            ``next_observations``; D4RL's zeroed done rows).
    """

    source: str
    name: str
    env_id: str | None
    fingerprint: str
    dropped: int = 0


def _files_fingerprint(path: Path) -> str:
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    h = hashlib.sha1()
    for f in files:
        st = f.stat()
        h.update(f"{f.relative_to(path.parent)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:12]


def _check_finite(td: TensorDictBase, where: str) -> None:
    for key in ("observation", "action", ("next", "observation")):
        bad = ~torch.isfinite(td.get(key)).reshape(td.batch_size[0], -1).all(-1)
        if bad.any():
            raise TransitionError(f"{where}: {key!r} has NaN/inf in {int(bad.sum())} row(s), first at row "
                                  f"{int(bad.nonzero()[0])}. Clean or drop those rows first.")


def _check_no_crossing(obs: torch.Tensor, next_obs: torch.Tensor, episode: torch.Tensor, done: torch.Tensor,
                       where: str) -> None:
    """A row whose episode ends unflagged while its next observation is the next episode's first one."""
    if obs.shape[0] < 2:
        return
    change = episode[1:] != episode[:-1]
    same = (next_obs[:-1].reshape(obs.shape[0] - 1, -1) == obs[1:].reshape(obs.shape[0] - 1, -1)).all(-1)
    crossing = change & same & ~done[:-1]
    if crossing.any():
        row = int(crossing.nonzero()[0])
        raise TransitionError(
            f"{where}: {int(crossing.sum())} transition(s) cross an episode end (first at row {row}: its next "
            f"observation is the first observation of the next episode, and no done flag ends it). Mark episode "
            f"ends with ('next', 'done') or keep each episode's rows apart."
        )


def load_hdf5_dataset(path: str | os.PathLike) -> TensorDict:
    """A D4RL-format HDF5 file as transitions (see the module doc).

    Without ``next_observations`` the next observation is the following row's, within an episode, and each
    episode's last row is dropped (its next state is not in the file). Needs ``h5py`` (the ``datasets`` extra).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no HDF5 file at {path}.")
    try:
        import h5py
    except ImportError as e:
        raise ImportError("reading HDF5 datasets needs h5py: pip install 'torchrl_ccil[datasets]'.") from e
    with h5py.File(path, "r") as f:
        missing = [k for k in ("observations", "actions") if k not in f]
        if missing:
            raise TransitionError(
                f"{path}: no {' or '.join(repr(k) for k in missing)} dataset; a D4RL-format file holds "
                f"'observations', 'actions' and optionally 'rewards', 'terminals', 'timeouts', "
                f"'next_observations' (this one holds {sorted(f.keys())})."
            )
        read = {k: torch.as_tensor(f[k][()]) for k in
                ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations") if k in f}
    obs, act = read["observations"], read["actions"]
    n = obs.shape[0]
    if n == 0:
        raise TransitionError(f"{path}: 'observations' is empty.")
    for key, value in read.items():
        if value.shape[0] != n:
            raise TransitionError(f"{path}: {key!r} has {value.shape[0]} rows, 'observations' has {n}.")
    obs, act = obs.reshape(n, -1), act.reshape(n, -1)
    flag = lambda k: read[k].reshape(n).bool() if k in read else torch.zeros(n, dtype=torch.bool)  # noqa: E731
    terminals, timeouts = flag("terminals"), flag("timeouts")
    end = terminals | timeouts
    end[-1] = True  # the file's end closes its last episode
    episode = torch.cat([torch.zeros(1, dtype=torch.int64), end[:-1].to(torch.int64).cumsum(0)])
    reward = read.get("rewards", torch.zeros(n)).reshape(n, 1)
    if "next_observations" in read:
        next_obs = read["next_observations"].reshape(n, -1)
        raw = TensorDict(observation=obs, action=act, episode=episode, next=TensorDict(
            observation=next_obs, reward=reward, done=end[:, None], terminated=terminals[:, None],
            truncated=(end & ~terminals)[:, None], batch_size=[n]), batch_size=[n])
        _check_no_crossing(obs, next_obs, episode, end, str(path))
        return convert_offline_dataset(raw, "minari")
    # no next observations stored: the following row's, and each episode's last row (no next state) is
    # dropped, as D4RL's zeroed done rows are (convert_offline_dataset's "d4rl" rule)
    next_obs = torch.cat([obs[1:], torch.zeros_like(obs[:1])])
    next_obs[end] = 0.0
    raw = TensorDict(observation=obs, action=act, next=TensorDict(
        observation=next_obs, reward=reward, done=end[:, None], terminated=terminals[:, None],
        truncated=(end & ~terminals)[:, None], batch_size=[n]), batch_size=[n])
    return convert_offline_dataset(raw, "d4rl")


def load_dumped_buffer(path: str | os.PathLike) -> TensorDict:
    """A replay buffer dumped with ``rb.dumps(path)`` as transitions, in the order it was written.

    Reads ``path/storage`` (memmap + JSON) only. Episodes: the data's ``episode`` key, else TorchRL's
    ``("collector", "traj_ids")``, else the ``("next", "done")`` flags; a ring buffer that wrapped is
    read oldest row first.
    """
    path = Path(path)
    storage = path / "storage"
    if not (storage / "storage_metadata.json").exists():
        raise FileNotFoundError(
            f"{path} is not a dumped TorchRL replay buffer (no storage/storage_metadata.json): write one with "
            f"rb.dumps(path)."
        )
    length = int(json.loads((storage / "storage_metadata.json").read_text()).get("len", 0))
    if length == 0:
        raise TransitionError(f"{path}: the dumped buffer is empty.")
    td = TensorDict.load_memmap(storage)
    if td.batch_dims != 1:
        raise TransitionError(
            f"{path}: a storage of batch shape {tuple(td.batch_size)}; one transition per row ([N]) is read here. "
            f"Flatten the buffer's contents (rb[:].reshape(-1), each env's episodes apart) and dump that."
        )
    td = td[:length]
    cursor_file = path / "writer" / "metadata.json"
    if cursor_file.exists():
        meta = json.loads(cursor_file.read_text())
        cursor, written = meta.get("cursor"), meta.get("write_count", 0)
        if isinstance(cursor, int) and isinstance(written, int) and written > length and 0 < cursor < length:
            order = torch.cat([torch.arange(cursor, length), torch.arange(cursor)])  # oldest first
            td = td[order]
    td = td.exclude("index").to_tensordict()
    for key in ("observation", "action", ("next", "observation")):
        if key not in td.keys(include_nested=True):
            raise TransitionError(f"{path}: the dumped buffer has no {key!r} (keys: "
                                  f"{sorted(map(str, td.keys(True, True)))}).")
    keys = set(td.keys(include_nested=True, leaves_only=True))
    if STEP_COUNT_KEY in keys and NEXT_STEP_COUNT_KEY in keys:
        check_episode_boundaries(td, str(path))
    n = td.batch_size[0]
    done = torch.zeros(n, dtype=torch.bool)
    for flag in ("done", "terminated", "truncated"):
        if ("next", flag) in keys:
            done |= td.get(("next", flag)).reshape(n, -1).any(-1)
    if "episode" in keys:
        episode = td.get("episode").reshape(n).to(torch.int64)
    elif ("collector", "traj_ids") in keys:
        episode = td.get(("collector", "traj_ids")).reshape(n).to(torch.int64)
    else:
        episode = torch.cat([torch.zeros(1, dtype=torch.int64), done[:-1].to(torch.int64).cumsum(0)])
    _check_no_crossing(td.get("observation"), td.get(("next", "observation")), episode, done, str(path))
    td.set("episode", episode)
    return convert_offline_dataset(td, "minari")


def _flat(x) -> torch.Tensor:
    """An episode's observations as ``[T, d]``: a dict space's entries concatenated in key order."""
    if isinstance(x, dict):
        return torch.cat([_flat(x[k]) for k in sorted(x)], -1)
    t = torch.as_tensor(x)
    return t.reshape(t.shape[0], -1)


def _minari_local(dataset_id: str) -> bool:
    """Whether Minari's own folder holds ``dataset_id`` (``$MINARI_DATASETS_PATH``, default ``~/.minari/datasets``)."""
    root = Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))
    return (root / dataset_id / "data").is_dir()


def _torchrl_copy(root, source: str, dataset_id: str) -> bool:
    """Whether TorchRL has processed ``dataset_id`` under ``root`` (default: its own dataset folder)."""
    if root is None:
        from torchrl.data.datasets.utils import _get_root_dir  # TorchRL's default, wherever it keeps it

        root = _get_root_dir(source)
    return (Path(root) / dataset_id / "meta.json").exists()


def _minari_dataset(name: str, download: bool) -> tuple[TensorDict, DatasetInfo]:
    """Minari's own reader (``minari.load_dataset``: the local folder, the hub only with ``download``).

    Not TorchRL's ``MinariExperienceReplay``: on a dataset written by Minari 0.5.4, TorchRL 0.15's local reader
    (``load_from_local_minari=True``) numbered every row episode 0 and set no done flag (measured 2026-12-24 on
    the dataset ``tests/test_datasets.py`` writes), which joins all episodes into one. A loop per episode, not
    per row.
    """
    try:
        import minari
    except ImportError as e:
        raise ImportError("Minari datasets need minari: pip install 'torchrl_ccil[datasets]'.") from e
    dataset_id = name.partition(":")[2]
    try:
        ds = minari.load_dataset(dataset_id, download=download)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{name}: {e}") from e
    parts = []
    for k, ep in enumerate(ds.iterate_episodes()):
        obs, act = _flat(ep.observations), _flat(ep.actions)
        t = act.shape[0]
        if obs.shape[0] != t + 1:
            raise TransitionError(f"{name}: episode {ep.id} has {obs.shape[0]} observations for {t} actions "
                                  f"(Minari stores T + 1).")
        term = torch.as_tensor(ep.terminations).reshape(t, 1).bool()
        trunc = torch.as_tensor(ep.truncations).reshape(t, 1).bool()
        trunc[-1] |= ~term[-1]  # the recorded episode ends here whatever its flags say
        parts.append(TensorDict(observation=obs[:-1], action=act, episode=torch.full((t,), k, dtype=torch.int64),
                                next=TensorDict(observation=obs[1:], reward=torch.as_tensor(ep.rewards).reshape(t, 1),
                                                done=term | trunc, terminated=term, truncated=trunc, batch_size=[t]),
                                batch_size=[t]))
    if not parts:
        raise TransitionError(f"{name}: the dataset has no episode.")
    env_spec = getattr(ds.spec, "env_spec", None)
    fingerprint = hashlib.sha1(f"{name}:{ds.total_episodes}:{ds.total_steps}".encode()).hexdigest()[:12]
    data = convert_offline_dataset(torch.cat(parts), "minari")
    return data, DatasetInfo("minari", name, getattr(env_spec, "id", None), fingerprint)


def _torchrl_dataset(name: str, root, download: bool) -> tuple[TensorDict, DatasetInfo]:
    from torchrl.data.datasets import load_dataset  # TorchRL's registry of dataset prefixes

    source = name.partition(":")[0]
    kwargs = {} if root is None else {"root": str(Path(root))}
    if source == "d4rl":
        kwargs["direct_download"] = True  # D4RL's own files, without the d4rl package
    try:
        rb = load_dataset(name, batch_size=1, download=download, **kwargs)
    except ValueError as e:
        if "Unknown dataset" in str(e) or "prefix" in str(e).lower():
            raise OptionError(f"{name!r}: {e}") from e
        raise
    td = rb.storage[:]
    raw_rows = td.batch_size[0]
    data = convert_offline_dataset(td, "d4rl" if source == "d4rl" else "minari")
    fingerprint = hashlib.sha1(f"{name}:{raw_rows}".encode()).hexdigest()[:12]
    return data, DatasetInfo(source, name, None, fingerprint, raw_rows - data.batch_size[0])


def open_dataset(
    dataset: str | os.PathLike, *, root: str | os.PathLike | None = None, download: bool = True
) -> tuple[TensorDict, DatasetInfo]:
    """Read ``dataset`` (see the module doc) as checked transitions, and say where it came from.

    Args:
        dataset: ``"<prefix>:<id>"`` (``minari``, ``d4rl``, any ``torchrl.data.datasets.load_dataset``
            prefix), a ``.hdf5``/``.h5`` file, or a folder written by ``rb.dumps``.
        root: TorchRL's dataset root for ``<prefix>:<id>`` (default: TorchRL's cache).
        download: allow TorchRL to download a dataset it has not processed yet.

    Raises:
        FileNotFoundError: a path that does not exist, or a folder that is not a dumped buffer.
        TransitionError: missing keys, NaN/inf, an empty dataset, or a transition crossing an episode end.
    """
    text = str(dataset)
    path = Path(text).expanduser()
    prefix, sep, rest = text.partition(":")
    if sep and not rest and prefix.isidentifier() and len(prefix) > 1 and not path.exists():
        raise OptionError(f"expected '{prefix}:<dataset id>' (e.g. 'minari:mujoco/hopper/expert-v0'), got {text!r}.")
    if sep and rest and not path.exists() and "/" not in prefix and len(prefix) > 1:
        if prefix == "minari" and not _minari_local(rest) and _torchrl_copy(root, "minari", rest):
            data, info = _torchrl_dataset(text, root, False)  # TorchRL's processed copy, read offline
        elif prefix == "minari":
            data, info = _minari_dataset(text, download)
        else:
            data, info = _torchrl_dataset(text, root, download)
    elif path.suffix.lower() in HDF5_SUFFIXES:
        data = load_hdf5_dataset(path)
        info = DatasetInfo("hdf5", text, None, _files_fingerprint(path), _hdf5_rows(path) - data.batch_size[0])
    elif path.is_dir():
        data = load_dumped_buffer(path)
        info = DatasetInfo("buffer", text, None, _files_fingerprint(path / "storage"))
    elif path.exists():
        raise OptionError(f"{text}: not a dataset this reads (a .hdf5/.h5 file, a folder written by rb.dumps, or "
                          f"'<prefix>:<id>' such as 'minari:mujoco/hopper/expert-v0').")
    else:
        raise FileNotFoundError(f"no dataset at {text}: expected a .hdf5/.h5 file, a folder written by rb.dumps, "
                                f"or '<prefix>:<id>' such as 'minari:mujoco/hopper/expert-v0'.")
    _check_finite(data, text)
    return data, info


def _hdf5_rows(path: Path) -> int:
    import h5py

    with h5py.File(path, "r") as f:
        return int(f["observations"].shape[0])


def load_external_dataset(
    name: str, *, root: str | os.PathLike | None = None, download: bool = True
) -> TensorDict:
    """``"d4rl:<id>"`` / ``"minari:<id>"`` as checked transitions: :func:`~torchrl_ccil.data.open_dataset`'s data.

    Kept for callers of 0.1; ``open_dataset`` also says where the data came from (``DatasetInfo``) and reads
    HDF5 files and dumped buffers. ``root`` is TorchRL's dataset root (default ``~/.cache/torchrl/{d4rl,minari}``);
    a dataset already processed there loads offline (``download=False``).
    """
    source, _, dataset_id = name.partition(":")
    if source not in EXTERNAL_SOURCES or not dataset_id:
        raise OptionError(f"expected 'd4rl:<dataset id>' or 'minari:<dataset id>', got {name!r}.")
    return open_dataset(name, root=root, download=download)[0]
