"""Independent NumPy/SciPy implementation of the paper's 2nd-order closed loop.

This module re-implements, from the paper alone, the backstepping
memory-augmented neural-network (MANN) adaptive controller of Muthirayan &
Khargonekar on the 2nd-order plant of the paper's Section 5.  It serves two
purposes:

* a **test oracle** for the torch implementation (same equations, same state
  layout, same initial weights -> same trajectory), and
* the **benchmark baseline** (vectorised NumPy right-hand side integrated by
  :func:`scipy.integrate.solve_ivp`).

It imports only NumPy, SciPy and the standard library, and nothing from the
rest of ``mann_torch``.

Plant (paper Sec. 5), ``n = 2``::

    x1' = s_1 f_1(x_1) + b_1 + g_1(x_1) x_2
    x2' = s_2 f_2(x_2) + b_2 + g_2(x_2) u
    f_i(v) = 0.1 (-0.5 v + v**2),   g_i(v) = gbar_i(v) = 1 + 0.1 v**2

where ``(s, b)`` is the piecewise-constant affine map that models the abrupt
changes of the scenarios (:func:`scenario_changes`).

State vector (length :attr:`PaperClosedLoop.state_size`), in this order::

    [x_1, x_2,
     W_hat_1 (N+1), V_hat_1 ((m_1+1) x N, row-major),
     W_hat_2 (N+1), V_hat_2 ((m_2+1) x N, row-major),
     mu_1 (N x n_s, row-major), mu_2 (N x n_s, row-major)]   # mu only if memory='dynamic'

with ``m_1 = 3`` and ``m_2 = 5 + (N+1) + 4N`` (36 for N = 6).  Because
``[W_hat_1; V_hat_1]`` is stored contiguously, ``Zhat_1`` (the NN-2 input block)
is the slice ``y[2 : 2 + (N+1) + 4N]``.

Run ``mann-torch oracle [--scenario K]`` (``python -m mann_torch.oracle.scipy_loop``: scenario 1) for
an NN vs MANN comparison.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import expit

__all__ = [
    "WEIGHT_NAMES",
    "Change",
    "Scenario",
    "ControllerOutputs",
    "ScipyResult",
    "weight_shapes",
    "load_weights",
    "uniform_weights",
    "scenario_changes",
    "apply_change",
    "PaperClosedLoop",
    "simulate_scipy",
    "settling_times",
    "PLANT_PARAMS",
    "REFERENCES",
    "MEMORY_MODES",
    "covers",
]

#: Names of the initial-weight arrays, in the order :func:`uniform_weights` draws them
#: (``mu_*`` are not drawn: they default to zeros).
WEIGHT_NAMES = ("W_hat_1", "V_hat_1", "W_hat_2", "V_hat_2", "mu_1", "mu_2")
_OPTIONAL_WEIGHTS = ("mu_1", "mu_2")
_MEMORY_MODES = ("off", "dynamic")
_N_PLANT = 2  # order of the paper's plant

#: What this oracle implements, asked by :func:`covers`: the paper's plant with these parameters
#: (mann_torch's plant ``paper``: ``f_i(v) = a (-0.5 v + v**2)``, ``g_i(v) = 1 + b v**2``), the
#: references and the memory modes.
PLANT_PARAMS = {"n": _N_PLANT, "a": 0.1, "b": 0.1}
REFERENCES = ("constant",)
MEMORY_MODES = _MEMORY_MODES


def covers(plant: str | None, params: Mapping, *, reference: str, memory: str) -> str | None:
    """Why this oracle cannot solve a closed loop, or ``None`` when it can.

    Parameters
    ----------
    plant:
        The plant's name (``"paper"``), or ``None`` for a plant built otherwise (a factory).
    params:
        The plant's parameters; those not given take :data:`PLANT_PARAMS`' values.
    reference:
        The reference's kind (``"constant"``, ...).
    memory:
        The controller's memory mode.
    """
    if plant != "paper" or {**PLANT_PARAMS, **params} != PLANT_PARAMS:
        a, b = PLANT_PARAMS["a"], PLANT_PARAMS["b"]
        shown = f"a = b = {a:g}" if a == b else f"a = {a:g}, b = {b:g}"
        return f"the oracle implements the paper's {_N_PLANT}nd-order plant ({shown}) only"
    if reference not in REFERENCES:
        return f"the oracle implements a {' or '.join(REFERENCES)} reference only"
    if memory not in MEMORY_MODES:
        return f"the oracle has no {memory!r} memory"
    return None


# --------------------------------------------------------------------------- layout
def _check_positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _input_sizes(N: int) -> tuple[int, int]:
    """NN input sizes ``(m_1, m_2)`` for the 2nd-order plant.

    ``x_tilde_1 = [x_1, y_d, y_d']`` and
    ``x_tilde_2 = [x_1, x_2, y_d, y_d', y_d'', Zhat_1]`` with
    ``Zhat_1 = [W_hat_1 (N+1); vec(V_hat_1) ((m_1+1) N)]``.
    """
    m1 = 1 + 2
    m2 = 2 + 3 + (N + 1) + (m1 + 1) * N
    return m1, m2


def weight_shapes(N: int = 6, n_s: int = 1) -> dict[str, tuple[int, ...]]:
    """Expected shape of every initial-weight array.

    Parameters
    ----------
    N : int
        Hidden units per network (both backstepping steps).
    n_s : int
        Memory slots per working memory.

    Returns
    -------
    dict of str to tuple of int
        ``W_hat_k``: ``(N+1,)``; ``V_hat_k``: ``(m_k+1, N)``; ``mu_k``: ``(N, n_s)``.
    """
    N = _check_positive_int("N", N)
    n_s = _check_positive_int("n_s", n_s)
    m1, m2 = _input_sizes(N)
    return {
        "W_hat_1": (N + 1,),
        "V_hat_1": (m1 + 1, N),
        "W_hat_2": (N + 1,),
        "V_hat_2": (m2 + 1, N),
        "mu_1": (N, n_s),
        "mu_2": (N, n_s),
    }


def load_weights(path_or_dict, N: int = 6, n_s: int = 1) -> dict[str, np.ndarray]:
    """Load and validate initial weights.

    Parameters
    ----------
    path_or_dict : str, os.PathLike or mapping of str to array_like
        An ``.npz`` file or a mapping holding ``W_hat_1``, ``V_hat_1``, ``W_hat_2``,
        ``V_hat_2`` and optionally ``mu_1``, ``mu_2`` (see :func:`weight_shapes`).
    N, n_s : int
        Hidden units and memory slots the arrays must match.

    Returns
    -------
    dict of str to numpy.ndarray
        Fresh float64 copies of all six arrays; missing ``mu_k`` are zeros ``(N, n_s)``.

    Raises
    ------
    ValueError
        On an unknown or missing name, a wrong shape (the message names the array,
        the expected and the received shape) or a non-finite entry.
    """
    shapes = weight_shapes(N, n_s)
    if isinstance(path_or_dict, (str, PathLike)):
        with np.load(path_or_dict, allow_pickle=False) as npz:
            source = {name: npz[name] for name in npz.files}
    elif isinstance(path_or_dict, Mapping):
        source = dict(path_or_dict)
    else:
        raise TypeError(
            f"weights must be a path to an .npz file or a mapping, got {type(path_or_dict).__name__}"
        )
    unknown = sorted(set(source) - set(shapes))
    if unknown:
        raise ValueError(f"unknown weight array name(s) {unknown}; expected names {list(WEIGHT_NAMES)}")
    out: dict[str, np.ndarray] = {}
    for name in WEIGHT_NAMES:
        expected = shapes[name]
        if name not in source:
            if name in _OPTIONAL_WEIGHTS:
                out[name] = np.zeros(expected)
                continue
            raise ValueError(f"missing weight array {name!r} (expected shape {expected})")
        arr = np.array(source[name], dtype=np.float64)  # always a copy
        if arr.shape != expected:
            raise ValueError(
                f"weight array {name!r} has shape {arr.shape}, expected {expected} (N={N}, n_s={n_s})"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"weight array {name!r} contains non-finite values")
        out[name] = arr
    return out


def uniform_weights(seed=0, N: int = 6, n_s: int = 1) -> dict[str, np.ndarray]:
    """Draw uniform ``[0, 1)`` initial weights (memory ``mu_k`` = 0).

    Parameters
    ----------
    seed : int or numpy.random.Generator
        Seed for :func:`numpy.random.default_rng`, or a Generator to draw from.
    N, n_s : int
        Hidden units and memory slots.

    Returns
    -------
    dict of str to numpy.ndarray
        ``W_hat_1``, ``V_hat_1``, ``W_hat_2``, ``V_hat_2`` drawn in that order with
        ``rng.random(shape)``; ``mu_1 = mu_2 = 0``.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    shapes = weight_shapes(N, n_s)
    out = {name: rng.random(shapes[name]) for name in WEIGHT_NAMES[:4]}
    out["mu_1"] = np.zeros(shapes["mu_1"])
    out["mu_2"] = np.zeros(shapes["mu_2"])
    return out


# ------------------------------------------------------------------------ scenarios
class Change(NamedTuple):
    """One abrupt change of the affine map ``f_eff_i = s_i f_i + b_i``.

    ``kind`` is ``"mul"`` (``(s_i, b_i) -> (a s_i, a b_i)``) or ``"add"``
    (``b_i -> b_i + c``); ``components`` are 0-based indices ``i`` of the affected f_i.
    """

    t: float
    kind: str
    value: float
    components: tuple[int, ...]


class Scenario(NamedTuple):
    """Change schedule and the affine map in force from ``t = 0``."""

    changes: list[Change]
    s0: np.ndarray  # (2,)
    b0: np.ndarray  # (2,)


def scenario_changes(k: int) -> Scenario:
    """The abrupt-change schedule of paper scenario ``k``.

    Parameters
    ----------
    k : int
        0 (no change), 1 (multiplicative, all f_i: x20 at t=5, x2 at t=10, x1/40 at
        t=20), 2 (additive, all f_i: +0.001 from t=0, +0.049 at 5, +0.05 at 10,
        -0.099 at 20, i.e. offsets 0.001, 0.05, 0.1, 0.001) or 3 (multiplicative,
        f_1 only: x200 at 5, x2 at 10, x1/400 at 20).  Changes are cumulative.

    Returns
    -------
    Scenario
        ``(changes, s0, b0)``: the list of :class:`Change` ``(t, kind, value,
        components)`` sorted by time, and the initial ``s`` and ``b`` (each ``(2,)``).
    """
    both, first = (0, 1), (0,)
    s0, b0 = np.ones(_N_PLANT), np.zeros(_N_PLANT)
    if k == 0:
        changes: list[Change] = []
    elif k == 1:
        changes = [
            Change(5.0, "mul", 20.0, both),
            Change(10.0, "mul", 2.0, both),
            Change(20.0, "mul", 1.0 / 40.0, both),
        ]
    elif k == 2:
        b0 = np.full(_N_PLANT, 0.001)
        changes = [
            Change(5.0, "add", 0.049, both),
            Change(10.0, "add", 0.05, both),
            Change(20.0, "add", -0.099, both),
        ]
    elif k == 3:
        changes = [
            Change(5.0, "mul", 200.0, first),
            Change(10.0, "mul", 2.0, first),
            Change(20.0, "mul", 1.0 / 400.0, first),
        ]
    else:
        raise ValueError(f"scenario must be 0, 1, 2 or 3, got {k!r}")
    return Scenario(changes, s0, b0)


def apply_change(s, b, change: Change) -> tuple[np.ndarray, np.ndarray]:
    """Apply one cumulative :class:`Change` to ``(s, b)``; returns new arrays.

    Parameters
    ----------
    s, b : array_like, shape (2,)
        Current multiplicative and additive parts of ``f_eff = s f + b``.
    change : Change
        ``"mul"`` by ``a``: ``(s, b) -> (a s, a b)``; ``"add"`` by ``c``: ``b -> b + c``,
        on ``change.components`` only.
    """
    s = np.array(s, dtype=np.float64)
    b = np.array(b, dtype=np.float64)
    idx = list(change.components)
    if not idx or any(not 0 <= i < s.size for i in idx):
        raise ValueError(f"change components must be indices in [0, {s.size}), got {change.components!r}")
    if change.kind == "mul":
        s[idx] *= change.value
        b[idx] *= change.value
    elif change.kind == "add":
        b[idx] += change.value
    else:
        raise ValueError(f"change kind must be 'mul' or 'add', got {change.kind!r}")
    return s, b


# ----------------------------------------------------------------------- controller
def _softmax(v: np.ndarray) -> np.ndarray:
    """Softmax over the last axis (max-shifted)."""
    w = np.exp(v - v.max(axis=-1, keepdims=True))
    return w / w.sum(axis=-1, keepdims=True)


def _theta_integral(e, x_d):
    """``I = int_0^1 theta gbar(theta e + x_d) dtheta`` for ``gbar(v) = 1 + 0.1 v^2`` (closed form)."""
    return 0.5 + 0.1 * (0.25 * e * e + (2.0 / 3.0) * e * x_d + 0.5 * x_d * x_d)


class ControllerOutputs(NamedTuple):
    """Controller signals on a batch of ``T`` states (see :meth:`PaperClosedLoop.outputs`)."""

    e: np.ndarray  # (T, 2)  e_1 = x_1 - y_d, e_2 = x_2 - x_{2,d}
    u: np.ndarray  # (T,)
    K: np.ndarray  # (T, 2)  gains K_1, K_2
    h_hat: np.ndarray  # (T, 2)
    q_1: np.ndarray  # (T, N)  hidden layer of NN_1
    M_r_1: np.ndarray  # (T, N)  memory read of memory 1 (zeros when memory='off')


class PaperClosedLoop:
    """The paper's 2nd-order plant with the backstepping (MA)NN controller.

    Parameters
    ----------
    weights : str, os.PathLike or mapping
        Initial weights, see :func:`load_weights` (``mu_k`` ignored when memory is off).
    memory : {"dynamic", "off"}
        ``"dynamic"``: MANN (memory read eq:memoryread, write eq:memorywrite);
        ``"off"``: plain NN (``M_r = 0``, no ``mu`` in the state).
    N, n_s : int
        Hidden units (both steps) and memory slots.
    K, C_w, C_v, kappa, k_z, c_w : float
        Design constants (paper Sec. 5 defaults: 20, 10, 10, 0, 0, 0.75).
    y_d : float
        Constant reference (all its derivatives are zero).
    x0 : sequence of 2 floats
        Initial plant state.
    noise : callable, optional
        Measurement noise: ``noise(t)`` returns ``(2,)`` for a float ``t`` and ``(T, 2)`` for an
        array ``(T,)``; the controller sees ``x + noise(t)``, the plant evolves with ``x``.

    Attributes
    ----------
    state_size : int
        Length ``D`` of the state vector (274 for MANN, 262 for NN at N = 6, n_s = 1).
    m : tuple of int
        NN input sizes ``(m_1, m_2)``.
    slices : dict of str to slice
        Where ``x``, ``W_hat_k``, ``V_hat_k`` (and ``mu_k``) lie in the state vector.

    Notes
    -----
    Per step ``k`` with ``x_e = [x_tilde_k; 1]``: ``s = V_hat^T x_e``, ``q = sigmoid(s)``,
    ``d = q (1 - q)``; ``z = softmax(mu^T q)``, ``M_r = mu z`` (eq:memoryread);
    ``h_hat = W_hat[:N].(q + M_r) + W_hat[N]`` (eq:nnoutput);
    ``K_k = K(1 + I_k) + K(|x_e|^2 |W_hat[:N] d|^2 + |d s|^2) + k_z |W_hat| |mu|``;
    ``x_{2,d} = (-K_1 e_1 - h_hat_1)/gbar_1`` (eq:x2d, eq:xk1d) and
    ``u = (-K_2 e_2 - gbar_1 e_1 - h_hat_2)/gbar_2`` (eq:u).
    """

    def __init__(
        self,
        weights,
        *,
        memory: str = "dynamic",
        N: int = 6,
        n_s: int = 1,
        K: float = 20.0,
        C_w: float = 10.0,
        C_v: float = 10.0,
        kappa: float = 0.0,
        k_z: float = 0.0,
        c_w: float = 0.75,
        y_d: float = 0.1,
        x0: Sequence[float] = (0.0, 0.0),
        noise=None,
    ):
        if noise is not None and not callable(noise):
            raise ValueError(f"noise must be a callable noise(t) or None, got {type(noise).__name__}")
        self.noise = noise
        if memory not in _MEMORY_MODES:
            raise ValueError(f"memory must be one of {_MEMORY_MODES}, got {memory!r}")
        self.memory = memory
        self.N = N = _check_positive_int("N", N)
        self.n_s = n_s = _check_positive_int("n_s", n_s)
        consts = {"K": K, "C_w": C_w, "C_v": C_v, "kappa": kappa, "k_z": k_z, "c_w": c_w, "y_d": y_d}
        for name, value in consts.items():
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite real number, got {value!r}")
        for name in ("K", "C_w", "C_v", "kappa", "k_z"):
            if consts[name] < 0:
                raise ValueError(f"{name} must be >= 0, got {consts[name]!r}")
        self.K, self.C_w, self.C_v = float(K), float(C_w), float(C_v)
        self.kappa, self.k_z, self.c_w, self.y_d = float(kappa), float(k_z), float(c_w), float(y_d)
        x0 = np.array(x0, dtype=np.float64)
        if x0.shape != (_N_PLANT,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be 2 finite numbers, got {x0!r}")
        self.x0 = x0
        self.weights = load_weights(weights, N, n_s)

        self.m = _input_sizes(N)
        m1, m2 = self.m
        # state layout: name -> slice (and shape for reshaping)
        self._shapes = {"x": (_N_PLANT,), **weight_shapes(N, n_s)}
        order = ["x", "W_hat_1", "V_hat_1", "W_hat_2", "V_hat_2"]
        if memory == "dynamic":
            order += ["mu_1", "mu_2"]
        self._order = tuple(order)
        self.slices: dict[str, slice] = {}
        start = 0
        for name in order:
            size = math.prod(self._shapes[name])
            self.slices[name] = slice(start, start + size)
            start += size
        self.state_size = start
        sl = self.slices
        self._sW = (sl["W_hat_1"], sl["W_hat_2"])
        self._sV = (sl["V_hat_1"], sl["V_hat_2"])
        self._Vshape = ((m1 + 1, N), (m2 + 1, N))
        self._sZ1 = slice(sl["W_hat_1"].start, sl["V_hat_1"].stop)  # Zhat_1 = [W_hat_1; vec V_hat_1]
        self._smu = (sl["mu_1"], sl["mu_2"]) if memory == "dynamic" else None
        # reference block [y_d, y_d', ..., y_d^(k)] of x_tilde_k (constant y_d)
        self._ref = (np.array([self.y_d, 0.0]), np.array([self.y_d, 0.0, 0.0]))
        self._one = np.ones(1)

    # ------------------------------------------------------------------ layout helpers
    def initial_state(self) -> np.ndarray:
        """Initial state ``y0`` (``(state_size,)``) from ``x0`` and the initial weights."""
        y0 = np.empty(self.state_size)
        for name in self._order:
            y0[self.slices[name]] = (self.x0 if name == "x" else self.weights[name]).ravel()
        return y0

    def unpack(self, y: np.ndarray) -> dict[str, np.ndarray]:
        """Named views of a state ``(..., state_size)``: ``x`` ``(..., 2)``, ``W_hat_k``
        ``(..., N+1)``, ``V_hat_k`` ``(..., m_k+1, N)``, ``mu_k`` ``(..., N, n_s)``."""
        y = np.asarray(y)
        if y.shape[-1:] != (self.state_size,):
            raise ValueError(f"state must have last dimension {self.state_size}, got shape {y.shape}")
        lead = y.shape[:-1]
        return {name: y[..., self.slices[name]].reshape(lead + self._shapes[name]) for name in self._order}

    # ------------------------------------------------------------------ one NN step
    def _layer(self, x_e, W, V, mu):
        """One (MA)NN for a single state (eq:memoryread, eq:nnoutput).

        Returns ``q`` (N,), ``W[:N] * d`` (N,), ``d * s`` (N,), ``z`` (n_s,) or None,
        ``h_hat`` and ``gain_nn = K(|x_e W^T sigma'|_F^2 + |sigma' V^T x_e|^2) + k_z |W|_F |mu|_F``.
        """
        N = self.N
        s = x_e @ V  # (N,)
        q = expit(s)
        d = q * (1.0 - q)  # diag of sigma_hat_prime
        Wn = W[:N]
        Wd = Wn * d
        ds = d * s
        gain_nn = self.K * ((x_e @ x_e) * (Wd @ Wd) + ds @ ds)
        if mu is None:
            z = None
            h = Wn @ q + W[N]
        else:
            if mu.shape[1] == 1:
                z = self._one  # softmax of a single logit is exactly 1
            else:
                logits = q @ mu  # mu^T q, (n_s,)
                z = np.exp(logits - logits.max())
                z /= z.sum()
            M_r = mu @ z
            h = Wn @ (q + M_r) + W[N]
            if self.k_z:
                gain_nn += self.k_z * math.sqrt((W @ W) * np.vdot(mu, mu))
        return q, Wd, ds, z, h, gain_nn

    def _updates(self, out, k, x_e, e, W, V, mu, q, Wd, ds, z):
        """Write W_hat_dot, V_hat_dot (eq:nnupdate) and mu_dot (eq:memorywrite) into ``out``."""
        N, C_w, C_v, kappa = self.N, self.C_w, self.C_v, self.kappa
        Wdot = out[self._sW[k]]
        # W_dot = C_w((sigma_hat - sigma_hat' V^T x_e) e - kappa W): [(q - d s) e ; e]
        np.multiply(q - ds, C_w * e, out=Wdot[:N])
        Wdot[N] = C_w * e
        # V_dot = C_v(x_e e W^T sigma_hat' - kappa V) = C_v(outer(x_e, W[:N] d) e - kappa V)
        Vdot = out[self._sV[k]].reshape(self._Vshape[k])
        np.outer(x_e, (C_v * e) * Wd, out=Vdot)
        if kappa:
            Wdot -= (C_w * kappa) * W
            Vdot -= (C_v * kappa) * V
        if mu is not None:
            # mu_dot[:, j] = z_j(-mu[:, j] + c_w q + W[:N] e)
            mudot = out[self._smu[k]].reshape(N, self.n_s)
            np.subtract((self.c_w * q + W[:N] * e)[:, None], mu, out=mudot)
            mudot *= z

    # ------------------------------------------------------------------ ODE right-hand side
    def rhs(self, t: float, y: np.ndarray, s, b) -> np.ndarray:
        """Closed-loop vector field ``dy/dt``.

        Parameters
        ----------
        t : float
            Time (unused: constant reference; kept for ``solve_ivp``).
        y : numpy.ndarray, shape (state_size,)
            State in the module's layout.
        s, b : array_like, shape (2,)
            Affine map of the plant drift, ``f_eff_i = s_i f_i + b_i``.

        Returns
        -------
        numpy.ndarray, shape (state_size,)
            A new array; ``y``, ``s`` and ``b`` are not modified.
        """
        y = np.asarray(y, dtype=np.float64)
        if y.shape != (self.state_size,):
            raise ValueError(f"y must have shape ({self.state_size},), got {y.shape}")
        N, K, y_d = self.N, self.K, self.y_d
        x1_true, x2_true = float(y[0]), float(y[1])
        x1, x2 = x1_true, x2_true  # what the controller sees
        if self.noise is not None:
            n_t = np.asarray(self.noise(float(t)), dtype=np.float64)
            x1, x2 = x1_true + float(n_t[0]), x2_true + float(n_t[1])
        W1, W2 = y[self._sW[0]], y[self._sW[1]]
        V1 = y[self._sV[0]].reshape(self._Vshape[0])
        V2 = y[self._sV[1]].reshape(self._Vshape[1])
        if self._smu is None:
            mu1 = mu2 = None
        else:
            mu1 = y[self._smu[0]].reshape(N, self.n_s)
            mu2 = y[self._smu[1]].reshape(N, self.n_s)

        # step 1 (eq:x2d): x_tilde_1 = [x_1, y_d, y_d']
        xe1 = np.array([x1, y_d, 0.0, 1.0])
        q1, Wd1, ds1, z1, h1, gnn1 = self._layer(xe1, W1, V1, mu1)
        e1 = x1 - y_d
        K1 = K * (1.0 + _theta_integral(e1, y_d)) + gnn1
        gb1 = 1.0 + 0.1 * x1 * x1
        x2d = (-K1 * e1 - h1) / gb1

        # step 2 (eq:u): x_tilde_2 = [x_1, x_2, y_d, y_d', y_d'', Zhat_1]
        xe2 = np.empty(self._Vshape[1][0])
        xe2[0], xe2[1] = x1, x2
        xe2[2:5] = self._ref[1]
        xe2[5:-1] = y[self._sZ1]
        xe2[-1] = 1.0
        q2, Wd2, ds2, z2, h2, gnn2 = self._layer(xe2, W2, V2, mu2)
        e2 = x2 - x2d
        K2 = K * (1.0 + _theta_integral(e2, x2d)) + gnn2
        gb2 = 1.0 + 0.1 * x2 * x2
        u = (-K2 * e2 - gb1 * e1 - h2) / gb2

        out = np.empty(self.state_size)
        # the plant, with g_i = gbar_i, on its true state
        x1, x2 = x1_true, x2_true
        g1, g2 = 1.0 + 0.1 * x1 * x1, 1.0 + 0.1 * x2 * x2
        out[0] = s[0] * 0.1 * (-0.5 * x1 + x1 * x1) + b[0] + g1 * x2
        out[1] = s[1] * 0.1 * (-0.5 * x2 + x2 * x2) + b[1] + g2 * u
        self._updates(out, 0, xe1, e1, W1, V1, mu1, q1, Wd1, ds1, z1)
        self._updates(out, 1, xe2, e2, W2, V2, mu2, q2, Wd2, ds2, z2)
        return out

    # ------------------------------------------------------------------ batched outputs
    def _layer_batch(self, x_e, W, V, mu):
        """Batched :meth:`_layer` on ``(T, ...)`` arrays: returns q, M_r, h_hat, gain_nn."""
        N = self.N
        s = np.einsum("ti,tij->tj", x_e, V)
        q = expit(s)
        d = q * (1.0 - q)
        Wn = W[:, :N]
        gain_nn = self.K * (
            np.sum(x_e**2, axis=1) * np.sum((Wn * d) ** 2, axis=1) + np.sum((d * s) ** 2, axis=1)
        )
        if mu is None:
            M_r = np.zeros_like(q)
        else:
            z = _softmax(np.einsum("tij,ti->tj", mu, q))
            M_r = np.einsum("tij,tj->ti", mu, z)
            gain_nn = gain_nn + self.k_z * np.linalg.norm(W, axis=1) * np.sqrt(np.sum(mu**2, axis=(1, 2)))
        h = np.sum(Wn * (q + M_r), axis=1) + W[:, N]
        return q, M_r, h, gain_nn

    def outputs(self, t, Y, s=None, b=None) -> ControllerOutputs:
        """Controller signals on a batch of states.

        Parameters
        ----------
        t : float or array_like, shape (T,)
            Times of the states (unused: constant reference).
        Y : array_like, shape (T, state_size)
            States in the module's layout.
        s, b : array_like, shape (2,), optional
            Plant affine map; unused, since the controller never sees f (kept for
            symmetry with :meth:`rhs`).

        Returns
        -------
        ControllerOutputs
            ``e`` (T, 2) (of the plant's state: ``x - x_d``), ``u`` (T,), ``K`` (T, 2), ``h_hat``
            (T, 2), ``q_1`` (T, N), ``M_r_1`` (T, N), per eq:x2d, eq:u, eq:nnoutput, eq:memoryread
            (``x_{2,d} = x_2 - e_2``).
        """
        Y = np.asarray(Y, dtype=np.float64)
        if Y.ndim != 2 or Y.shape[1] != self.state_size:
            raise ValueError(f"Y must have shape (T, {self.state_size}), got {Y.shape}")
        t = np.asarray(t, dtype=np.float64)
        if t.ndim == 1 and t.shape[0] != Y.shape[0]:
            raise ValueError(f"t has {t.shape[0]} entries but Y has {Y.shape[0]} rows")
        T, K, y_d = Y.shape[0], self.K, self.y_d
        p = self.unpack(Y)
        n_t = np.zeros((T, 2))
        if self.noise is not None:
            n_t = np.asarray(self.noise(np.broadcast_to(t, (T,))), dtype=np.float64).reshape(T, 2)
        x1, x2 = p["x"][:, 0] + n_t[:, 0], p["x"][:, 1] + n_t[:, 1]  # what the controller sees
        mu1, mu2 = (p["mu_1"], p["mu_2"]) if self._smu is not None else (None, None)

        xe1 = np.empty((T, self.m[0] + 1))
        xe1[:, 0] = x1
        xe1[:, 1:3] = self._ref[0]
        xe1[:, 3] = 1.0
        q1, Mr1, h1, gnn1 = self._layer_batch(xe1, p["W_hat_1"], p["V_hat_1"], mu1)
        e1 = x1 - y_d
        K1 = K * (1.0 + _theta_integral(e1, y_d)) + gnn1
        gb1 = 1.0 + 0.1 * x1**2
        x2d = (-K1 * e1 - h1) / gb1

        xe2 = np.empty((T, self.m[1] + 1))
        xe2[:, 0], xe2[:, 1] = x1, x2
        xe2[:, 2:5] = self._ref[1]
        xe2[:, 5:-1] = Y[:, self._sZ1]
        xe2[:, -1] = 1.0
        _, _, h2, gnn2 = self._layer_batch(xe2, p["W_hat_2"], p["V_hat_2"], mu2)
        e2 = x2 - x2d
        K2 = K * (1.0 + _theta_integral(e2, x2d)) + gnn2
        gb2 = 1.0 + 0.1 * x2**2
        u = (-K2 * e2 - gb1 * e1 - h2) / gb2
        return ControllerOutputs(
            e=np.stack([e1, e2], axis=1) - n_t,  # the plant's own errors x - x_d
            u=u,
            K=np.stack([K1, K2], axis=1),
            h_hat=np.stack([h1, h2], axis=1),
            q_1=q1,
            M_r_1=Mr1,
        )


# ----------------------------------------------------------------------- simulation
@dataclass
class ScipyResult:
    """Result of :func:`simulate_scipy`.

    Attributes
    ----------
    t : (T,) sample times; y : (T, D) states; x : (T, 2) plant state;
    e : (T, 2); u : (T,); K : (T, 2); h_hat : (T, 2); q_1 : (T, N); M_r_1 : (T, N);
    nfev : total right-hand-side evaluations over all intervals;
    solve_s : wall time of the ``solve_ivp`` calls only (``time.perf_counter``);
    outputs_s : wall time of evaluating the signals (``e`` .. ``M_r_1``) from the states at the sample times;
    change_times : change times inside ``(0, t_end)``.
    """

    t: np.ndarray
    y: np.ndarray
    x: np.ndarray
    e: np.ndarray
    u: np.ndarray
    K: np.ndarray
    h_hat: np.ndarray
    q_1: np.ndarray
    M_r_1: np.ndarray
    nfev: int
    solve_s: float
    outputs_s: float
    change_times: list[float]


def simulate_scipy(
    closed_loop: PaperClosedLoop,
    scenario=1,
    t_end: float = 30.0,
    t_eval=None,
    method: str = "RK45",
    rtol: float = 1e-8,
    atol: float = 1e-10,
) -> ScipyResult:
    """Integrate the closed loop piecewise between the change times.

    Each interval between consecutive change times is integrated by its own
    :func:`scipy.integrate.solve_ivp` call (no step crosses a change); the final
    state of one interval is the initial state of the next.

    Parameters
    ----------
    closed_loop : PaperClosedLoop
    scenario : int or Scenario
        Scenario number for :func:`scenario_changes` or an explicit ``(changes, s0, b0)``.
        Changes at ``t >= t_end`` are ignored; changes must have ``t > 0``.
    t_end : float
        Horizon (from ``t = 0``).
    t_eval : array_like, optional
        Increasing sample times in ``[0, t_end]``; default ``np.linspace(0, t_end,
        round(100 t_end) + 1)`` (dt = 0.01 for ``t_end = 30``, which contains the
        paper's change times).  A sample at a change time is the (continuous) state there.
    method, rtol, atol
        Passed to ``solve_ivp``.

    Returns
    -------
    ScipyResult

    Raises
    ------
    ValueError
        On bad arguments.
    RuntimeError
        If a ``solve_ivp`` call fails or the state becomes non-finite.
    """
    if not isinstance(closed_loop, PaperClosedLoop):
        raise TypeError(f"closed_loop must be a PaperClosedLoop, got {type(closed_loop).__name__}")
    t_end = float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a finite positive number, got {t_end!r}")
    if isinstance(scenario, (int, np.integer)) and not isinstance(scenario, bool):
        changes, s, b = scenario_changes(int(scenario))
    else:
        changes, s, b = scenario
    s = np.array(s, dtype=np.float64)
    b = np.array(b, dtype=np.float64)
    if s.shape != (_N_PLANT,) or b.shape != (_N_PLANT,):
        raise ValueError(f"s0 and b0 must have shape (2,), got {s.shape} and {b.shape}")
    changes = sorted((Change(*c) for c in changes), key=lambda c: c.t)
    if any(c.t <= 0 for c in changes):
        raise ValueError("change times must be > 0 (put the t = 0 state into s0, b0)")
    changes = [c for c in changes if c.t < t_end]
    if t_eval is None:
        t_eval = np.linspace(0.0, t_end, round(100 * t_end) + 1)
    t_eval = np.asarray(t_eval, dtype=np.float64)
    if t_eval.ndim != 1 or t_eval.size == 0:
        raise ValueError("t_eval must be a non-empty 1-D array")
    if t_eval[0] < 0 or t_eval[-1] > t_end or np.any(np.diff(t_eval) <= 0):
        raise ValueError(f"t_eval must be strictly increasing within [0, {t_end}]")

    # breakpoints: 0, distinct change times, t_end; (s, b) for every interval
    bounds = [0.0]
    maps = [(s, b)]
    for c in changes:
        s, b = apply_change(s, b, c)
        if c.t > bounds[-1]:
            bounds.append(c.t)
            maps.append((s, b))
        else:  # simultaneous changes: compose
            maps[-1] = (s, b)
    bounds.append(t_end)

    rhs = closed_loop.rhs
    y = closed_loop.initial_state()
    ts, ys = [], []
    nfev, solve_s = 0, 0.0
    n_int = len(maps)
    for i, (s_i, b_i) in enumerate(maps):
        ta, tb = bounds[i], bounds[i + 1]
        last = i == n_int - 1
        mask = (t_eval >= ta) & ((t_eval <= tb) if last else (t_eval < tb))
        te_rec = t_eval[mask]
        te = te_rec if (te_rec.size and te_rec[-1] == tb) else np.append(te_rec, tb)
        t0 = time.perf_counter()
        sol = solve_ivp(rhs, (ta, tb), y, method=method, t_eval=te, args=(s_i, b_i), rtol=rtol, atol=atol)
        solve_s += time.perf_counter() - t0
        nfev += int(sol.nfev)
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed on [{ta}, {tb}]: {sol.message}")
        if not np.all(np.isfinite(sol.y)):
            raise RuntimeError(f"state became non-finite on [{ta}, {tb}]")
        ts.append(te_rec)
        ys.append(sol.y[:, : te_rec.size].T)
        y = sol.y[:, -1].copy()

    t0 = time.perf_counter()
    t_all = np.concatenate(ts)
    Y = np.concatenate(ys, axis=0)
    o = closed_loop.outputs(t_all, Y)
    outputs_s = time.perf_counter() - t0
    return ScipyResult(
        t=t_all,
        y=Y,
        x=Y[:, :_N_PLANT].copy(),
        e=o.e,
        u=o.u,
        K=o.K,
        h_hat=o.h_hat,
        q_1=o.q_1,
        M_r_1=o.M_r_1,
        nfev=nfev,
        solve_s=solve_s,
        outputs_s=outputs_s,
        change_times=bounds[1:-1],
    )


# -------------------------------------------------------------------------- metrics
def settling_times(t, e1, change_times, band: float = 1e-4, t_end=None) -> list[float | None]:
    """Settling time of ``|e_1|`` into ``band`` after each change.

    For a change at ``t_c`` the window is ``[t_c, t_next)`` with ``t_next`` the next
    change time; the last window is ``[t_c, t_end]`` (its end sample included). The settling
    time is the last exit from the band inside the window, i.e. the last time ``|e_1| > band``,
    minus ``t_c``; the crossing between the last outside sample and the following (inside) sample is found by
    linear interpolation of ``e_1``.

    Parameters
    ----------
    t : array_like, shape (T,)
        Strictly increasing sample times.
    e1 : array_like, shape (T,)
        Tracking error ``e_1``.
    change_times : sequence of float
        Change times (sorted internally), each within ``[t[0], t_end]``.
    band : float
        Half-width of the band, default ``1e-4`` (= 0.1% of y_d = 0.1).
    t_end : float, optional
        End of the last window; default ``t[-1]``.

    Returns
    -------
    list of float or None
        Per change: the settling time, ``0.0`` if ``|e_1|`` never leaves the band in
        the window, ``None`` if it is still outside at the window's last sample.
    """
    t = np.asarray(t, dtype=np.float64)
    e1 = np.asarray(e1, dtype=np.float64)
    if t.ndim != 1 or e1.shape != t.shape:
        raise ValueError(f"t and e1 must be 1-D of equal length, got {t.shape} and {e1.shape}")
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("t must be strictly increasing with at least 2 samples")
    if not (band > 0 and math.isfinite(band)):
        raise ValueError(f"band must be a finite positive number, got {band!r}")
    t_end = float(t[-1]) if t_end is None else float(t_end)
    tc = sorted(float(c) for c in change_times)
    if tc and (tc[0] < t[0] or tc[-1] >= t_end):
        raise ValueError(f"change times must lie in [{t[0]}, {t_end}), got {tc}")
    ends = tc[1:] + [t_end]
    result: list[float | None] = []
    for i, (t_c, t_n) in enumerate(zip(tc, ends)):
        last = i == len(tc) - 1
        idx = np.flatnonzero((t >= t_c) & ((t <= t_n) if last else (t < t_n)))
        if idx.size == 0:
            raise ValueError(f"no samples in the window [{t_c}, {t_n}]")
        outside = np.abs(e1[idx]) > band
        if not outside.any():
            result.append(0.0)
            continue
        if outside[-1]:
            result.append(None)
            continue
        j = idx[np.flatnonzero(outside)[-1]]  # last outside sample; j + 1 is inside
        ej, ek = e1[j], e1[j + 1]
        target = math.copysign(band, ej)
        frac = (ej - target) / (ej - ek)
        result.append(float(t[j] + frac * (t[j + 1] - t[j]) - t_c))
    return result


# ----------------------------------------------------------------------------- main
def _fmt(v: float | None) -> str:
    return "not settled" if v is None else f"{v:.2f}"


def print_comparison(scenario: int = 1, *, seed: int = 0, rtol: float = 1e-8, atol: float = 1e-10) -> None:
    """Print NN vs MANN settling times, nfev and solve time for one scenario (``mann-torch oracle``)."""
    weights = uniform_weights(seed)
    print(
        f"scenario {scenario}, uniform[0,1) weights seed {seed}, RK45 rtol={rtol:g} atol={atol:g}, band 1e-4"
    )
    for label, memory in (("NN  ", "off"), ("MANN", "dynamic")):
        loop = PaperClosedLoop(weights, memory=memory)
        res = simulate_scipy(loop, scenario=scenario, rtol=rtol, atol=atol)
        st = settling_times(res.t, res.e[:, 0], res.change_times, t_end=res.t[-1])
        changes = ", ".join(f"t={tc:g}: {_fmt(v)}" for tc, v in zip(res.change_times, st))
        print(f"{label} settling [s]  {changes}   nfev={res.nfev}  solve={res.solve_s:.3f} s")


if __name__ == "__main__":  # scenario 1 with the defaults; the options are mann-torch oracle's (cli.py)
    if sys.argv[1:]:
        raise SystemExit("python -m mann_torch.oracle.scipy_loop takes no options; mann-torch oracle --help")
    print_comparison()
