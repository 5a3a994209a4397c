"""The experiment runner: YAML configs, builders, runs, sweeps, the reproduction and the CLI.

Reads configs, builds the paper's modules, calls :func:`mann_torch.simulate` and hands the
trajectories to :mod:`mann_torch.outputs`; the model and the solve layer never import from here.
"""
