"""What a solved trajectory becomes: recovery metrics, Markdown tables, TensorBoard events and figures.

Takes :class:`mann_torch.Trajectory` objects and plain data; never imports the runner.
"""
