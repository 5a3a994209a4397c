"""Solving a closed loop: ``simulate`` and what it drives.

The data path inside this package: :func:`simulate` checks its options, picks a driver
(torchdiffeq, the integrator of record, or the fast Dormand--Prince solver of
:mod:`.dopri5` with the stacked right-hand side of :mod:`.stacked`), streams the solution
to a recorder, and returns a :class:`Trajectory`. Nothing here reads configs or writes files.
"""
