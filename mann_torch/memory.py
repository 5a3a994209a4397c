r"""The working memory of one backstepping step: read (eq. memoryread) and write (eq. memorywrite).

Shapes: ``mu`` is ``(*b, N, n_s)`` -- its columns ``mu[..., :, j]`` are the memory
vectors ``mu_{i,j}`` in R^N (the paper writes ``n_s x N`` but uses N-vectors; see
``docs/paper.md``). ``q`` and ``a`` are ``(*b, N)``, ``z`` is ``(*b, n_s)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._util import col

__all__ = ["memory_read", "memory_write"]


def memory_read(mu: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    r"""Content-addressed read (eq. memoryread).

    .. math:: z = \operatorname{softmax}(\mu^T q), \qquad M_r = \mu z

    Parameters
    ----------
    mu: ``(*b, N, n_s)``;  q: ``(*b, N)`` -- the query, the hidden layer (eq. queryvec).

    Returns
    -------
    z: ``(*b, n_s)``;  M_r: ``(*b, N)``
    """
    if q.dim() == 1 and mu.dim() == 2 and not torch.compiler.is_compiling():  # solo eager: two matmuls
        z = torch.softmax(q @ mu, dim=-1)
        return z, mu @ z
    # batched: broadcast products beat batched matmuls of (1 x N)(N x n_s) matrices
    z = torch.softmax((mu * q.unsqueeze(-1)).sum(-2), dim=-1)
    M_r = (mu * z.unsqueeze(-2)).sum(-1)
    return z, M_r


def memory_write(mu: Tensor, z: Tensor, a: Tensor, W_hat: Tensor, e: Tensor, c_w: Tensor) -> Tensor:
    r"""Memory write derivative (eq. memorywrite), column by column.

    .. math:: \dot\mu_j = z_j\left(-\mu_j + c_w a + \hat W_{1:N}\, e\right)

    ``W_hat e`` has N+1 entries and ``mu_j`` N: the output-bias entry is dropped,
    consistent with the ``[M_r; 0]`` padding of the read (``docs/paper.md``).

    Parameters
    ----------
    mu: ``(*b, N, n_s)``;  z: ``(*b, n_s)``;  a: ``(*b, N)`` -- the write vector (eq. writevec);
    W_hat: ``(*b, N+1)``;  e: ``(*b,)``;  c_w: scalar or ``(*b,)`` tensor.

    Returns
    -------
    ``(*b, N, n_s)``
    """
    target = a * col(c_w) + W_hat[..., :-1] * col(e)
    return (target.unsqueeze(-1) - mu) * z.unsqueeze(-2)
