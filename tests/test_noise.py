"""Measurement noise (mann_torch.noise): a seeded, band-limited, smooth n(t) that only the controller sees."""

import math

import numpy as np
import pytest
import torch
from helpers import PAPER, paper_loop

import mann_torch as mt
from mann_torch import ConfigError
from mann_torch.oracle.scipy_loop import PaperClosedLoop, simulate_scipy, uniform_weights

CHANGE = mt.paper_scenario(1)  # the oracle comparison stops after its first change (t = 5)


def test_same_seed_same_noise_and_independent_draws_per_plant():
    t = torch.linspace(0.0, 2.0, 201).view(-1, 1)
    a = mt.BandLimitedNoise([1e-3, 2e-3], 20.0, seed=4, batch_shape=(3,))
    b = mt.BandLimitedNoise([1e-3, 2e-3], 20.0, seed=4, batch_shape=(3,))
    c = mt.BandLimitedNoise([1e-3, 2e-3], 20.0, seed=5, batch_shape=(3,))
    na = a(t)
    assert na.shape == (201, 3, 2) and a(torch.tensor(0.5)).shape == (3, 2)
    assert torch.equal(na, b(t)) and not torch.allclose(na, c(t))
    corr = np.corrcoef(na[:, :, 0].T.numpy())  # the plants' draws are uncorrelated
    assert np.abs(corr[np.triu_indices(3, 1)]).max() < 0.5
    assert torch.allclose(a(torch.tensor(0.5)), na[50].squeeze(0), atol=1e-15)  # 0-dim and batched t agree


def test_standard_deviation_and_spectrum_match_the_request():
    """Over 100 s at 1 kHz: the sample std is the requested one per component (within 5%), no power
    above the bandwidth, and the power spread over the band (each half holds 25-75% of it)."""
    std, F = torch.tensor([1e-3, 5e-4]), 20.0
    noise = mt.BandLimitedNoise(std, F, seed=0)
    fs, T = 1000.0, 100.0
    t = torch.arange(0.0, T, 1.0 / fs).view(-1)
    v = noise(t)  # an unbatched noise: t (T,) gives (T, n)
    assert v.shape == (len(t), 2)
    got = v.std(0)
    assert ((got - std).abs() / std).max() < 0.05, got
    spec = np.abs(np.fft.rfft(v[:, 0].numpy() * np.hanning(len(t)))) ** 2  # windowed: little leakage
    freqs = np.fft.rfftfreq(len(t), 1.0 / fs)
    total = spec[1:].sum()
    assert spec[freqs > F * 1.02].sum() < 1e-6 * total  # band-limited (the window leaks below 1e-6)
    low = spec[(freqs > 0) & (freqs <= F / 2)].sum() / total
    assert 0.25 < low < 0.75, low


def test_noise_is_smooth_for_the_adaptive_solver():
    """n(t) is a finite sum of sinusoids: its difference quotients converge (a smooth function)."""
    noise = mt.BandLimitedNoise(1e-3, 20.0, n=1, seed=2)
    t0 = torch.tensor(0.3)
    d = [float((noise(t0 + h) - noise(t0 - h))[0] / (2 * h)) for h in (1e-3, 5e-4)]
    assert math.isclose(d[0], d[1], rel_tol=1e-3)


@pytest.mark.parametrize("solver", ["torchdiffeq", "fast"])
def test_zero_std_reproduces_the_noise_free_run_exactly(solver):
    kw = dict(solver=solver, record="default")
    clean = mt.simulate(paper_loop(CHANGE), torch.zeros(2), (0.0, 2.0), **kw)
    loop = paper_loop(CHANGE)
    loop = mt.ClosedLoop(
        loop.plant, loop.controller, loop.reference, loop.changes, noise=mt.BandLimitedNoise([0.0, 0.0], 20.0)
    )
    quiet = mt.simulate(loop, torch.zeros(2), (0.0, 2.0), **kw)
    assert quiet.nfe == clean.nfe
    for name in ("x", "e", "u", "K", "h_hat", "final_state"):
        assert torch.equal(getattr(quiet, name), getattr(clean, name)), name


def _noisy_loop(std=1e-3, batch=()):
    w = uniform_weights(0)
    ctrl = mt.BacksteppingMANN(2, **PAPER, weights={k: torch.as_tensor(v) for k, v in w.items()})
    noise = mt.BandLimitedNoise([std, std], 20.0, seed=3, batch_shape=batch)
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), CHANGE, noise=noise), w


@pytest.mark.parametrize("solver", [pytest.param("torchdiffeq", marks=pytest.mark.slow), "fast"])
def test_the_oracle_with_the_same_noise_function_agrees(solver):
    """The independent NumPy/SciPy loop, given the same n(t) as a plain function, gives the same e_1."""
    loop, w = _noisy_loop()

    def n_of(t):
        return loop.noise(torch.tensor(np.array(t), dtype=torch.float64)).numpy()

    oracle = PaperClosedLoop(w, memory="dynamic", noise=n_of)
    ref = simulate_scipy(oracle, 1, t_end=5.6, rtol=1e-8, atol=1e-10)
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 5.6), rtol=1e-8, atol=1e-10, record="minimal", solver=solver)
    assert np.abs(tr.e[:, 0].numpy() - ref.e[:, 0]).max() < 1e-7
    np.testing.assert_allclose(tr.u.numpy(), ref.u, rtol=0, atol=1e-4)
    clean = mt.simulate(
        paper_loop(1, weights={k: torch.as_tensor(v) for k, v in w.items()}),
        torch.zeros(2),
        (0.0, 5.6),
        record="minimal",
        solver=solver,
    )
    assert (tr.e[:, 0] - clean.e[:, 0]).abs().max() > 1e-5  # and the noise does change the run


def test_the_controller_sees_the_noise_the_plant_does_not():
    loop, _ = _noisy_loop(std=1e-2)
    y = loop.initial_state(torch.tensor([0.05, -0.02]))
    t = torch.tensor(0.4)
    seen = loop.measured(t, y)
    assert torch.equal(seen[2:], y[2:]) and torch.allclose(seen[:2] - y[:2], loop.noise(t))
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 0.5), solver="fast")
    assert torch.allclose(tr.e[:, 0], tr.x[:, 0] - 0.1, atol=1e-15)  # e is the plant's own error


def test_batched_noise_is_one_draw_per_plant():
    loop, _ = _noisy_loop(std=1e-2, batch=(2,))
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), solver="fast", record="minimal")
    assert tr.batch_shape == (2,) and (tr.x[:, 0, 0] - tr.x[:, 1, 0]).abs().max() > 1e-6


def test_bad_noise_arguments():
    with pytest.raises(ConfigError, match="std"):
        mt.BandLimitedNoise([-1e-3, 0.0], 20.0)
    with pytest.raises(ConfigError, match="std: expected 3 values"):
        mt.BandLimitedNoise([1e-3, 0.0], 20.0, n=3)
    with pytest.raises(ConfigError, match="n: give the plant order"):
        mt.BandLimitedNoise(1e-3, 20.0)
    with pytest.raises(ConfigError, match="bandwidth"):
        mt.BandLimitedNoise([1e-3], 0.0)
    with pytest.raises(ConfigError, match="n_terms"):
        mt.BandLimitedNoise([1e-3], 20.0, n_terms=0)
    loop = paper_loop(1)
    with pytest.raises(ConfigError, match="noise: expected n = 2"):
        mt.ClosedLoop(loop.plant, loop.controller, loop.reference, noise=mt.BandLimitedNoise([1e-3], 20.0))
    with pytest.raises(ConfigError, match="noise: expected a BandLimitedNoise"):
        mt.ClosedLoop(loop.plant, loop.controller, loop.reference, noise=lambda t: 0.0)


def test_stacked_unbatched_noises_are_the_batched_draws():
    """Stacking the buffers of unbatched noises with different seeds (as the sweep batches loops)
    gives a noise whose element b is the b-th noise, for any batch size (B = n included)."""
    from mann_torch.runner.batching import stack_loops

    for B in (2, 3):
        loops = [
            mt.ClosedLoop(
                mt.paper_plant(),
                mt.BacksteppingMANN(2, N=3, seed=0),
                mt.Constant(0.1),
                noise=mt.BandLimitedNoise([1e-3, 2e-3], 20.0, seed=s),
            )
            for s in range(B)
        ]
        batched, _ = stack_loops(loops, [torch.zeros(2)] * B)
        assert batched.noise.batch_shape() == (B,)
        t = torch.linspace(0.0, 1.0, 7, dtype=torch.float64).view(-1, 1)
        got = batched.noise(t)
        assert got.shape == (7, B, 2)
        for b, lp in enumerate(loops):
            assert torch.equal(got[:, b], lp.noise(t.view(-1)))
            assert torch.equal(batched.noise(torch.tensor(0.3))[b], lp.noise(torch.tensor(0.3)))


def test_the_log_spectrum_spreads_its_lines_evenly_over_three_decades():
    """spectrum="log": the lines' frequencies are log-uniform over (F / 1000, F] (about a third of
    them in each decade, none outside), the std is the requested one over the phases, and the
    default (flat) draw is unchanged by the option's existence."""
    F = 20.0
    noise = mt.BandLimitedNoise(1e-3, F, seed=3, n=1, n_terms=3000, spectrum="log", batch_shape=(400,))
    f = noise.omega.squeeze().numpy() / (2 * math.pi)
    assert f.min() > F / 1000 and f.max() <= F
    decades = np.histogram(np.log10(f / F), bins=[-3, -2, -1, 0])[0] / len(f)
    assert np.abs(decades - 1 / 3).max() < 0.05, decades
    v = noise(torch.tensor(7.0))  # one time, 400 independent draws of the phases
    assert float(v.std()) == pytest.approx(1e-3, rel=0.1)
    flat = mt.BandLimitedNoise(1e-3, F, seed=3, n=1, n_terms=64)
    assert flat.spectrum == "flat" and float(flat.omega.max()) / (2 * math.pi) <= F
    same = mt.BandLimitedNoise(1e-3, F, seed=3, n=1, n_terms=64, spectrum="flat")
    assert torch.equal(flat.omega, same.omega) and torch.equal(flat.phase, same.phase)
    with pytest.raises(ConfigError, match="spectrum"):
        mt.BandLimitedNoise(1e-3, F, n=1, spectrum="pink")


@pytest.mark.parametrize("dtype", [torch.int64, torch.bool, torch.float16])
def test_a_dtype_that_would_truncate_std_is_refused_by_name(dtype):
    """BandLimitedNoise(0.5, ..., dtype=torch.int64).std was [0, 0]: the controller's dtype rule."""
    with pytest.raises(
        ConfigError, match=r"dtype: expected one of \['torch.float32', 'torch.float64'\]"
    ) as info:
        mt.BandLimitedNoise(0.5, 3.0, n=2, dtype=dtype)
    assert info.value.key == "dtype"
