"""Tune the MANN design constants ``c_w`` and ``C_w`` by gradient descent through the closed-loop solve.

Offline tuning of two *design constants* on the paper's scenario 1 -- not learning the weights,
which evolve by the paper's Lyapunov laws inside every solve as always. The cost is

    J(C_w, c_w) = int_5^10 e_1(t)^2 dt      (the window after the first change, f x20 at t = 5 s)

of one solve over [0, 10] s, differentiated with ``mann_torch.tuning.tracking_cost`` (torchdiffeq,
backpropagation through the solver, or ``--adjoint``); ``torch.optim.Adam`` steps the logarithms
of both constants (so they stay positive). ``--cost log`` uses ``log(1 + (e_1 / 1e-4)^2)``
instead: a smooth stand-in for the time spent outside the settling band. Before and after, the
settling times of the full 30 s scenario (last exit from |e_1| <= 1e-4 after each change) are
printed, with the NN controller's for reference.

Run from the repository root (a few minutes on one CPU core)::

    python experiments/tune_design_constants.py [--iterations 6] [--lr 0.15] [--cost squared|log] [--adjoint]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import mann_torch as mt
from mann_torch.oracle.scipy_loop import settling_times
from mann_torch.tuning import set_design_constants, tracking_cost

BAND = 1e-4  # the paper's settling band, 0.1 % of y_d = 0.1
CHANGES = (5.0, 10.0, 20.0)


def scenario1(memory: str = "dynamic") -> mt.ClosedLoop:
    ctrl = mt.BacksteppingMANN(2, memory=memory, seed=0)  # the paper's constants, uniform weights
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), mt.paper_scenario(1))


def settling(loop: mt.ClosedLoop) -> list[float | None]:
    with torch.no_grad():
        tr = mt.simulate(loop, torch.zeros(2), (0.0, 30.0), record="minimal", solver="fast")
    return settling_times(tr.t.numpy(), tr.e[:, 0].numpy(), list(CHANGES), t_end=30.0)


def log_band_error(t, control):
    """``log(1 + (e_1 / band)^2)``: about ``2 log(|e_1| / band)`` outside the band, ~0 inside."""
    return torch.log1p((control.e[..., 0] / BAND) ** 2)


def _fmt(values):
    return " | ".join("not settled" if v is None else f"{v:.3f}" for v in values)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--lr", type=float, default=0.15, help="Adam's step on log C_w and log c_w")
    parser.add_argument("--cost", choices=("squared", "log"), default="squared")
    parser.add_argument("--adjoint", action="store_true", help="odeint_adjoint instead of backpropagation")
    parser.add_argument("--rtol", type=float, default=1e-7)
    args = parser.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)  # small problems

    loop = scenario1()
    before = settling(loop)
    nn_settling = settling(scenario1("off"))

    log_theta = torch.tensor([math.log(10.0), math.log(0.75)], requires_grad=True)  # C_w, c_w
    optimizer = torch.optim.Adam([log_theta], lr=args.lr)
    integrand = log_band_error if args.cost == "log" else None
    print(f"cost: {args.cost}, window [5, 10] s of a [0, 10] s solve, rtol {args.rtol:g}")
    print("| iteration | C_w | c_w | J | dJ/dlog C_w | dJ/dlog c_w | s |")
    print("|---|---|---|---|---|---|---|")
    for it in range(args.iterations + 1):
        start = time.perf_counter()
        C_w, c_w = log_theta.exp()
        set_design_constants(loop.controller, C_w=C_w, c_w=c_w)
        J = tracking_cost(
            loop,
            torch.zeros(2),
            (0.0, 10.0),
            window=(5.0, 10.0),
            integrand=integrand,
            adjoint=args.adjoint,
            rtol=args.rtol,
            atol=args.rtol * 1e-2,
        )
        optimizer.zero_grad()
        J.backward()
        g = log_theta.grad.tolist()
        wall = time.perf_counter() - start
        print(f"| {it} | {C_w:.3f} | {c_w:.4f} | {J.item():.4e} | {g[0]:.3e} | {g[1]:.3e} | {wall:.0f} |")
        if it < args.iterations:
            optimizer.step()

    C_w, c_w = (float(v) for v in log_theta.detach().exp())
    set_design_constants(loop.controller, C_w=C_w, c_w=c_w)  # plain numbers: no graph any more
    after = settling(loop)
    print("\nScenario 1 (30 s), settling times (s) after the changes at t = 5, 10, 20 s:\n")
    print("| controller | C_w | c_w | t = 5 s | t = 10 s | t = 20 s |")
    print("|---|---|---|---|---|---|")
    print(f"| NN | 10 | - | {_fmt(nn_settling)} |")
    print(f"| MANN, paper constants | 10 | 0.75 | {_fmt(before)} |")
    print(f"| MANN, tuned | {C_w:.3f} | {c_w:.4f} | {_fmt(after)} |")


if __name__ == "__main__":
    main()
