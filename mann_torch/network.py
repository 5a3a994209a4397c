r"""The two-layer sigmoid network of one backstepping step and its Lyapunov laws.

Pure functions on batched tensors. Shapes use ``m`` for the network input size
(``x_tilde``), ``N`` for the hidden units, and ``*b`` for any leading batch dims.

Conventions (paper Sec. 4.1; ``docs/paper.md``):

* ``x_e = [x_tilde; 1]``                                  ``(*b, m+1)``
* ``V_hat`` holds the hidden bias as its last row           ``(*b, m+1, N)``
* ``W_hat`` holds the output bias as its last entry         ``(*b, N+1)``
* ``s = V_hat^T x_e`` (pre-activation), ``q = sigma(s)``    ``(*b, N)``
* ``sigma_hat = [q; 1]``                                    ``(*b, N+1)``
* ``sigma_hat_prime = [diag(q(1-q)); 0]``                   ``(*b, N+1, N)``

The hot path never builds ``sigma_hat_prime``: it uses its diagonal
``d = sigma_prime_diag(q)`` (``(*b, N)``). The tests compare every formula here
with autograd in float64.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._util import col

__all__ = [
    "vecmat",
    "augment",
    "pre_activation",
    "sigma_prime_diag",
    "sigma_hat",
    "sigma_hat_prime",
    "nn_output",
    "W_hat_dot",
    "V_hat_dot",
    "gain_norms",
]


def vecmat(x: Tensor, A: Tensor) -> Tensor:
    r"""Batched vector--matrix product ``x^T A``: ``(*b, i), (*b, i, j) -> (*b, j)``.

    One ``matmul`` when ``x`` has no batch dims (the solo hot path), else the
    ``unsqueeze``/``squeeze`` form that broadcasts the batch dims; under ``torch.compile``
    a broadcast product and sum, which the compiler fuses with its neighbours.
    """
    if torch.compiler.is_compiling():  # a reduction the compiler fuses, not a library matmul call
        return (x.unsqueeze(-1) * A).sum(-2)
    if x.dim() == 1:
        return x @ A
    return (x.unsqueeze(-2) @ A).squeeze(-2)


def augment(x_tilde: Tensor) -> Tensor:
    r"""Append the bias input: ``x_e = [x_tilde; 1]``, ``(*b, m) -> (*b, m+1)``."""
    return torch.nn.functional.pad(x_tilde, (0, 1), value=1.0)


def pre_activation(V_hat: Tensor, x_e: Tensor) -> Tensor:
    r"""Hidden pre-activation ``s = V_hat^T x_e``.

    Parameters
    ----------
    V_hat: ``(*b, m+1, N)``
    x_e: ``(*b, m+1)``

    Returns
    -------
    ``(*b, N)``
    """
    return vecmat(x_e, V_hat)


def sigma_prime_diag(q: Tensor) -> Tensor:
    r"""Derivative of the logistic sigmoid expressed through its value: :math:`\sigma'(s) = q(1-q)`.

    This is the diagonal of :func:`sigma_hat_prime` and the one place the hand-coded
    :math:`\sigma'` lives; every law below uses it.

    Parameters
    ----------
    q: ``(*b, N)`` -- the sigmoid values ``sigma(s)``.
    """
    return torch.addcmul(q, q, q, value=-1.0)  # q - q^2: one kernel


def sigma_hat(q: Tensor) -> Tensor:
    r"""``sigma_hat = [q; 1]``, ``(*b, N) -> (*b, N+1)`` (paper Sec. 4.1)."""
    return torch.nn.functional.pad(q, (0, 1), value=1.0)


def sigma_hat_prime(q: Tensor) -> Tensor:
    r"""The Jacobian of ``sigma_hat`` with respect to ``s``: ``[diag(q(1-q)); 0]``.

    Parameters
    ----------
    q: ``(*b, N)``

    Returns
    -------
    ``(*b, N+1, N)`` -- the last row (the constant bias unit) is zero.
    """
    D = torch.diag_embed(sigma_prime_diag(q))
    return torch.cat([D, torch.zeros_like(D[..., :1, :])], dim=-2)


def nn_output(W_hat: Tensor, q: Tensor, M_r: Tensor | None = None) -> Tensor:
    r"""Network output with the memory read added to the hidden layer (eq. nnoutput).

    .. math:: \hat h = \hat W^T\left(\hat\sigma + [M_r; 0]\right)
              = \hat W_{1:N}^T (q + M_r) + \hat W_{N+1}

    Parameters
    ----------
    W_hat: ``(*b, N+1)``
    q: ``(*b, N)``
    M_r: ``(*b, N)`` or ``None`` (no memory: the plain NN of the paper).

    Returns
    -------
    ``(*b,)``
    """
    hidden = q if M_r is None else q + M_r
    return torch.linalg.vecdot(W_hat[..., :-1], hidden) + W_hat[..., -1]


def W_hat_dot(
    W_hat: Tensor,
    q: Tensor,
    d: Tensor,
    s: Tensor,
    e: Tensor,
    C_w: Tensor,
    kappa: Tensor,
    ds: Tensor | None = None,
) -> Tensor:
    r"""Output-layer update law (eq. nnupdate).

    .. math:: \dot{\hat W} = C_w\left((\hat\sigma - \hat\sigma' \hat V^T x_e) e - \kappa \hat W\right)

    With ``sigma_hat_prime = [diag(d); 0]`` and ``s = V_hat^T x_e`` the bracket is
    ``[q - d*s; 1] e``.

    Parameters
    ----------
    W_hat: ``(*b, N+1)``;  q, d, s: ``(*b, N)``;  e: ``(*b,)``;
    C_w, kappa: scalars or ``(*b,)`` tensors;  ds: ``d * s`` if the caller has it.

    Returns
    -------
    ``(*b, N+1)``
    """
    drive = torch.nn.functional.pad(q - (d * s if ds is None else ds), (0, 1), value=1.0) * col(C_w * e)
    return torch.addcmul(drive, W_hat, col(C_w * kappa), value=-1.0)


def V_hat_dot(
    V_hat: Tensor,
    x_e: Tensor,
    W_hat: Tensor,
    d: Tensor,
    e: Tensor,
    C_v: Tensor,
    kappa: Tensor,
    Wd: Tensor | None = None,
) -> Tensor:
    r"""Hidden-layer update law (eq. nnupdate).

    .. math:: \dot{\hat V} = C_v\left(x_e\, e\, \hat W^T \hat\sigma' - \kappa \hat V\right)

    ``W_hat^T sigma_hat_prime = W_hat[:N] * d`` is a row of N entries, so the drive is the
    outer product ``x_e (W_hat[:N] d)^T e``; it equals ``e * d(W_hat^T sigma_hat)/dV_hat``.

    Parameters
    ----------
    V_hat: ``(*b, m+1, N)``;  x_e: ``(*b, m+1)``;  W_hat: ``(*b, N+1)``;  d: ``(*b, N)``;
    e: ``(*b,)``;  C_v, kappa: scalars or ``(*b,)`` tensors;  Wd: ``W_hat[..., :N] * d`` if the caller has it.

    Returns
    -------
    ``(*b, m+1, N)``
    """
    row = (W_hat[..., :-1] * d if Wd is None else Wd) * col(C_v * e)
    if x_e.dim() == 1 and row.dim() == 1:
        drive = torch.outer(x_e, row)
    else:
        drive = x_e.unsqueeze(-1) * row.unsqueeze(-2)
    return torch.addcmul(drive, V_hat, col(C_v * kappa, 2), value=-1.0)


def gain_norms(
    x_e: Tensor, W_hat: Tensor, d: Tensor, s: Tensor, Wd: Tensor | None = None, ds: Tensor | None = None
) -> Tensor:
    r"""The two squared norms in the gain ``K_k`` (eqs. x2d, xk1d).

    .. math:: \|x_e \hat W^T \hat\sigma'\|_F^2 + \|\hat\sigma' \hat V^T x_e\|_2^2
              = \|x_e\|^2 \,\|\hat W_{1:N} \odot d\|^2 + \|d \odot s\|^2

    (the first is the Frobenius norm of a rank-one matrix).

    ``Wd = W_hat[..., :N] * d`` and ``ds = d * s`` may be passed in if the caller has them.

    Returns
    -------
    ``(*b,)``
    """
    Wd = W_hat[..., :-1] * d if Wd is None else Wd
    ds = d * s if ds is None else ds
    vd = torch.linalg.vecdot
    return vd(x_e, x_e) * vd(Wd, Wd) + vd(ds, ds)
