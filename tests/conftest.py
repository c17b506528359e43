import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
if os.environ.get("PYTEST_XDIST_WORKER"):  # one worker per core: one thread each (and in the recipes they start)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

XDIST = bool(os.environ.get("PYTEST_XDIST_WORKER"))
if XDIST:
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_thread_per_worker():
    """Back to one thread after each test: the recipe and ``ccil-report`` run in-process and set one thread per
    core, and every later test of that worker then ran two threads beside the other worker's (measured: the
    dynamics tests' fixture took 64 s instead of 3 s after the diagnose file's report ran on the same worker)."""
    yield
    if XDIST and torch.get_num_threads() != 1:
        torch.set_num_threads(1)

# Test files by decreasing measured cost (`pytest --durations=0`, 2026-12-20). `--dist loadfile` hands each worker
# whole files in collection order (`--no-loadscope-reorder` in pyproject.toml; by default xdist orders files by
# their number of tests, which started the few-test, slow racing, drone and recipe-resume files last and left one
# worker running alone for minutes): the longest start first and the short ones fill in at the end.
SLOW_FILES_FIRST = ("test_recipe.py", "test_recipe_resume.py", "test_distributed.py", "test_benchmarks.py",
                    "test_f1tenth.py", "test_drone.py", "test_ensemble.py", "test_property_campaign.py",
                    "test_envs.py", "test_experts.py", "test_dmc.py", "test_ground_truth.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests stay in order


SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REFERENCE_DATA = SHARED / "data" / "ccil-reference"


def linear_transitions(n=512, d=3, k=1, seed=0, A=None, B=None, episode_len=None):
    """Transitions of s' = s + A s + B a (a known, smooth system)."""
    g = torch.Generator().manual_seed(seed)
    if A is None:
        A = 0.1 * torch.eye(d) + 0.02 * torch.randn(d, d, generator=g)
    if B is None:
        B = 0.2 * torch.randn(d, k, generator=g)
    s = torch.randn(n, d, generator=g)
    a = torch.randn(n, k, generator=g)
    nxt = s + s @ A.T + a @ B.T
    td = TensorDict(observation=s, action=a, next=TensorDict(observation=nxt, batch_size=[n]), batch_size=[n])
    return td, A, B


def jump_transitions(n=2000, seed=0):
    """1-d system with a jump at s = 0: s' = s + 0.1 a + 0.5·[s > 0] (a discontinuity)."""
    g = torch.Generator().manual_seed(seed)
    s = 4 * torch.rand(n, 1, generator=g) - 2
    a = torch.randn(n, 1, generator=g)
    nxt = s + 0.1 * a + 0.5 * (s > 0).float()
    return TensorDict(observation=s, action=a, next=TensorDict(observation=nxt, batch_size=[n]), batch_size=[n])


class LinearResidual(nn.Module):
    """f(s, a) = A s + B a (+ c): a dynamics model whose answers are known in closed form."""

    def __init__(self, A, B, c=None):
        super().__init__()
        self.register_buffer("A", A.clone())
        self.register_buffer("B", B.clone())
        self.register_buffer("c", torch.zeros(A.shape[0]) if c is None else c.clone())

    def forward(self, s, a):
        return s + s @ self.A.T + a @ self.B.T + self.c


def linear_dynamics(A, B, c=None) -> TensorDictModule:
    return TensorDictModule(
        LinearResidual(A, B, c), in_keys=["observation", "action"], out_keys=[("next", "observation")]
    )


@pytest.fixture
def linear_data():
    return linear_transitions()


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def entry_point_calls(aug, model, arg) -> dict:
    """Every public entry point that reads transitions, called with ``arg`` where a buffer belongs (``aug``: a fitted
    augmenter, ``model``: a dynamics model): the non-buffer checks of the campaign and of the regression tests."""
    from torchrl_ccil import CCILAugment
    from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics, measure_dynamics, select_dynamics

    tiny = dict(hidden_sizes=(4,), epochs=1, progress=False)
    return {
        "fit": lambda: CCILAugment(**tiny).fit(arg),
        "generate": lambda: aug.generate(arg),
        "write_labels": lambda: aug.write_labels(arg),
        "row_ranges": lambda: aug.row_ranges(arg, 2),
        "build_label_cache": lambda: aug.build_label_cache(arg),
        "calibrate": lambda: aug.calibrate(arg),
        "forward": lambda: aug(arg),
        "fit_dynamics": lambda: fit_dynamics(arg, DynamicsConfig(**tiny)),
        "measure_dynamics": lambda: measure_dynamics(model, arg),
        "select_dynamics": lambda: select_dynamics(arg, [dict(epochs=1)], technique="backtrack", progress=False),
    }


RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def load_recipe(name: str):
    """``recipes/<name>.py`` as a module, loaded from its file: a recipe is a script, not on any import path."""
    spec = importlib.util.spec_from_file_location(f"recipe_{name.replace('/', '_')}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses and tyro resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def run_recipe(argv: list[str]):
    """``recipes/bc_ccil.py``'s ``main(argv)``, in this process, its cells one after another (``--jobs 1``: the
    tests already fill the cores, and a child process per cell costs its start), unless the test asks."""
    argv = argv if any(a.startswith("--jobs") for a in argv) else [*argv, "--jobs", "1"]
    if XDIST and not any(a.startswith("--threads") for a in argv):  # one core per worker
        argv = [*argv, "--threads", "1"]
    return load_recipe("bc_ccil").main(argv)
