"""Every solve path follows the device of its inputs (the CPU always; CUDA where there is a device).

Each test builds the modules on ``device`` and checks that what comes back lives there and agrees
with the CPU solve.
"""

import pytest
import torch
from helpers import PAPER

import mann_torch as mt
from mann_torch.closed_loop import IntervalField
from mann_torch.solve.stacked import StackedField

CHANGE = mt.ChangeSchedule([mt.Change(1.0, "scale", 20.0)])


def _loop(device, batch=(), noise=False):
    kw = dict(dtype=torch.float64, device=device)
    ctrl = mt.BacksteppingMANN(2, **PAPER, seed=0, batch_shape=batch, **kw)
    n = mt.BandLimitedNoise([1e-3, 1e-3], 20.0, batch_shape=batch, **kw) if noise else None
    return mt.ClosedLoop(mt.paper_plant(**kw), ctrl, mt.Constant(0.1, **kw), CHANGE, noise=n)


def test_the_modules_and_the_state_follow_the_device(device):
    loop = _loop(device, (3,))
    y = loop.initial_state(torch.zeros(2, device=device))
    assert y.device.type == device.type and y.dtype == torch.float64
    assert loop(torch.tensor(0.1, device=device), y).device.type == device.type


def test_the_stacked_field_on_the_device_matches_the_cpu_reference(device):
    for batch in ((), (40,)):
        loop, cpu = _loop(device, batch, noise=True), _loop("cpu", batch, noise=True)
        iv = loop.changes.intervals(0.0, 1.0, 2, dtype=torch.float64, device=device)[0]
        y = loop.initial_state(torch.full((2,), 0.05, device=device)) + 0.01
        t = torch.tensor(0.3, dtype=torch.float64, device=device)
        got = StackedField(loop, iv.scale, iv.offset, y.shape[:-1])(t, y)
        civ = cpu.changes.intervals(0.0, 1.0, 2)[0]
        ref = IntervalField(cpu, civ.scale, civ.offset)(t.cpu(), y.cpu())
        assert got.device.type == device.type
        assert (got.cpu() - ref).abs().max() <= 1e-12 * ref.abs().max()


@pytest.mark.slow  # on the CPU both solvers are tested in test_simulate; gpu_checks.sh runs -m slow
def test_both_solvers_on_the_device(device):
    kw = dict(record="default", rtol=1e-8, atol=1e-10)
    for batch in ((), (40,)):
        ref = mt.simulate(_loop("cpu", batch), torch.zeros(2), (0.0, 1.5), solver="fast", **kw)
        for solver in ("fast", "torchdiffeq"):
            tr = mt.simulate(
                _loop(device, batch), torch.zeros(2, device=device), (0.0, 1.5), solver=solver, **kw
            )
            assert tr.x.device.type == tr.final_state.device.type == tr.t.device.type == device.type
            assert (tr.x.cpu() - ref.x).abs().max() < 1e-7, (solver, batch)
            assert (tr.q[0].cpu() - ref.q[0]).abs().max() < 1e-6


def test_dopri5_on_the_device_closed_form(device):
    from mann_torch.solve.dopri5 import dopri5

    A = torch.tensor([[0.0, 1.0], [-4.0, -0.2]], dtype=torch.float64, device=device)
    y0 = torch.tensor([[1.0, 0.0]] * 40, dtype=torch.float64, device=device)
    t = torch.linspace(0.0, 2.0, 11, dtype=torch.float64, device=device)
    sol = dopri5(lambda tt, y: y @ A.T, y0, t, rtol=1e-10, atol=1e-12)
    exact = torch.stack([y0 @ torch.linalg.matrix_exp(A * tk).T for tk in t])
    assert sol.y.device.type == device.type and (sol.y - exact).abs().max() < 1e-8
