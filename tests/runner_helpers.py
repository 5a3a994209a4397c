"""Shared builders of the runner tests: short configs, files in a folder, the CLI in a subprocess."""

import csv
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from helpers import ROOT

SCEN1 = ROOT / "configs" / "scenario1.yaml"

#: Overrides that make scenario 1 a fraction of a second long, without TensorBoard or figures.
SHORT = [
    "horizon=0.3",
    "output.tensorboard=false",
    "output.figures=false",
    "solver.rtol=1e-5",
    "solver.atol=1e-7",
    "changes=[]",
    "paper=null",
]
#: The same as ``mann-torch run`` arguments.
FAST = [a for kv in SHORT for a in ("--set", kv)] + ["--no-progress"]

#: A config section turning TensorBoard, figures and the progress bar off.
QUIET = "output: {tensorboard: false, figures: false, progress: false}\n"

ONE = "lambda x: 1.0 + 0 * x[..., 0]"


def write(folder: Path, name: str, text: str) -> Path:
    """``folder/name`` holding ``text`` (dedented); returns the path."""
    p = Path(folder) / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(textwrap.dedent(text))
    return p


def plant_module(folder: Path, name: str, body: str, *, order: int = 1, x0=None, extra: str = "") -> Path:
    """A module ``name.py`` in ``folder`` whose ``make()`` returns ``body`` (an expression using ``mt``,
    ``torch``, ``np``), and a config ``name.yaml`` beside it that runs it for 0.5 s; returns the config."""
    write(
        folder,
        f"{name}.py",
        f"import numpy as np\nimport torch\nimport mann_torch as mt\n{extra}\n\n"
        f"def make():\n    return {body}\n",
    )
    x0 = [0.0] * order if x0 is None else x0
    return write(
        folder,
        f"{name}.yaml",
        f"name: {name}\nplant: {{factory: '{name}:make'}}\ninitial_state: {x0}\nhorizon: 0.5\n"
        "solver: {rtol: 1.0e-5, atol: 1.0e-7}\n" + QUIET,
    )


def run_cli(
    args, *, cwd=None, preexec_fn=None, timeout=120, env=None, **popen
) -> subprocess.CompletedProcess:
    """``mann-torch ARGS`` in a subprocess (the realistic test of exit status and stderr); ``env``:
    variables set for it besides this process's."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "mann_torch.runner.cli", *map(str, args)],
        cwd=cwd or ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=preexec_fn,
        **popen,
    )


def error_lines(text: str) -> list[str]:
    """The non-empty lines of a stderr text, progress bars left out."""
    return [ln for ln in text.strip().splitlines() if ln.strip() and "%|" not in ln]


#: Tolerance of the metrics of two runs of the same sweep (they are equal bit for bit when the
#: groups are solved alike; the rounding allows for another thread count).
SWEEP_RTOL = 1e-9


def read_points(run_dir: Path) -> dict[tuple, dict]:
    """``points.csv`` as ``{(point, controller): row}`` (each key once: a duplicate fails)."""
    with open(run_dir / "points.csv") as fh:
        rows = list(csv.DictReader(fh))
    out = {(r["point"], r["controller"]): r for r in rows}
    assert len(out) == len(rows), "a point is in points.csv twice"
    return out


def assert_same_points(a: Path, b: Path) -> None:
    """The two runs' points.csv hold the same rows, numbers equal to :data:`SWEEP_RTOL`."""
    pa, pb = read_points(a), read_points(b)
    assert pa.keys() == pb.keys()
    for key in pa:
        for col, va in pa[key].items():
            vb = pb[key][col]
            try:
                fa, fb = float(va), float(vb)
            except ValueError:
                assert va == vb, (key, col)
            else:
                assert fa == pytest.approx(fb, rel=SWEEP_RTOL, abs=1e-12), (key, col, va, vb)
