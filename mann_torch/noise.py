r"""Measurement noise on what the controller sees: ``x + n(t)``, a smooth function of time.

An adaptive ODE solver needs a right-hand side that is a deterministic, smooth function of
``(t, state)``: white noise sampled inside it would make every step depend on the solver's own
stage times and defeat its error control (``docs/paper.md``). :class:`BandLimitedNoise` is therefore a
sum of sinusoids with frequencies in ``(0, bandwidth]`` and random phases, drawn once from a seed:

.. math:: n_i(t) = \sigma_i \sqrt{2/J} \sum_{j=1}^{J} \cos(2\pi f_j t + \phi_{ij}),
          \qquad f_j \sim U(0, F], \quad \phi_{ij} \sim U[0, 2\pi)

Each term with a random phase has variance 1/2, so ``n_i`` has standard deviation ``sigma_i``
(over the phases, and over time on a window much longer than ``1/F``); its spectrum is ``J``
lines in ``(0, F]``, flat on average (``spectrum="flat"``). With ``spectrum="log"`` the frequencies
are log-uniform over three decades, :math:`\log f_j \sim U(\log(F/1000), \log F]`: the same
variance in every decade, a broadband (1/f) spectrum whose slow components act on the adaptation
like a slowly drifting bias; by the central limit theorem its values are close to
Gaussian for the default ``J = 64``. The frequencies are shared by every component and plant;
the phases are independent per plant of a batch and per component, so a batched solve gets one
independent draw per plant.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ._util import DEFAULT_DTYPE, as_tensor, check_float_dtype, check_int, check_seed, physical_memory
from .errors import ConfigError

__all__ = ["BandLimitedNoise", "SPECTRA"]

#: The spectra of :class:`BandLimitedNoise`.
SPECTRA = ("flat", "log")
#: The span of the log spectrum's frequencies: ``(F / LOG_DECADES, F]``.
LOG_DECADES = 1000.0


class BandLimitedNoise(nn.Module):
    r"""Band-limited measurement noise ``n(t)`` of an n-th order plant's state (module docstring).

    Parameters
    ----------
    std:
        Standard deviation per state component ``(n,)`` (a number: the same for all); 0 turns a
        component's noise off (exactly: ``x + 0``).
    bandwidth:
        ``F`` in Hz: the highest frequency.
    seed:
        Seed of the frequencies and phases.
    n_terms:
        ``J``, the sinusoids per component.
    spectrum:
        ``"flat"`` (frequencies uniform in ``(0, F]``) or ``"log"`` (log-uniform in ``(F/1000, F]``).
    n:
        Plant order (the length of ``std`` if it is a sequence).
    batch_shape:
        Leading batch shape ``(*batch,)``: one independent draw of the phases per element.

    Shapes
    ------
    ``forward(t)``: ``t`` 0-dim -> ``(*batch, n)``; ``t`` ``(T, 1, .., 1)`` (one 1 per batch dim)
    -> ``(T, *batch, n)``.
    """

    def __init__(
        self,
        std,
        bandwidth: float,
        *,
        seed: int = 0,
        n_terms: int = 64,
        spectrum: str = "flat",
        n: int | None = None,
        batch_shape: tuple[int, ...] = (),
        dtype: torch.dtype = DEFAULT_DTYPE,
        device=None,
    ):
        super().__init__()
        kw = dict(dtype=check_float_dtype(dtype), device=device)
        std = as_tensor(std, "std", nonnegative=True, **kw)
        if std.dim() > 1:
            raise ConfigError(
                f"std: expected a number or a sequence of n values, got shape {tuple(std.shape)}", key="std"
            )
        if n is None:
            if std.dim() == 0:
                raise ConfigError("n: give the plant order n when std is one number", key="n")
            n = std.shape[0]
        n = check_int(n, "n", minimum=1)
        if std.dim() == 1 and std.shape[0] != n:
            raise ConfigError(
                f"std: expected {n} values (one per state component), got {std.shape[0]}", key="std"
            )
        bandwidth = as_tensor(bandwidth, "bandwidth", positive=True, **kw)
        if bandwidth.dim():
            raise ConfigError(
                f"bandwidth: expected one number (Hz), got shape {tuple(bandwidth.shape)}", key="bandwidth"
            )
        self.n, self.n_terms = n, check_int(n_terms, "n_terms", minimum=1)
        try:
            plants = math.prod(int(b) for b in batch_shape)
        except (TypeError, ValueError):
            raise ConfigError(
                f"batch_shape: expected a tuple of integers, got {batch_shape!r}", key="batch_shape"
            ) from None
        need, limit = 2 * 8 * max(plants, 1) * n * self.n_terms, physical_memory()  # the phases, twice
        if limit is not None and need > limit:
            raise ConfigError(
                f"{'n_terms' if 16 * n * self.n_terms > limit else 'batch_shape'}: {self.n_terms:,} terms "
                f"for {n} components and batch {tuple(batch_shape)} need about {need / 1e9:.3g} GB, more "
                f"than the {limit / 1e9:.3g} GB of this machine's memory",
                key="n_terms" if 16 * n * self.n_terms > limit else "batch_shape",
            )
        gen = torch.Generator(device="cpu").manual_seed(check_seed(seed))
        if spectrum not in SPECTRA:
            raise ConfigError(f"spectrum: expected one of {SPECTRA}, got {spectrum!r}", key="spectrum")
        self.spectrum = spectrum
        # 1 - U[0, 1) is in (0, 1]: f_j ~ U(0, F], or log f_j ~ U(log(F / 1000), log F]
        unit = 1.0 - torch.rand(self.n_terms, generator=gen, dtype=torch.float64)
        freq = (unit if spectrum == "flat" else LOG_DECADES ** (unit - 1.0)) * float(bandwidth)
        phase = (
            2
            * math.pi
            * torch.rand((*tuple(batch_shape), n, self.n_terms), generator=gen, dtype=torch.float64)
        )
        # every buffer carries the batch dims in front (omega and std broadcast over them), so that
        # stacking the buffers of many unbatched noises (runner.batching) gives a batched noise
        self.register_buffer("std", std.expand(n).clone())  # (n,) or (*batch, n)
        self.register_buffer("omega", (2 * math.pi * freq).to(**kw).unsqueeze(0))  # (1, J) or (*batch, 1, J)
        self.register_buffer("phase", phase.to(**kw))  # (*batch, n, J)
        self.bandwidth = float(bandwidth)

    def forward(self, t: Tensor) -> Tensor:
        """``n(t)``: ``(*batch, n)`` for a 0-dim ``t``, ``(T, *batch, n)`` for ``t`` ``(T, 1, .., 1)``."""
        t = torch.as_tensor(t, dtype=self.omega.dtype, device=self.omega.device)
        arg = torch.addcmul(self.phase, t.unsqueeze(-1).unsqueeze(-1), self.omega)  # (.., n, J)
        return torch.cos(arg).sum(-1) * (self.std * math.sqrt(2.0 / self.n_terms))

    def batch_shape(self) -> torch.Size:
        return self.phase.shape[:-2]

    def extra_repr(self) -> str:
        return (
            f"n={self.n}, bandwidth={self.bandwidth:g} Hz, spectrum={self.spectrum!r}, "
            f"n_terms={self.n_terms}, std={self.std.tolist()}"
        )
