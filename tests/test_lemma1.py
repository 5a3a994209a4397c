"""Lemma 1: with h_1 known exactly, L = int_0^{e_1} alpha beta_1(alpha + y_d) d alpha decreases.

dL/dt = -K_1 e_1^2 along the closed loop."""

import numpy as np
import torch

import mann_torch as mt

# first-order plant: f = 0.3 x - 0.2 x^3, g = 1 + 0.1 x^2, g_bar = 1.5 + 0.2 x^2 (beta = g_bar/g not constant)
f = lambda x: 0.3 * x[..., 0] - 0.2 * x[..., 0] ** 3  # noqa: E731
g = lambda x: 1 + 0.1 * x[..., 0] ** 2  # noqa: E731
g_bar = lambda x: 1.5 + 0.2 * x[..., 0] ** 2  # noqa: E731
beta = lambda v: (1.5 + 0.2 * v**2) / (1 + 0.1 * v**2)  # noqa: E731

theta, w = np.polynomial.legendre.leggauss(40)
theta, w = torch.tensor((theta + 1) / 2), torch.tensor(w / 2)


def h_star(t, x_tilde):
    """h_1 = beta f - y_d' int_0^1 beta(theta e + y_d) d theta (eq. continpfirstorder).

    x_tilde = [x_1, y_d, y_d'].
    """
    x1, yd, yd1 = x_tilde[..., 0], x_tilde[..., 1], x_tilde[..., 2]
    e = x1 - yd
    integral = (w * beta(theta * e.unsqueeze(-1) + yd.unsqueeze(-1))).sum(-1)
    return beta(x1) * f(x_tilde[..., :1]) - yd1 * integral


def lyapunov(e, yd):
    """L = e^2 int_0^1 theta beta(theta e + y_d) d theta."""
    return e**2 * (w * theta * beta(theta * e.unsqueeze(-1) + yd.unsqueeze(-1))).sum(-1)


def test_lemma1_dL_dt_equals_minus_K1_e1_squared():
    plant = mt.StrictFeedbackPlant([f], [g], [g_bar])
    ctrl = mt.BacksteppingMANN(1, known_h={1: h_star}, K=2.0, quadrature_order=12)
    ref = mt.Sinusoid(amplitude=0.5, omega=1.0)
    loop = mt.ClosedLoop(plant, ctrl, ref)
    dt = 1e-3
    tr = mt.simulate(loop, torch.tensor([1.0]), (0.0, 4.0), dt_out=dt, rtol=1e-11, atol=1e-13)
    e, yd, K1 = tr.e[:, 0], tr.y_d, tr.K[:, 0]
    L = lyapunov(e, yd)
    dL = (L[2:] - L[:-2]) / (2 * dt)
    target = -K1[1:-1] * e[1:-1] ** 2
    scale = target.abs().max()
    assert scale > 1e-2  # the test is not vacuous: the error starts large
    assert float((dL - target).abs().max() / scale) < 1e-5
    assert float(L[-1]) < 1e-6 * float(L[0])  # and e_1 -> 0


def test_lemma1_fails_with_a_wrong_h():
    """The same check with a perturbed h is violated (the test above can fail)."""
    plant = mt.StrictFeedbackPlant([f], [g], [g_bar])
    wrong = lambda t, xt: h_star(t, xt) + 0.2  # noqa: E731
    loop = mt.ClosedLoop(plant, mt.BacksteppingMANN(1, known_h={1: wrong}, K=2.0), mt.Sinusoid(0.5, 1.0))
    dt = 1e-3
    tr = mt.simulate(loop, torch.tensor([1.0]), (0.0, 2.0), dt_out=dt, rtol=1e-10, atol=1e-12)
    L = lyapunov(tr.e[:, 0], tr.y_d)
    dL = (L[2:] - L[:-2]) / (2 * dt)
    target = -tr.K[1:-1, 0] * tr.e[1:-1, 0] ** 2
    assert float((dL - target).abs().max() / target.abs().max()) > 1e-2
