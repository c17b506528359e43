"""Subnormal floats are flushed while a model trains and leave no trace in the model or the caller's mode."""

import torch

from torchrl_ccil.data import make_replay_buffer
from torchrl_ccil.dynamics import DynamicsConfig, fit_dynamics, flush_denormals, zero_subnormals
from torchrl_ccil.dynamics.denormals import flush_denormals_enabled

from conftest import linear_transitions


def test_flush_denormals_scopes_the_mode_and_keeps_the_callers():
    assert not flush_denormals_enabled()
    with flush_denormals() as supported:
        if supported:  # x86 with SSE3: a subnormal times one reads as zero
            assert flush_denormals_enabled() and (torch.full((1,), 1e-39) * 1.0).item() == 0.0
    assert not flush_denormals_enabled() and (torch.full((1,), 1e-39) * 1.0).item() > 0.0
    if torch.set_flush_denormal(True):  # a caller who turned it on keeps it on
        try:
            with flush_denormals():
                pass
            assert flush_denormals_enabled()
        finally:
            torch.set_flush_denormal(False)


def test_zero_subnormals_counts_and_zeroes_only_subnormals_in_either_mode():
    for mode in (False, True):  # read from the bits: while flushing, float compares see subnormals as zero
        if mode and not torch.set_flush_denormal(True):
            continue
        try:
            lin = torch.nn.Linear(3, 2)
            with torch.no_grad():
                lin.weight.copy_(torch.tensor([[0.25, -0.5, 0.5], [1e-30, 0.0, -1.0]]))
                bits = lin.weight.view(torch.int32)
                bits[0, 0] = 1  # the smallest positive subnormal
                bits[0, 1] = -(2**31) + 0x00400000  # a negative one
            before = lin.weight.detach().clone()
            assert zero_subnormals(lin) == 2
            assert lin.weight.view(torch.int32)[0, :2].eq(0).all() and torch.equal(lin.weight[0, 2:], before[0, 2:])
            assert torch.equal(lin.weight[1], before[1])  # 1e-30 is a normal float32: kept
            half = torch.tensor([6e-8, 1.0], dtype=torch.float64).to(torch.float16) if not mode else None
            if half is not None:
                assert zero_subnormals([half]) == 1 and half[1] == 1  # other float types too
        finally:
            torch.set_flush_denormal(False)


def test_a_decorated_function_leaves_the_mode_as_it_found_it():
    @flush_denormals()
    def work():
        return flush_denormals_enabled()

    supported = torch.set_flush_denormal(False)  # whether the CPU has the mode (it stays off out here)
    assert work() is supported  # on inside, where supported
    assert not flush_denormals_enabled()


def test_fit_dynamics_leaves_no_subnormal_weight_and_restores_the_mode():
    td, _, _ = linear_transitions(n=256, d=3, k=1, seed=0)
    model, report = fit_dynamics(make_replay_buffer(td), DynamicsConfig(hidden_sizes=(16,), epochs=3,
                                                                        weight_decay=1e-2, progress=False))
    assert not flush_denormals_enabled()
    tiny = torch.finfo(torch.float32).tiny
    for p in model.parameters():
        assert not ((p != 0) & (p.abs() < tiny)).any()
    assert report.epochs_run == 3
