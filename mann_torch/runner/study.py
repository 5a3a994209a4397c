"""Studies: a batched sweep and its analysis, reproduced by one command from one file.

A study file is a sweep file (:mod:`~mann_torch.runner.sweep`) with a ``study`` section:

.. code-block:: yaml

    study:
      kind: equivalent_gain   # equivalent_gain | pareto | regimes | noise
      change: 2               # the change window compared (equivalent_gain, pareto)
      seed_key: initial_weights.seed   # swept key of the repetitions: the bootstrap's clusters
      baseline: [nn_4, nn_8]  # equivalent_gain: the NN curve's controllers (default: those without memory)
      margin: 0.05            # equivalence within +-5%
      oracle: {point: 0, controller: mann}   # the point cross-checked against an independent solve

``mann-torch study FILE`` solves the sweep (the points of one structure as one batched solve,
:func:`~mann_torch.runner.sweep.run_sweep`; ``--backend ray`` as Ray tasks, and ``mann-torch
study --resume RUN_DIR`` finishes an interrupted study: :func:`resume_study`), then writes into the
sweep's run directory, beside ``points.csv``: ``study.csv`` (the flat rows the tables are made
of), ``study.md`` (the tables, rendered from those rows alone), ``study.json`` (the section, the
swept keys, the timing and the cross-check: what :func:`render_study_dir` needs to render
``study.md`` again from the committed files) and the figures, and logs the solves per second.

The analyses (``kind``, :mod:`~mann_torch.outputs.studies`) compare the controllers of the sweep
(each a *family*), with cluster-bootstrap intervals over ``seed_key`` and equivalence tests:

* ``equivalent_gain``: the NN gain that settles as fast as each memory point, against predictions
  from the loop; the settling time and transient effort at the predicted gain;
* ``pareto``: settling time against transient effort after change ``change`` and in the start-up,
  per family and together (:mod:`~mann_torch.outputs.pareto`);
* ``regimes``: a recurring-regime schedule: per family, regime and visit the settling time of the
  visits that open with a settled error, and whether a regime is recovered faster when it returns;
* ``noise``: the steady error, the weight norms' late slopes and the control activity under
  measurement noise, and when anything diverges.

**Cross-check.** The point ``oracle.point``, controller ``oracle.controller`` is solved again by
the independent NumPy/SciPy closed loop (:mod:`mann_torch.oracle`) where that covers it (the
paper's plant, a constant reference, a dynamic memory or none, scale or shift changes, with the
point's initial weights, constants and noise function); otherwise by torchdiffeq on the reference
right-hand side (the integrator of record; not independent of the model code, and said so). The
settling times and the largest ``|e_1|`` difference are reported in ``study.md`` and the log.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field, ValidationError

from ..errors import ConfigError
from ..outputs.metrics import change_metrics
from ..outputs.studies import ANALYSES as STUDY_ANALYSES
from ..outputs.studies import figures as study_figures
from ..outputs.studies import read_study_csv
from .builders import build_loop
from .config import Number, StrictModel, Text, apply_overrides, format_validation_error, read_config_file
from .experiment import AUTO, settling_band
from .rundir import atomic_write_text
from .sweep import (
    SWEEP_FLAT_SECTIONS,
    SWEEP_NAMED_ENTRIES,
    SweepConfig,
    SweepPoint,
    SweepPoints,
    SweepResult,
    failure_lines,
    read_resume_record,
    resume_sweep,
    run_sweep,
    sweep_from_mapping,
)

__all__ = [
    "StudySpec",
    "StudyResult",
    "load_study",
    "run_study",
    "resume_study",
    "study_lines",
    "oracle_check",
    "render_study",
    "render_study_dir",
    "read_study_csv",
]

#: Largest settling-time difference (s) and ``|e_1|`` difference the cross-check passes with.
ORACLE_SETTLING_TOL = 1e-2
ORACLE_E1_TOL = 1e-6


class OracleSpec(StrictModel):
    """The point the independent oracle solves again (``study.oracle``)."""

    #: the grid index of the point (0-based, in the sweep's order: ``points.csv`` lists them)
    point: Annotated[int, Number, Field(ge=0)] = 0
    #: its controller; default: the point's first
    controller: Text | None = None


class StudySpec(StrictModel):
    """The ``study`` section (module docstring)."""

    #: the analysis: settling against effort (pareto), revisits (regimes), long-horizon noise
    #: (noise), or the NN gain that matches each memory point (equivalent_gain)
    kind: Literal["pareto", "regimes", "noise", "equivalent_gain"]
    #: the change window compared (1-based; pareto and equivalent_gain)
    change: Annotated[int, Number, Field(ge=1)] = 1
    #: the swept key whose values are the clusters of the bootstrap intervals (the seeds)
    seed_key: Text = "initial_weights.seed"
    #: what the study runs, in words: the head of its study.md
    description: Text = ""
    #: the point cross-checked against the independent NumPy/SciPy oracle
    oracle: OracleSpec = Field(default_factory=OracleSpec)
    #: the controllers the memory families are compared with (equivalent_gain: the NN curve over
    #: its gain); default: every controller without a memory read
    baseline: list[Text] | None = None
    #: the equivalence margin of a ratio (0.05: within +-5% of 1)
    margin: Annotated[float, Number, Field(gt=0, lt=1)] = 0.05
    #: equivalent_gain: the swept keys in which a memory point and the baseline curve it is matched
    #: on may differ (the gains, the curve's abscissa, and the constants the baseline does not use);
    #: the other swept keys must be equal
    gain_keys: list[Text] = Field(default_factory=lambda: ["constants.C_w", "constants.C_v", "constants.c_w"])


def load_study(
    path: str | Path, overrides: list[str] | None = None
) -> tuple[StudySpec, SweepConfig, SweepPoints]:
    """Read a study file: its ``study`` section and its sweep, every point resolved and checked.

    ``overrides`` (``--set``) reach both, for example ``study.change=3`` or ``grid.constants.K=[20]``.
    """
    path = Path(path)
    raw = apply_overrides(
        read_config_file(path), overrides or [], named=SWEEP_NAMED_ENTRIES, flat=SWEEP_FLAT_SECTIONS
    )
    section = raw.pop("study", None)
    if not isinstance(section, dict):
        raise ConfigError(
            f"study: expected a mapping (kind, change, oracle, ...), got {type(section).__name__}",
            key="study",
        )
    try:
        spec = StudySpec.model_validate(section)
    except ValidationError as exc:
        err = format_validation_error(exc)
        raise ConfigError(f"study.{err}", key=f"study.{err.key}") from None
    sw, points = sweep_from_mapping(raw, path)
    keys = list(sw.grid) + list(sw.zip)
    if spec.seed_key not in keys:
        raise ConfigError(
            f"study.seed_key: expected one of the swept keys {keys}, got {spec.seed_key!r}",
            key="study.seed_key",
        )
    if spec.oracle.point >= len(points):
        raise ConfigError(
            f"study.oracle.point: expected a point index below {len(points)} (the sweep's points), got "
            f"{spec.oracle.point}",
            key="study.oracle.point",
        )
    ctrls = list(points[spec.oracle.point].cfg.controllers)
    if spec.oracle.controller is not None and spec.oracle.controller not in ctrls:
        raise ConfigError(
            f"study.oracle.controller: expected one of the point's controllers {ctrls}, got "
            f"{spec.oracle.controller!r}",
            key="study.oracle.controller",
        )
    if spec.baseline is not None:
        missing = [b for b in spec.baseline if b not in ctrls]
        if missing:
            raise ConfigError(
                f"study.baseline: expected controllers of the sweep {ctrls}, got unknown {missing}",
                key="study.baseline",
            )
    if spec.kind == "equivalent_gain" and sw.record != "default":
        raise ConfigError(
            "record: kind equivalent_gain measures the hidden share and the W-path gain from the hidden "
            f"layers: set record: default in the sweep, got {sw.record!r}",
            key="record",
        )
    if spec.kind in ("pareto", "equivalent_gain"):
        n = min(_n_changes(p.cfg) for p in points)
        if n == 0:
            raise ConfigError(
                f"study.kind: kind {spec.kind} compares the settling after a change, and the sweep's points "
                "have no change inside the horizon (set changes)",
                key="study.kind",
            )
        if spec.change > n:
            raise ConfigError(
                f"study.change: expected a change index in 1..{n}, got {spec.change}", key="study.change"
            )
    if spec.kind == "regimes" and any(not hasattr(p.cfg.changes, "regimes") for p in points):
        raise ConfigError(
            "study.kind: expected a recurring-regime schedule (changes: {regimes: [...], period: ...}) "
            "for kind regimes",
            key="study.kind",
        )
    if spec.kind == "noise" and all(p.cfg.noise is None for p in points):
        raise ConfigError(
            "study.kind: kind noise needs measurement noise (noise: {std, bandwidth}) in set or grid, "
            "and no point has any",
            key="study.kind",
        )
    return spec, sw, points


def _n_changes(cfg) -> int:
    from .builders import build_changes

    return len(build_changes(cfg, cfg.plant.order() or 2).change_times(0.0, cfg.horizon))


# -- analyses ------------------------------------------------------------------------------------
# -- the cross-check -------------------------------------------------------------------------------
def _oracle_covers(cfg, name: str) -> str | None:
    """Why the SciPy oracle cannot solve controller ``name`` of ``cfg`` (``None`` if it can): asked of
    the oracle (:func:`~mann_torch.oracle.scipy_loop.covers`)."""
    from ..oracle.scipy_loop import covers

    plant = None if cfg.plant.factory is not None else cfg.plant.name
    return covers(plant, cfg.plant.params, reference=cfg.reference.kind, memory=cfg.controllers[name].memory)


def oracle_check(point: SweepPoint, name: str, row: dict, base_dir: Path | None = None) -> dict:
    """Solve ``point``'s controller ``name`` independently and compare with the sweep's ``row``.

    Returns ``{"by", "settling_times", "reference", "max_settling_diff", "max_abs_e1_diff", "ok"}``;
    ``by`` is ``"oracle"`` (NumPy/SciPy) or ``"torchdiffeq"`` (with ``why``, when the oracle does
    not cover the point). The sweep's own ``e_1`` is re-solved in this process (the sweep keeps no
    trajectories) on the point's own solver, so both differences are measured.
    """
    from ..solve.simulate import simulate

    cfg = point.cfg.model_copy(update={"controllers": {name: point.cfg.controllers[name]}})
    loop, x0 = build_loop(cfg, name, base_dir=base_dir)
    kw = cfg.solver.simulate_kwargs()
    mine = simulate(loop, x0, (0.0, cfg.horizon), record="minimal", **kw)
    t, e1 = mine.t.numpy(), mine.e[:, 0].numpy()
    why = _oracle_covers(cfg, name)
    if why is None:
        from ..oracle.scipy_loop import Change, PaperClosedLoop, Scenario, simulate_scipy

        c = cfg.constants_for(name)
        weights = {k: v.numpy() for k, v in loop.controller.weights_dict().items()}
        noise = None
        if loop.noise is not None:
            nz = loop.noise

            def noise(tt):
                return nz(torch.tensor(np.array(tt, dtype=np.float64))).numpy()

        oracle = PaperClosedLoop(
            weights,
            memory=cfg.controllers[name].memory,
            **{k: c[k] for k in ("N", "n_s", "K", "C_w", "C_v", "kappa", "k_z", "c_w")},
            y_d=cfg.reference.value,
            x0=x0.tolist(),
            noise=noise,
        )
        s0, b0, changes = np.ones(2), np.zeros(2), []
        for ch in loop.changes.changes:
            comps = tuple(i - 1 for i in ch.components) if ch.components else (0, 1)
            oc = Change(float(ch.t), "mul" if ch.kind == "scale" else "add", float(ch.value), comps)
            if ch.t <= 0:
                from ..oracle.scipy_loop import apply_change

                s0, b0 = apply_change(s0, b0, oc)
            else:
                changes.append(oc)
        ref = simulate_scipy(
            oracle, Scenario(changes, s0, b0), t_end=cfg.horizon, t_eval=t, rtol=kw["rtol"], atol=kw["atol"]
        )
        e_ref, by = ref.e[:, 0], "oracle"
    else:
        kw_ref = dict(kw, solver="torchdiffeq", rhs="reference", compile=False, step_control="shared")
        ref = simulate(loop, x0, (0.0, cfg.horizon), record="minimal", **kw_ref)
        e_ref, by = ref.e[:, 0].numpy(), "torchdiffeq"
    band = settling_band(cfg, loop.reference, loop.plant.n, mine.change_times)
    st = [c["settling_time"] for c in row.get("changes", [])]
    st_ref = [c.settling_time for c in change_metrics(t, e_ref, mine.change_times, band, cfg.horizon)]
    diffs = [abs(a - b) for a, b in zip(st, st_ref) if a is not None and b is not None]
    same_settled = all((a is None) == (b is None) for a, b in zip(st, st_ref))
    out = {
        "by": by,
        "point": point.index,
        "controller": name,
        "settling_times": st,
        "reference": st_ref,
        "max_settling_diff": max(diffs, default=0.0),
        "max_abs_e1_diff": float(np.max(np.abs(e1 - e_ref))),
    }
    out["ok"] = bool(
        same_settled
        and out["max_settling_diff"] <= ORACLE_SETTLING_TOL
        and out["max_abs_e1_diff"] <= ORACLE_E1_TOL
    )
    if why is not None:
        out["why"] = why
    return out


def _num(v, fmt: str) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def _oracle_lines(chk: dict) -> list[str]:
    by = (
        "the independent NumPy/SciPy oracle"
        if chk["by"] == "oracle"
        else f"torchdiffeq on the reference right-hand side ({chk['why']})"
    )
    return [
        "### Cross-check",
        "",
        f"Point {chk['point']}, controller `{chk['controller']}`, solved again by {by}: settling times "
        f"{[_num(v, '.4g') for v in chk['settling_times']]} s against "
        f"{[_num(v, '.4g') for v in chk['reference']]} s "
        f"(largest difference {chk['max_settling_diff']:.2g} s), largest |e_1| difference "
        f"{chk['max_abs_e1_diff']:.2g}: {'agrees' if chk['ok'] else 'DISAGREES'} (tolerances "
        f"{ORACLE_SETTLING_TOL:g} s, {ORACLE_E1_TOL:g}).",
        "",
    ]


# -- the run ---------------------------------------------------------------------------------------
@dataclass
class StudyResult:
    """What a study produced: its sweep (:class:`~mann_torch.runner.sweep.SweepResult`), the
    summary written to ``study.json`` (``solves``, ``seconds``, ``solves_per_s``, ``failed``,
    ``oracle``) and the spec it answered."""

    spec: StudySpec
    sweep: SweepResult
    summary: dict

    @property
    def run_dir(self) -> Path:
        return self.sweep.run_dir

    @property
    def ok(self) -> bool:
        """Every point finished and the cross-check agrees."""
        chk = self.summary["oracle"]
        return self.summary["failed"] == 0 and chk is not None and bool(chk["ok"])


def run_study(
    spec: StudySpec,
    sw: SweepConfig,
    points: list[SweepPoint],
    *,
    out_dir=None,
    base_dir: Path | None = None,
    progress: bool = True,
    raw_text: str | None = None,
    allow_import: tuple[str, ...] = (),
    max_memory=AUTO,
    backend=None,
) -> StudyResult:
    """Solve the study's sweep (on ``backend``, in this process by default), analyse it and
    cross-check one point.

    The study is its sweep's plan with an analysis on top: its run directory is the sweep's, whose
    ``resume.json`` also holds the ``study`` section, so an interrupted study is finished by
    :func:`resume_study` (``mann-torch study --resume RUN_DIR``), which solves only the groups
    not yet written and then analyses the whole.

    Raises
    ------
    ConfigError
        Before anything is written (as :func:`~mann_torch.runner.sweep.run_sweep`).
    Interrupted
        With the directory and ``mann-torch study --resume RUN_DIR``.
    """
    res = run_sweep(
        sw,
        points,
        out_dir=out_dir,
        base_dir=base_dir,
        progress=progress,
        raw_text=raw_text,
        allow_import=allow_import,
        max_memory=max_memory,
        backend=backend,
        command="study",
        resume_record={"study": spec.model_dump(mode="json")},
        finish=False,
    )
    return _finish(spec, res, base_dir)


def resume_study(run_dir: str | Path, *, progress: bool = True, max_memory=AUTO, backend=None) -> StudyResult:
    """Finish an interrupted study (or analyse a finished one again): the groups its sweep has not
    written are solved (:func:`~mann_torch.runner.sweep.resume_sweep`), then the analysis and the
    cross-check of :func:`run_study` are written as an uninterrupted study would write them.

    Raises
    ------
    ConfigError
        Naming ``--resume`` when ``run_dir`` is no study's run directory (a sweep's is refused:
        ``mann-torch sweep --resume`` finishes it).
    """
    record = read_resume_record(run_dir)
    section = record.get("study")
    if not isinstance(section, dict):
        raise ConfigError(
            f"--resume: {run_dir} holds no study (its resume.json has no study section); a sweep's run "
            "directory is finished by mann-torch sweep --resume",
            key="--resume",
        )
    try:
        spec = StudySpec.model_validate(section)
    except ValidationError as exc:
        err = format_validation_error(exc)
        raise ConfigError(f"--resume: {run_dir}/resume.json: study.{err}", key="--resume") from None
    res = resume_sweep(
        run_dir, progress=progress, max_memory=max_memory, backend=backend, command="study", finish=False
    )
    base_dir = Path(record["base_dir"]) if record.get("base_dir") is not None else None
    return _finish(spec, res, base_dir)


def _finish(spec: StudySpec, res: SweepResult, base_dir) -> StudyResult:
    """The analysis, the cross-check and the study's status, after its sweep."""
    rd = res.rundir
    rd.progress(message="the sweep is solved; the study's analysis and cross-check are running")
    try:
        summary = _analyse(spec, res, base_dir)
    except KeyboardInterrupt as exc:
        raise rd.interrupt(exc, "the sweep is solved; the study's analysis was not written") from None
    except BaseException as exc:
        rd.finish("failed", f"the study's analysis failed: {type(exc).__name__}: {exc}"[:400])
        raise
    out = StudyResult(spec, res, summary)
    failed = summary["failed"]
    rd.finish(
        "complete" if out.ok else "failed", "" if out.ok else f"{failed} failed; cross-check ok: {out.ok}"
    )
    return out


def _annotate(rows: list[dict], points: SweepPoints) -> None:
    """Give each row its point's swept values, its controller's memory mode and merged constants
    (what an analysis compares); each point resolved once (its rows are consecutive)."""
    cfg, at = None, None
    for r in rows:
        r["swept"] = dict(points.values(r["point"]))
        if r["point"] != at:
            cfg, at = points.resolve(r["point"]), r["point"]
        r["memory"] = cfg.controllers[r["controller"]].memory
        r["constants"] = cfg.constants_for(r["controller"])


def _analyse(spec: StudySpec, res: SweepResult, base_dir) -> dict:
    """The analysis, the cross-check and the study files of a solved sweep (:func:`run_study`)."""
    sw, points, rows, run_dir, groups = res.sw, res.points, res.rows, res.run_dir, res.timing
    solves, seconds = res.solves, sum(g["seconds"] for g in groups)
    keys = list(sw.grid) + list(sw.zip)
    _annotate(rows, points)
    pt = points[spec.oracle.point]
    name = spec.oracle.controller or next(iter(pt.cfg.controllers))
    row = next(r for r in rows if r["point"] == pt.index and r["controller"] == name)
    chk = oracle_check(pt, name, row, base_dir) if row.get("status") == "ok" else None
    failed = sum(1 for r in rows if r.get("status") != "ok")
    meta = {
        "name": sw.name,
        "points": len(points),
        "results": len(rows),
        "failed": failed,
        "solves": solves,
        "seconds": seconds,
        "groups": len(groups),
        "threads": torch.get_num_threads(),
        "oracle": chk,
    }
    flat = STUDY_ANALYSES[spec.kind][0](spec, keys, rows)
    study_figures(spec, keys, flat, run_dir, sw.name)
    atomic_write_text(run_dir / "study.md", render_study(spec, keys, flat, meta))
    atomic_write_text(run_dir / "study.csv", _csv(flat))
    summary = {
        "solves": solves,
        "seconds": seconds,
        "solves_per_s": solves / seconds if seconds else None,
        "failed": failed,
        "oracle": chk,
    }
    record = {**summary, "spec": spec.model_dump(), "keys": keys, "meta": meta}
    atomic_write_text(run_dir / "study.json", json.dumps(record, indent=2, default=float))
    return summary


def _head(spec: StudySpec, meta: dict) -> list[str]:
    head = [f"# Study {meta['name']} ({spec.kind})", ""]
    if spec.description:
        head += [spec.description.strip(), ""]
    rate = meta["solves"] / meta["seconds"] if meta["seconds"] else 0
    return head + [
        f"{meta['points']} points, {meta['results']} results ({meta['failed']} failed) from {meta['solves']} "
        f"distinct solves in {meta['groups']} batched groups: {meta['seconds']:.1f} s, {rate:.1f} solves/s "
        f"(torch threads: {meta['threads']}). Every point's values are in `points.csv`.",
        "",
    ]


def _tail(chk: dict | None) -> list[str]:
    return _oracle_lines(chk) if chk else ["Cross-check: the point's solve failed; nothing to compare.", ""]


def render_study(spec: StudySpec, keys: list[str], flat: list[dict], meta: dict) -> str:
    """``study.md`` of an analysis of :mod:`~mann_torch.outputs.studies` from its flat rows and the
    run's ``meta`` (as ``study.json`` records them): the same text whether just solved or re-rendered
    from committed outputs (:func:`render_study_dir`)."""
    render = STUDY_ANALYSES[spec.kind][1]
    return "\n".join(_head(spec, meta) + render(spec, keys, flat) + _tail(meta["oracle"])) + "\n"


def render_study_dir(path: str | Path) -> str:
    """``study.md`` rendered again from a study directory's ``study.json`` and ``study.csv``."""
    path = Path(path)
    record = json.loads((path / "study.json").read_text())
    spec = StudySpec.model_validate(record["spec"])
    return render_study(spec, record["keys"], read_study_csv(path / "study.csv"), record["meta"])


def _csv(flat: list[dict]) -> str:
    buf = io.StringIO()
    if flat:
        fields = list(dict.fromkeys(k for f in flat for k in f))
        w = csv.DictWriter(buf, fieldnames=fields)
        w.writeheader()
        w.writerows([{k: json.dumps(v) if isinstance(v, list) else v for k, v in f.items()} for f in flat])
    return buf.getvalue()


def study_lines(res: StudyResult) -> tuple[str, list[str]]:
    """What the ``study`` command prints: its one line on stdout and its failure lines for stderr."""
    summary, spec = res.summary, res.spec
    chk = summary["oracle"]
    out = (
        f"study directory: {res.run_dir} ({summary['solves']} solves, "
        f"{summary['solves_per_s'] or 0:.1f} solves/s; "
        f"{summary['failed']} failed; cross-check {'agrees' if chk and chk['ok'] else 'failed'})"
    )
    err = failure_lines(res.sweep.sw, res.sweep.failed)
    if chk is None:
        err.append(
            f"mann-torch: the cross-check point {spec.oracle.point} failed in the sweep; nothing to compare"
        )
    elif not chk["ok"]:
        err.append(
            f"mann-torch: the cross-check of point {chk['point']} ({chk['controller']}) disagrees: settling "
            f"{chk['max_settling_diff']:.3g} s, |e_1| {chk['max_abs_e1_diff']:.3g}"
        )
    return out, err
