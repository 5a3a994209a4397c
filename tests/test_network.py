"""Every hand-coded derivative against autograd in float64, plus the mutation check."""

import torch
from conftest import AUTOGRAD_TOL
from torch.func import jacrev, jvp

from mann_torch import memory as mem
from mann_torch import network as net

M, N = 5, 4


def _random(seed=0, batch=(3,)):
    g = torch.Generator().manual_seed(seed)
    x_tilde = torch.randn(*batch, M, generator=g)
    V = torch.randn(*batch, M + 1, N, generator=g)
    W = torch.randn(*batch, N + 1, generator=g)
    e = torch.randn(*batch, generator=g)
    return x_tilde, V, W, e


def _sigma_hat_of_s(s):
    q = torch.sigmoid(s)
    return net.sigma_hat(q)


def law_errors() -> dict:
    """Max deviation of each hand-coded term from its autograd counterpart (unbatched loop)."""
    x_tilde, V, W, e = _random()
    errs = {}
    for b in range(x_tilde.shape[0]):
        xe = net.augment(x_tilde[b])
        Vb, Wb, eb = V[b], W[b], e[b]
        s = net.pre_activation(Vb, xe)
        q = torch.sigmoid(s)
        d = net.sigma_prime_diag(q)
        # sigma_hat_prime = d sigma_hat / d s
        J = jacrev(_sigma_hat_of_s)(s)
        errs["sigma_hat_prime"] = max(
            errs.get("sigma_hat_prime", 0), float((net.sigma_hat_prime(q) - J).abs().max())
        )
        # sigma_hat_prime V^T x_e = directional derivative of sigma_hat(s) along s  (jvp)
        _, dir_der = jvp(lambda V_, xe=xe: _sigma_hat_of_s(net.pre_activation(V_, xe)), (Vb,), (Vb,))
        W_dot = net.W_hat_dot(Wb, q, d, s, eb, torch.tensor(1.0), torch.tensor(0.0))
        errs["W_law"] = max(
            errs.get("W_law", 0), float((W_dot - (net.sigma_hat(q) - dir_der) * eb).abs().max())
        )
        # V law = e * d(W^T sigma_hat)/dV (memory term held fixed)
        grad_V = jacrev(
            lambda V_, Wb=Wb, xe=xe: net.nn_output(Wb, torch.sigmoid(net.pre_activation(V_, xe)))
        )(Vb)
        V_dot = net.V_hat_dot(Vb, xe, Wb, d, eb, torch.tensor(1.0), torch.tensor(0.0))
        errs["V_law"] = max(errs.get("V_law", 0), float((V_dot - eb * grad_V).abs().max()))
        # gain norms: ||x_e W^T sigma'||_F^2 = ||dh/dV||_F^2 and ||sigma' V^T x_e||^2 = ||jvp||^2
        g_ref = (grad_V**2).sum() + (dir_der**2).sum()
        errs["gain_norms"] = max(
            errs.get("gain_norms", 0), float((net.gain_norms(xe, Wb, d, s) - g_ref).abs())
        )
    return errs


def test_hand_coded_terms_match_autograd():
    errs = law_errors()
    for name, err in errs.items():
        assert err < AUTOGRAD_TOL, f"{name}: deviation {err:.3e} from autograd"


def test_kappa_terms_are_linear_decay():
    x_tilde, V, W, e = _random(1)
    xe = net.augment(x_tilde)
    s = net.pre_activation(V, xe)
    q = torch.sigmoid(s)
    d = net.sigma_prime_diag(q)
    kappa, C = torch.tensor(0.3), torch.tensor(2.0)
    dW = net.W_hat_dot(W, q, d, s, e, C, kappa) - net.W_hat_dot(W, q, d, s, e, C, torch.tensor(0.0))
    dV = net.V_hat_dot(V, xe, W, d, e, C, kappa) - net.V_hat_dot(V, xe, W, d, e, C, torch.tensor(0.0))
    torch.testing.assert_close(dW, -C * kappa * W)
    torch.testing.assert_close(dV, -C * kappa * V)


def test_wrong_sigma_prime_is_caught(monkeypatch):
    """Mutation check: a deliberately wrong sigma' (s + s**2) must fail the autograd comparison."""
    monkeypatch.setattr(net, "sigma_prime_diag", lambda q: q + q**2)
    errs = law_errors()
    assert errs["sigma_hat_prime"] > 1e-3
    assert errs["W_law"] > 1e-3 and errs["V_law"] > 1e-3 and errs["gain_norms"] > 1e-3


def test_layer_uses_the_checked_sigma_prime(monkeypatch):
    """The layer's hot path goes through network.sigma_prime_diag, so the check covers it."""
    from mann_torch import MemoryAugmentedLayer

    layer = MemoryAugmentedLayer(M, N, 2)
    x_tilde, _, _, e = _random(2)
    ref = layer.derivatives(x_tilde, e)
    monkeypatch.setattr(net, "sigma_prime_diag", lambda q: q + q**2)
    mutated = layer.derivatives(x_tilde, e)
    assert (ref[0] - mutated[0]).abs().max() > 1e-6


def test_memory_read_and_write_match_definitions():
    g = torch.Generator().manual_seed(3)
    n_s = 3
    mu = torch.randn(2, N, n_s, generator=g)
    q = torch.rand(2, N, generator=g)
    W = torch.randn(2, N + 1, generator=g)
    e = torch.randn(2, generator=g)
    z, M_r = mem.memory_read(mu, q)
    for b in range(2):
        z_ref = torch.softmax(mu[b].T @ q[b], 0)
        torch.testing.assert_close(z[b], z_ref)
        torch.testing.assert_close(M_r[b], mu[b] @ z_ref)
        mu_dot = mem.memory_write(mu[b], z[b], q[b], W[b], e[b], torch.tensor(0.75))
        for j in range(n_s):
            ref = z_ref[j] * (-mu[b][:, j] + 0.75 * q[b] + W[b][:N] * e[b])
            torch.testing.assert_close(mu_dot[:, j], ref)


def test_nn_output_with_memory_matches_paper_form():
    x_tilde, V, W, _ = _random(4)
    xe = net.augment(x_tilde)
    q = torch.sigmoid(net.pre_activation(V, xe))
    M_r = torch.randn_like(q)
    h = net.nn_output(W, q, M_r)
    ref = (W * (net.sigma_hat(q) + torch.cat([M_r, torch.zeros_like(M_r[..., :1])], -1))).sum(-1)
    torch.testing.assert_close(h, ref)
