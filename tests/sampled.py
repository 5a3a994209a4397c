"""A sampled-data harness for the online controller and the environment tests: the paper plant
written here in NumPy (independent of ``mann_torch.plants``) and integrated by SciPy between samples."""

import itertools

import numpy as np
import torch
from scipy.integrate import solve_ivp

PLANT_RTOL, PLANT_ATOL = 1e-12, 1e-14


def paper_plant_rhs(t, x, u, s, b):
    """The paper's plant (Sec. 5), batch flattened to ``(2 B,)``: ``x_i' = s_i f_i + b_i + g_i drive_i``."""
    x = x.reshape(-1, 2)
    f = s * 0.1 * (-0.5 * x + x * x) + b
    g = 1.0 + 0.1 * x * x
    drive = np.stack([x[:, 1], u], axis=-1)
    return (f + g * drive).ravel()


def plant_interval(x, u, t0, t1, schedule):
    """The NumPy plant from ``x`` ``(B, 2)`` over ``[t0, t1]`` with ``u`` ``(B,)`` held, each piece
    between the schedule's changes solved separately (DOP853, tight tolerances)."""
    x = np.asarray(x, dtype=float).reshape(-1, 2)
    cuts = [t0, *schedule.change_times(t0, t1), t1]
    for a, b in itertools.pairwise(cuts):
        scale, offset = schedule.affine_at(a, 2)
        sol = solve_ivp(
            paper_plant_rhs,
            (a, b),
            x.ravel(),
            args=(np.asarray(u, dtype=float).reshape(-1), scale.numpy(), offset.numpy()),
            method="DOP853",
            rtol=PLANT_RTOL,
            atol=PLANT_ATOL,
        )
        x = sol.y[:, -1].reshape(-1, 2)
    return x


def sampled_loop(online, schedule, x0, t_end, dt):
    """Drive ``online`` at period ``dt`` with the NumPy plant; ``t`` ``(K+1,)``, ``x`` ``(K+1, B, 2)``."""
    x = np.array(x0, dtype=float).reshape(-1, 2)
    K = round(t_end / dt)
    xs = [x]
    for k in range(K):
        u = online.step(torch.from_numpy(x), k * dt, dt).numpy()
        x = plant_interval(x, u, k * dt, (k + 1) * dt, schedule)
        xs.append(x)
    return np.arange(K + 1) * dt, np.stack(xs)
